from __future__ import annotations

from pathlib import Path

import pytest

from socnav_stream.testing import wait_until

DATA = Path(__file__).resolve().parent / "data"  # the project's own copy (see tests/data/README.md)
SHARED = DATA  # old name, kept for tests that still say `shared_data`

EXAMPLE = DATA / "example_trajectory.json"
CONTEXT_CSV = DATA / "anthropic_claude_context.csv"
REFERENCE_NPY = DATA / "example_trajectory.reference-features.npy"
MUSEUM = "A delivery robot is navigating in a museum."


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The directory of the test data files (tests/data/); they are part of the project, never skipped."""
    return DATA


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def small_model(tmp_path_factory):
    """A small SN26-GRU (random weights) exported through the real, verified ONNX path."""
    torch = pytest.importorskip("torch")
    from socnav_stream.sn26 import ModelInfo
    from socnav_stream.training.model import SN26GRU, Architecture
    from socnav_stream.training.onnx_export import export

    arch = Architecture(hidden_size=16, num_layers=2, linear_layers=(8,))
    torch.manual_seed(7)
    m = SN26GRU(arch).eval()
    state = {k: v.detach().numpy() for k, v in m.state_dict().items()}
    path = tmp_path_factory.mktemp("models") / "small.onnx"
    export(state, arch, ModelInfo(training_data="random weights (test)", architecture=arch.as_dict()), path, m)
    return path, m


@pytest.fixture
def bus_pair():
    """Two real Zenoh peer sessions on loopback: (listening, connecting), returned once they are linked."""
    from socnav_stream.bus import open_session

    port = free_port()
    a = open_session(listen=[f"tcp/127.0.0.1:{port}"])
    b = open_session(connect=[f"tcp/127.0.0.1:{port}"])
    wait_until(lambda: connected(a, b), timeout=10, message=f"two Zenoh peers linked on port {port}")
    yield a, b
    b.close()
    a.close()


def wait_for(predicate, timeout: float = 10.0, interval: float = 0.05):
    """Poll `predicate` until truthy and return its value; on timeout return its last (falsy) value.

    For `assert wait_for(...)`; new code uses `socnav_stream.testing.wait_until`, which raises itself."""
    try:
        return wait_until(predicate, timeout=timeout, interval=interval)
    except AssertionError:
        return predicate()


def connected(*sessions) -> bool:
    """Whether every Zenoh session has at least one linked peer or router (its `info` lists a zid)."""
    return all(list(s.info.peers_zid()) or list(s.info.routers_zid()) for s in sessions)


def listening(port: int, host: str = "127.0.0.1") -> bool:
    """Whether something accepts TCP connections on host:port (e.g. a spawned router is up)."""
    import socket

    try:
        with socket.create_connection((host, port), timeout=0.5):
            return True
    except OSError:
        return False


def subscribed(session, key_expr: str) -> bool:
    """Whether a put on `key_expr` from `session` would reach some subscriber (Zenoh matching status)."""
    pub = session.declare_publisher(key_expr)
    try:
        return bool(pub.matching_status.matching)
    finally:
        pub.undeclare()


def queryable(session, key_expr: str) -> bool:
    """Whether a get on `key_expr` from `session` would reach some queryable (Zenoh matching status)."""
    querier = session.declare_querier(key_expr)
    try:
        return bool(querier.matching_status.matching)
    finally:
        querier.undeclare()


def alive(session, key_expr: str) -> bool:
    """Whether `session` sees a liveliness token on `key_expr` (e.g. `keys.alive("worker", "w1")`)."""
    return any(r.ok is not None for r in session.liveliness().get(key_expr, timeout=2.0))


def spawn_cli(*args: str):
    """`socnav ARGS...` as a separate process in its own process group (so it can be stopped as a whole)."""
    import subprocess
    import sys

    return subprocess.Popen([sys.executable, "-m", "socnav_stream.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True)


def stop_proc(proc, sig=None) -> str:
    """Stop a spawned process (SIGTERM, then SIGKILL after 30 s); return its stderr."""
    import os
    import signal
    import subprocess

    if proc.poll() is None:
        os.killpg(proc.pid, sig or signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
    return proc.stderr.read().decode(errors="replace") if proc.stderr else ""


@pytest.fixture(scope="session")
def pg_server():
    """A throwaway PostgreSQL server for the whole session (tests/pg.py); its URL. Missing PostgreSQL is a
    failure, never a skip."""
    from pg import postgres_server

    try:
        with postgres_server() as url:
            yield url
    except RuntimeError as exc:  # missing PostgreSQL is a failure, never a skip
        pytest.fail(f"PostgreSQL test server unavailable: {exc}")
