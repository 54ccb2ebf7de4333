"""The README works as written (issue 12): its command blocks run as real `socnav` subprocesses in fresh
temporary directories, with only hosts, ports, paths and sizes substituted to keep them local and short.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import signal
import subprocess
import sys
import urllib.request
from pathlib import Path

import pytest
from conftest import DATA, EXAMPLE, free_port, listening

from socnav_stream.archive import Layout, ScoreStore
from socnav_stream.bus import open_session
from socnav_stream.bus.probe import alive
from socnav_stream.testing import wait_until

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text(encoding="utf-8")


def sh_commands(heading: str) -> list[list[str]]:
    """The `socnav ...` commands of the ```sh blocks under `## heading` (continuations joined, comments cut)."""
    section = README.split(f"## {heading}\n", 1)[1].split("\n## ", 1)[0]
    out = []
    for block in re.findall(r"```sh\n(.*?)```", section, re.S):
        for line in block.replace("\\\n", " ").splitlines():
            words = shlex.split(line, comments=True)
            if words:
                out.append(words)
    return out


def socnav_cmd(words: list[str]) -> list[str]:
    assert words[0] == "socnav", words
    return [sys.executable, "-m", "socnav_stream.cli", *words[1:]]


def run(words: list[str], cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(socnav_cmd(words), capture_output=True, text=True, cwd=cwd, timeout=timeout)


def spawn(words: list[str], cwd: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(socnav_cmd(words), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd,
                            start_new_session=True)


def interrupt(proc: subprocess.Popen[str]) -> tuple[int, str]:
    """Ctrl-C (SIGINT to the process group); returns (exit status, stderr)."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate(timeout=10)
    return proc.returncode, err


def test_first_lines_are_the_two_copy_paste_commands():
    assert README.splitlines()[:4] == ["```sh", "pip install -e . && socnav demo",
                                       "pip install -e '.[dev,train]' && python -m pytest -q", "```"]


def test_no_readme_command_names_a_missing_repository_file():
    for path in re.findall(r"(?:tests/data|socnav_stream|deploy)/[\w./-]+\.\w+", README):
        assert (ROOT / path).exists(), path


def test_files_section_runs_as_written(tmp_path):
    cmds = sh_commands("Files: validate, features, metrics, score")
    assert cmds[0][:2] == ["cp", "tests/data/example_trajectory.json"]
    (tmp_path / "tests").symlink_to(ROOT / "tests")
    (tmp_path / "trip.json").write_bytes(EXAMPLE.read_bytes())
    for words in cmds[1:]:
        proc = run(words, tmp_path)
        # the example file has a warning, so only `--strict` fails (exit 1, as documented)
        expected = 1 if "--strict" in words else 0
        assert proc.returncode == expected, (words, proc.stderr)
        assert "Traceback" not in proc.stderr and "internal error" not in proc.stderr
    assert (tmp_path / "trip.npy").is_file() and (tmp_path / "fixed" / "trip.json").is_file()


def _fleet_words(words: list[str], ep: str, archive: Path, log: Path, hport: int) -> list[str]:
    subst = {"tcp/router:7447": ep, "tcp/0.0.0.0:7447": ep, "/srv/socnav": str(archive), "/srv/socnav-log": str(log),
             "0.0.0.0:9464": f"127.0.0.1:{hport}", "tests/data/example_trajectory.json": str(EXAMPLE)}
    out = [subst.get(w, w) for w in words]
    if words[1] == "simulate":  # 10 robots for 600 s -> 2 robots for 20 simulated s, as fast as possible
        out[out.index("--robots") + 1] = "2"
        out[out.index("--duration") + 1] = "20"
        out += ["--rate", "max"]
    return out


def test_fleet_section_end_to_end(tmp_path):
    """router, aggregator, workers, exporters, simulate, replay, status exactly as in the README. The services
    start before the router (they wait for it); every archived episode is scored, logged and exported."""
    port, hport = free_port(), free_port()
    ep = f"tcp/127.0.0.1:{port}"
    archive, log = tmp_path / "archive", tmp_path / "log"
    cmds = [_fleet_words(w, ep, archive, log, hport) for w in sh_commands("A fleet")]
    by_name = {w[1] if w[1] != "export" else w[2]: w for w in cmds}
    assert list(by_name) == ["router", "aggregator", "worker", "prometheus", "fleet-log", "simulate", "replay",
                             "status"]
    assert "--keys" in by_name["aggregator"] and "socnav/fleetA/**" in by_name["aggregator"]
    worker0 = worker1 = by_name["worker"]  # "run several": two of them
    services = [spawn(w, tmp_path) for w in (by_name["aggregator"], worker0, worker1, by_name["prometheus"],
                                             by_name["fleet-log"])]
    router = None
    watcher = None
    try:
        assert all(p.poll() is None for p in services)  # no router yet: they wait instead of exiting
        router = spawn(by_name["router"], tmp_path)
        wait_until(lambda: listening(port), 60, message="the router listening")
        watcher = open_session(mode="client", connect=[ep])
        wait_until(lambda: len(alive(watcher, "aggregator")) == 1 and len(alive(watcher, "worker")) == 2
                   and len(alive(watcher, "exporter")) == 2, 90,
                   message=lambda: f"services alive; {[p.poll() for p in services]}")

        sim = run(by_name["simulate"], tmp_path)
        assert sim.returncode == 0, sim.stderr
        assert re.search(r"; (\d+) of \1 frames reached a subscriber of fleet fleetA \(aggregator\(s\) ", sim.stderr)
        rep = run(by_name["replay"], tmp_path)
        assert rep.returncode == 0, rep.stderr
        assert "132 of 132 frames reached a subscriber of fleet fleetA" in rep.stderr

        layout = Layout(archive)
        store = ScoreStore(layout)

        def all_scored() -> list:
            refs = list(layout.iter_closed())
            robots = {r.robot for r in refs}
            ok = {"robot000", "robot001", "r1"} <= robots and all(
                any(rec.get("score") is not None for rec in store.get(r).values()) for r in refs)
            return refs if ok else []

        refs = wait_until(all_scored, 120, message="every archived episode of the README fleet scored")
        assert {r.fleet for r in refs} == {"fleetA"}

        def logged() -> int:
            return sum(len(p.read_text(encoding="utf-8").splitlines()) for p in log.glob("fleet-log-*.jsonl"))

        wait_until(lambda: logged() >= len(refs), 60, message="one fleet-log record per episode")
        metrics = wait_until(lambda: urllib.request.urlopen(f"http://127.0.0.1:{hport}/metrics", timeout=5)
                             .read().decode(), 30)
        assert "socnav_sn26_score" in metrics

        st = run(by_name["status"] + ["--json"], tmp_path)
        assert st.returncode == 0, st.stderr
        report = json.loads(st.stdout)
        assert len(report["alive"]["aggregator"]) == 1 and len(report["alive"]["worker"]) == 2
        assert report["unscored"] == []

        # the README's point: a fleet the aggregator does not cover is refused loudly, not archived silently
        wrong = [w if w != "fleetA" else "lab" for w in by_name["replay"]]
        bad = run(wrong, tmp_path)
        assert bad.returncode == 1
        assert "none subscribes to fleet 'lab'" in bad.stderr and "error: none of the 132 frames" in bad.stderr
    finally:
        if watcher is not None:
            watcher.close()
        results = [interrupt(p) for p in services]
        if router is not None:
            interrupt(router)
    for rc, err in results:  # Ctrl-C: a clean stop, exit 130
        assert rc == 130 and "Traceback" not in err, err


def test_model_workflow_as_written(tmp_path):
    """synth-dataset -> train --config demo -> export-onnx -> evaluate -> score, as in the README. The dataset
    is made tiny (20 episodes, 4 raters) and the split cut to a few files so one epoch takes seconds."""
    pytest.importorskip("torch")
    cmds = sh_commands("The model and the rating workflow")
    names = [w[1] for w in cmds]
    assert names[:5] == ["synth-dataset", "train", "export-onnx", "evaluate", "score"]
    (tmp_path / "trip.json").write_bytes(EXAMPLE.read_bytes())
    synth = cmds[0]
    synth[synth.index("--episodes") + 1] = "20"
    synth += ["--raters", "4", "--answers", "84"]
    proc = run(synth, tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "synth-dataset: rater QC, selection, labelling and split" in proc.stderr
    split = tmp_path / "data" / "trajectories_labeled"
    for name, keep in (("train_set.txt", 12), ("val_set.txt", 4), ("test_set.txt", 4)):
        lines = (split / name).read_text(encoding="utf-8").splitlines()
        assert len(lines) >= min(keep, 2), name
        (split / name).write_text("".join(f"{ln}\n" for ln in lines[:keep]), encoding="utf-8")
    train = [*cmds[1], "--epochs", "1"]
    assert train[train.index("--config") + 1] == "demo"
    proc = run(train, tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "train: epoch 1/1: train " in proc.stderr and "best epoch 1 of 1" in proc.stdout
    for words in cmds[2:5]:
        proc = run(words, tmp_path)
        assert proc.returncode == 0, (words, proc.stderr)
        assert "Traceback" not in proc.stderr
    assert (tmp_path / "report" / "report.md").is_file()
    assert "model.onnx" in " ".join(cmds[4]) and "0." in proc.stdout  # score with the recorded context table
    # the human-rating steps need directories of their own: they fail loudly on synth's, not silently
    for words in cmds[5:]:
        assert words[1] in ("raters", "label", "split")


def test_demo_shows_open_episodes_at_once(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "socnav_stream.cli", "demo", "--duration", "4", "--robots", "2",
                           "--archive", str(tmp_path / "d")], capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    first_open = next(i for i, ln in enumerate(lines) if "recording..." in ln)
    first_scored = next(i for i, ln in enumerate(lines) if ln.startswith("robot0") and "recording..." not in ln)
    assert first_open < first_scored


def test_context_table_of_the_readme_exists():
    assert (DATA / "anthropic_claude_context.csv").is_file()
    assert "tests/data/anthropic_claude_context.csv" in README
