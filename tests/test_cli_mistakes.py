"""User mistakes give one clear line and a documented exit status (issue 12, points 2, 3, 6, 7, 8).

Every case runs the real `socnav` in a subprocess, in a fresh temporary directory.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import EXAMPLE, free_port, listening

from socnav_stream.testing import wait_until

ROOT = Path(__file__).resolve().parent.parent


def socnav(*args: str, cwd: Path | None = None, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "socnav_stream.cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=timeout)


def unwritable(tmp_path: Path) -> str:
    """A directory nobody may create or write: a read-only dir for a normal user; root ignores modes, so
    for root a path in sysfs (creating anything there fails with EPERM)."""
    if os.geteuid() == 0:
        return "/sys/socnav-unwritable-archive"
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    return str(ro)


def one_line_error(proc: subprocess.CompletedProcess[str]) -> str:
    """The stderr of a failed command: exactly one line, no traceback, no 'internal error', no Rust paths."""
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    line = lines[0]
    assert "Traceback" not in line and "internal error" not in line and ".rs:" not in line, line
    assert "error:" in line, line
    return line


@pytest.fixture
def trip(tmp_path: Path) -> Path:
    p = tmp_path / "trip.json"
    p.write_bytes(EXAMPLE.read_bytes())
    return p


VALUES = ["--context-values", *["50"] * 10]


@pytest.mark.parametrize(("args", "needle"), [
    (["demo", "--robots", "0"], "at least 1"),
    (["demo", "--robots", "-1"], "at least 1"),
    (["demo", "--duration", "-5"], "must not be negative"),
    (["score", "TRIP", "--threads", "-3"], "at least 1"),
    (["features", "TRIP", "--json", "--frame-threshold", "-1"], "greater than 0"),
    (["aggregator", "--archive", "ARCHIVE", "--idle-timeout", "-5"], "must not be negative"),
    (["validate", "TRIP", "--max-issues", "-1"], "must not be negative"),
    (["status", "--wait", "-1"], "greater than 0"),
    (["replay", "TRIP", "--fleet", "a/b", "--robot", "r1"], "fleet 'a/b' must match"),
    (["simulate", "--fleet", "no/slash"], "fleet 'no/slash' must match"),
    (["synth-dataset", "--out", "d", "--episodes", "0"], "at least 1"),
    (["split", "d", "--train", "1.5"], "between 0 and 1"),
    (["export", "prometheus", "--http", "nonsense"], "is not HOST:PORT"),
    (["status", "--connect", "foo"], "malformed Zenoh endpoint 'foo'"),
    (["status", "--connect", "http://router:7447"], "http:// is a URL scheme, not a Zenoh protocol"),
    (["aggregator", "--archive", "TRIP"], "exists and is not a directory"),
    (["aggregator", "--archive", "RO"], "is not writable"),
    (["up", "--archive", "RO"], "is not writable"),
    (["demo", "--archive", "RO"], "is not writable"),
    (["export", "fleet-log", "--out", "RO"], "is not writable"),
    (["replay", "missing.json", "--fleet", "f", "--robot", "r"], "missing.json: no such file or directory"),
    (["replay", "BAD", "--fleet", "f", "--robot", "r"], "nothing was replayed"),
])
def test_usage_mistakes_exit_2_with_one_line(tmp_path, trip, args, needle):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json", encoding="utf-8")
    subst = {"TRIP": str(trip), "ARCHIVE": str(tmp_path / "archive"), "RO": unwritable(tmp_path), "BAD": str(bad)}
    proc = socnav(*[subst.get(a, a) for a in args], cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert needle in one_line_error(proc)


def test_features_into_missing_directory_is_one_line(tmp_path, trip):
    proc = socnav("features", str(trip), *VALUES, "-o", "/nonexistent/dir/x.npy", cwd=tmp_path)
    assert proc.returncode == 1
    assert "directory /nonexistent/dir does not exist" in one_line_error(proc)


def test_import_checkpoint_of_a_json_file_is_one_clear_line(tmp_path, trip):
    pytest.importorskip("torch")
    proc = socnav("import-checkpoint", str(trip), "--out", str(tmp_path / "m.onnx"), cwd=tmp_path)
    assert proc.returncode == 1
    line = one_line_error(proc)
    assert "cannot load as a PyTorch checkpoint" in line and "JSON file" in line and "weights_only" not in line
    assert not (tmp_path / "m.onnx").exists()


def test_unreachable_router_is_one_line_without_rust_paths(tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"  # nobody listens there
    proc = socnav("status", "--connect", ep, cwd=tmp_path)
    assert proc.returncode == 1
    line = one_line_error(proc)
    assert f"Unable to connect to any of [{ep}]" in line and "Single(" not in line


def test_no_aggregator_fails_simulate_and_replay(tmp_path, trip):
    """No router, no --connect: the run reaches nobody, says so, and exits 1 (point 2)."""
    sim = socnav("simulate", "--robots", "1", "--duration", "1", "--rate", "max", "--settle", "0", cwd=tmp_path)
    assert sim.returncode == 1, sim.stderr
    assert "warning: nothing subscribes to fleet 'sim' and no aggregator is alive" in sim.stderr
    assert "0 of 10 frames reached a subscriber of fleet sim (no aggregator token visible)" in sim.stderr
    assert "error: none of the 10 frames reached an aggregator of fleet sim" in sim.stderr
    rep = socnav("replay", str(trip), "--fleet", "lab", "--robot", "r1", "--rate", "max", "--settle", "0",
                 cwd=tmp_path)
    assert rep.returncode == 1, rep.stderr
    assert "error: none of the 132 frames reached an aggregator of fleet lab" in rep.stderr
    st = socnav("status", "--wait", "0.5", cwd=tmp_path)
    assert st.returncode == 1 and "no aggregator, worker or exporter is alive" in st.stderr


def test_debug_after_the_command_and_exit_codes_in_help(tmp_path, trip):
    proc = socnav("validate", str(trip), "--debug", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    proc = socnav("--debug", "validate", str(trip), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    top = socnav("--help").stdout
    assert "examples:" in top and "socnav demo" in top
    for code in ("0 ", "1 ", "2 ", "3 ", "130 "):
        assert f"\n  {code}" in top


def test_every_option_has_help_and_defaults_are_shown():
    import argparse

    from socnav_stream.cli import _subparsers, build_parser

    missing = []
    for p in [build_parser(), *_subparsers(build_parser())]:
        p.complete()  # cli.Parser: options added on first use (e.g. the aggregator's episode rules) too
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction | argparse._HelpAction | argparse._VersionAction):
                continue
            if not a.help:
                missing.append(f"{p.prog} {'/'.join(a.option_strings) or a.dest}")
    assert not missing, missing
    demo = socnav("demo", "--help").stdout
    assert "simulated robots (3)" in demo and "scenario seed (0)" in demo
    sim = socnav("simulate", "--help").stdout
    assert "fleet id (sim)" in sim
    worker = socnav("worker", "--help").stdout
    assert "(32)" in worker


def test_ctrl_c_exits_130_after_a_clean_stop(tmp_path):
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "socnav_stream.cli", "router", "--listen",
                             f"tcp/127.0.0.1:{port}"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_until(lambda: listening(port), 60, message="the router listening")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "Traceback" not in err


def test_score_prints_its_model_note_and_each_error_once(tmp_path, trip):
    proc = socnav("score", str(trip), "missing.json", "--context", "A robot is carrying hot drinks in a crowded cafe.",
                  cwd=tmp_path)
    assert proc.returncode == 1
    text = proc.stdout + proc.stderr
    assert text.count("not human ratings") == 1, text
    assert text.count("missing.json: cannot read") == 1, text
    assert "1 of 2 file(s) could not be scored" in proc.stderr
    js = socnav("score", str(trip), "missing.json", "--json", "--context",
                "A robot is carrying hot drinks in a crowded cafe.", cwd=tmp_path)
    rows = [json.loads(x) for x in js.stdout.splitlines()]
    assert [r["score"] is None for r in rows] == [False, True]
    assert (js.stdout + js.stderr).count("missing.json: cannot read") == 1


def test_validate_prints_totals(tmp_path, trip):
    other = tmp_path / "bad.json"
    other.write_text("{}", encoding="utf-8")
    proc = socnav("validate", str(trip), str(other), cwd=tmp_path)
    assert proc.returncode == 1
    assert proc.stdout.splitlines()[-1] == "2 files: 1 invalid, 1 valid"


def test_zenoh_config_errors_are_one_readable_line(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "client", connect: { endpoints: ["foo"] } }', encoding="utf-8")
    proc = socnav("status", "--zenoh-config", str(bad), cwd=tmp_path)
    assert proc.returncode == 1
    line = one_line_error(proc)
    assert "Endpoints must be of the form" in line and "Message {" not in line and "Location" not in line
    proc = socnav("status", "--zenoh-config", str(tmp_path / "missing.json5"), cwd=tmp_path)
    assert proc.returncode == 2 and "missing.json5: no such file" in one_line_error(proc)


def test_progress_lines_off_a_terminal():
    """Off a terminal (logs, CI) progress is periodic plain lines with done/total, elapsed time and an ETA."""
    import io

    from socnav_stream._progress import Progress

    buf = io.StringIO()
    with Progress("validate", total=4, unit="files", stream=buf, interval=0, min_duration=0) as bar:
        for _ in range(4):
            bar.advance(note="ok")
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith("socnav: validate: 1/4 files (25%), ") and "ETA" in lines[0] and lines[0].endswith("ok")
    assert lines[-1].startswith("socnav: validate: 4/4 files (100%)") and "ETA" not in lines[-1]
    quiet = io.StringIO()
    with Progress("train", total=2, stream=quiet, enabled=False, interval=0, min_duration=0) as bar:
        bar.advance(2)
    assert quiet.getvalue() == ""
