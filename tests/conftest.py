from __future__ import annotations

from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
if not SHARED.is_dir():  # CI clones main elsewhere with shared/ beside it
    SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"

EXAMPLE = SHARED / "example_trajectory.json"
CONTEXT_CSV = SHARED / "anthropic_claude_context.csv"
REFERENCE_NPY = SHARED / "example_trajectory.reference-features.npy"
MUSEUM = "A delivery robot is navigating in a museum."


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not EXAMPLE.is_file():
        pytest.skip(f"shared data not found at {SHARED}")
    return SHARED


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
    """Two real Zenoh peer sessions on loopback: (listening, connecting)."""
    import time

    from socnav_stream.bus import open_session

    port = free_port()
    a = open_session(listen=[f"tcp/127.0.0.1:{port}"])
    b = open_session(connect=[f"tcp/127.0.0.1:{port}"])
    time.sleep(0.3)
    yield a, b
    b.close()
    a.close()


def wait_for(predicate, timeout: float = 10.0, interval: float = 0.05):
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    return predicate()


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
