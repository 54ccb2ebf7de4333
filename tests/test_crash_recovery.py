"""kill -9 of a real aggregator process mid-episode, then restart: the .active file is recovered."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

from conftest import free_port, wait_for

from socnav_stream.bus import open_session
from socnav_stream.context import demo_table
from socnav_stream.producer import Producer
from socnav_stream.sn26 import Scorer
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


def test_kill_minus_9_then_recover_and_score_once(tmp_path, small_model):
    port = free_port()
    archive = tmp_path / "archive"
    session = open_session(listen=[f"tcp/127.0.0.1:{port}"])
    closed, scores = [], []
    session.declare_subscriber(keys.ALL_CLOSED, lambda s: closed.append(json.loads(s.payload.to_bytes())))
    session.declare_subscriber(keys.ALL_SCORES, lambda s: scores.append(json.loads(s.payload.to_bytes())))
    proc = _aggregator(archive, port)
    worker = None
    try:
        assert wait_for(lambda: _alive(session), 30), proc.stderr.read1().decode() if proc.poll() else "no token"
        producer = Producer(session, "fleetA", "crashy")
        producer.environment([[0, -2, 10, -2]], t=0.0)
        producer.task(8.0, 0.0, task_id="t1", context="A delivery robot is navigating in a museum.", t=0.0)
        producer.start(t=0.0)
        n = 40
        for k in range(n):
            producer.humans([(1, 3.0, 1.0, 0.0)], t=0.1 * k)
            producer.robot(0.1 * k, 0.0, 0.0, t=0.1 * k)
            time.sleep(0.005)
        time.sleep(1.0)  # longer than the 0.2 s flush interval: everything sent so far is on disk
        active = list(archive.rglob("*.mcap.active"))
        assert len(active) == 1
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
        assert list(archive.rglob("*.mcap.active")) == active  # left behind by the kill
        assert not closed
        worker = WorkerService(session, Scorer(small_model[0], context_table=demo_table()), ident="wr").start()
        proc = _aggregator(archive, port)
        assert wait_for(lambda: closed and scores, 40)
        time.sleep(1.0)
    finally:
        if worker is not None:
            worker.stop()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(20)
        session.close()
    (ann,) = closed
    assert ann["reason"] == "recovered" and ann["frames"] == n
    traj = json.loads(open(ann["archive"]["trajectory"]).read())
    assert [f["timestamp"] for f in traj["sequence"]] == [0.1 * k for k in range(n)]
    assert all(f["people"] for f in traj["sequence"])
    assert traj["walls"] == [[0, -2, 10, -2]]
    assert not list(archive.rglob("*.active*"))
    assert len(scores) == 1 and scores[0]["episode"] == ann["episode"] and scores[0]["reason"] == "recovered"
    assert scores[0]["score"] is not None and scores[0]["steps"] >= 2
