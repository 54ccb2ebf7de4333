"""`socnav demo` end to end in a subprocess: the README's main job."""

from __future__ import annotations

import signal
import subprocess
import sys

from mcap.reader import make_reader

from socnav_stream.archive import Layout, ScoreStore, read_episode
from socnav_stream.testing import wait_until


def test_demo_runs_archives_and_scores(tmp_path):
    archive = tmp_path / "data"
    proc = subprocess.run([sys.executable, "-m", "socnav_stream.cli", "demo", "--duration", "25", "--rate", "max",
                           "--archive", str(archive)], capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "NOT a human-aligned metric" in out and "sn26-gru-" in out
    rows = [line for line in out.splitlines() if line.startswith("robot0") and "recording..." not in line]
    assert len(rows) >= 3
    assert "Foxglove" in out and str(archive) in out
    mcaps = sorted(archive.rglob("*.mcap"))
    assert len(mcaps) == len(rows)
    for m in mcaps:
        with open(m, "rb") as fh:  # a complete, indexed-or-linear MCAP the stock reader opens
            reader = make_reader(fh)
            topics = {c.topic for c in reader.get_summary().channels.values()}
        assert {"/robot", "/humans", "/objects", "/task", "/env"} <= topics
        ep = read_episode(m)
        assert ep.trajectory is not None and ep.meta["socnav.close"]["reason"]
        ref = Layout(archive).parse(m)
        assert ref is not None and ScoreStore(Layout(archive)).get(ref)
    assert "Traceback" not in proc.stderr


def test_demo_ctrl_c_keeps_closed_episodes(tmp_path):
    archive = tmp_path / "data"
    proc = subprocess.Popen([sys.executable, "-m", "socnav_stream.cli", "demo", "--duration", "600", "--rate", "4",
                             "--archive", str(archive)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def closed_and_open() -> bool:  # Ctrl-C while some episodes are archived and others still open
        closed, active = list(archive.rglob("*.mcap")), list(archive.rglob("*.active"))
        return bool(closed) and bool(active) and len(closed) + len(active) >= 3

    wait_until(closed_and_open, 120, message="closed and open episodes in the demo's archive")
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err  # interrupted, after a clean shutdown
    assert "episodes archived and scored" in out
    assert not list(archive.rglob("*.active"))  # every open episode was closed and archived
    mcaps = list(archive.rglob("*.mcap"))
    assert len(mcaps) >= 3
    layout = Layout(archive)
    assert all(ScoreStore(layout).get(layout.parse(m)) for m in mcaps)  # type: ignore[arg-type]
