"""kill -9 / SIGTERM of a real aggregator process mid-episode, then restart: the episode is resumed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import pytest
from conftest import free_port, wait_for

from socnav_stream.archive import read_episode
from socnav_stream.bus import open_session
from socnav_stream.context import demo_table
from socnav_stream.producer import Producer
from socnav_stream.sn26 import Scorer
from socnav_stream.testing import CollectingSink, wait_until
from socnav_stream.wire import keys
from socnav_stream.worker.service import WorkerService


def _aggregator(archive, port, *extra):
    cmd = [sys.executable, "-m", "socnav_stream.cli", "aggregator", "--archive", str(archive),
           "--connect", f"tcp/127.0.0.1:{port}", "--id", "agg-crash", "--idle-timeout", "60",
           "--flush-interval", "0.2", *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)


def _alive(session):
    return [str(r.ok.key_expr) for r in session.liveliness().get(keys.alive("aggregator", "**"), timeout=1.0)
            if r.ok is not None]


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["kill-9", "sigterm"])
def test_restart_resumes_the_open_episode_and_scores_it_once(tmp_path, small_model, sig):
    """kill -9 or SIGTERM mid-episode, restart: the episode continues (same id, resumed from its .active
    journal), closes with its real outcome, holds every sample and is scored exactly once."""
    port = free_port()
    archive = tmp_path / "archive"
    session = open_session(listen=[f"tcp/127.0.0.1:{port}"])
    closed, scores = [], []
    session.declare_subscriber(keys.ALL_CLOSED, lambda s: closed.append(json.loads(s.payload.to_bytes())))
    session.declare_subscriber(keys.ALL_SCORES, lambda s: scores.append(json.loads(s.payload.to_bytes())))
    statuses = CollectingSink()
    session.declare_subscriber(keys.status("aggregator", "agg-crash"), statuses.on_sample)
    proc = _aggregator(archive, port)
    worker = None
    n, m = 40, 25
    try:
        assert wait_for(lambda: _alive(session), 30), proc.stderr.read1().decode() if proc.poll() else "no token"
        producer = Producer(session, "fleetA", "crashy")
        producer.environment([[0, -2, 10, -2]], t=0.0)
        producer.task(8.0, 0.0, task_id="t1", context="A delivery robot is navigating in a museum.", t=0.0)
        producer.start("run-1", t=0.0)
        for k in range(n):
            producer.humans([(1, 3.0, 1.0, 0.0)], t=0.1 * k)
            producer.robot(0.1 * k, 0.0, 0.0, t=0.1 * k)

        def on_disk() -> list | None:  # everything sent so far is flushed (0.2 s interval) into the .active file
            found = list(archive.rglob("*.mcap.active"))
            streams = [s.stream for s in read_episode(found[0]).samples] if len(found) == 1 else []
            return found if streams.count("robot") == n and streams.count("humans") == n else None

        active = wait_until(on_disk, 20, message=f"{n} robot and {n} humans samples flushed to the .active file")
        os.killpg(proc.pid, sig)
        proc.wait(30)
        assert list(archive.rglob("*.mcap.active")) == active  # left open for the next start
        assert not closed
        worker = WorkerService(session, Scorer(small_model[0], context_table=demo_table()), ident="wr").start()
        proc = _aggregator(archive, port)
        mark = len(statuses)
        statuses.wait_for(lambda st: any(a.get("open_episodes") == {"fleetA/crashy": "run-1"}
                                         for a in st.json()[mark:]), 40, message="the episode resumed")
        for k in range(n, n + m):  # the robot goes on: the same episode continues
            producer.humans([(1, 3.0, 1.0, 0.0)], t=0.1 * k)
            producer.robot(0.1 * k, 0.0, 0.0, t=0.1 * k)
        producer.end("goal reached", t=0.1 * (n + m))
        assert wait_for(lambda: closed and scores, 40)
        mark = len(statuses)
        statuses.wait_for(lambda st: any(not a.get("queue_depth") and not a.get("open_episodes")
                                         and a.get("counters", {}).get("scores_recorded") == 1
                                         for a in st.json()[mark:]), 20, message="the score recorded")
    finally:
        if worker is not None:
            worker.stop()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(20)
        session.close()
    (ann,) = closed
    assert ann["episode"] == "run-1" and ann["reason"] == "goal reached" and ann["frames"] == n + m
    assert ann["lost_samples"] == 0
    traj = json.loads(open(ann["archive"]["trajectory"]).read())
    assert [f["timestamp"] for f in traj["sequence"]] == [0.1 * k for k in range(n + m)]
    assert all(f["people"] for f in traj["sequence"])
    assert traj["walls"] == [[0, -2, 10, -2]]
    assert not list(archive.rglob("*.active*"))
    assert len(scores) == 1 and scores[0]["episode"] == "run-1" and scores[0]["reason"] == "goal reached"
    assert scores[0]["score"] is not None and scores[0]["steps"] >= 2
