"""Fleet operations with real processes: sharded aggregators and workers, liveliness, router restart."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter

from conftest import free_port, spawn_cli, stop_proc, wait_for

from socnav_stream.aggregator.assembly import Rules
from socnav_stream.aggregator.service import AggregatorService
from socnav_stream.bus import open_session
from socnav_stream.producer import Producer
from socnav_stream.wire import keys

CLI = [sys.executable, "-m", "socnav_stream.cli"]


def _alive(session, role: str) -> list[str]:
    return [str(r.ok.key_expr) for r in session.liveliness().get(keys.alive(role, "**"), timeout=1.0)
            if r.ok is not None]


def _collect(session, key):
    items: list[dict] = []
    session.declare_subscriber(key, lambda s: items.append(json.loads(s.payload.to_bytes())))
    return items


def test_two_aggregators_two_workers_simulated_fleet(tmp_path, small_model):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    archive = tmp_path / "archive"
    router = spawn_cli("router", "--listen", ep)
    procs = [router]
    try:
        time.sleep(1.0)
        watch = open_session(mode="client", connect=[ep])
        closed, scores = _collect(watch, keys.ALL_CLOSED), _collect(watch, keys.ALL_SCORES)
        for fleet in ("fleetA", "fleetB"):
            procs.append(spawn_cli("aggregator", "--archive", str(archive), "--keys", f"socnav/{fleet}/**", "--id",
                                f"agg-{fleet}", "--connect", ep, "--idle-timeout", "5"))
        for k in range(2):
            procs.append(spawn_cli("worker", "--shard", f"{k}/2", "--id", f"w{k}", "--model", str(small_model[0]),
                                "--connect", ep))
        assert wait_for(lambda: len(_alive(watch, "aggregator")) == 2 and len(_alive(watch, "worker")) == 2, 40)
        sims = [spawn_cli("simulate", "--fleet", fleet, "--robots", "2", "--duration", "45", "--rate", "max",
                       "--seed", str(i), "--connect", ep, "--settle", "1")
                for i, fleet in enumerate(("fleetA", "fleetB"))]
        for s in sims:
            assert s.wait(180) == 0, s.stderr.read().decode()
        time.sleep(2.0)
        assert wait_for(lambda: closed and len({c["episode"] for c in closed}) == len({s["episode"] for s in scores}),
                        90)
        status = subprocess.run([*CLI, "status", "--json", "--connect", ep, "--archive", str(archive)],
                                capture_output=True, text=True, timeout=60)
        watch.close()
    finally:
        logs = [stop_proc(p) for p in reversed(procs)]
    assert "Traceback" not in "".join(logs), logs
    per_episode = Counter((c["fleet"], c["robot"], c["episode"]) for c in closed)
    assert per_episode and max(per_episode.values()) == 1  # archived once
    assert {c["aggregator"] for c in closed if c["fleet"] == "fleetA"} == {"agg-fleetA"}
    assert {c["aggregator"] for c in closed if c["fleet"] == "fleetB"} == {"agg-fleetB"}
    scored = Counter((s["fleet"], s["robot"], s["episode"]) for s in scores)
    assert set(scored) == set(per_episode) and max(scored.values()) == 1  # scored once, no gap
    assert {s["worker"] for s in scores} == {"w0", "w1"}
    mcaps = list(archive.rglob("*.mcap"))
    assert len(mcaps) == len(per_episode)
    report = json.loads(status.stdout)
    assert len(report["alive"].get("aggregator", [])) == 2 and len(report["alive"].get("worker", [])) == 2
    assert {"aggregator/agg-fleetA", "aggregator/agg-fleetB", "worker/w0", "worker/w1"} <= set(report["services"])


def test_robot_lost_closes_its_episode(bus_pair, tmp_path):
    agg_session, robot_session = bus_pair
    closed = _collect(agg_session, keys.ALL_CLOSED)
    svc = AggregatorService(agg_session, tmp_path, rules=Rules(idle_timeout=60)).start()
    try:
        time.sleep(0.3)
        p = Producer(robot_session, "fleetA", "vanishing")
        p.task(3.0, 0.0, task_id="t", t=0.0)
        for k in range(5):
            p.robot(0.1 * k, 0.0, 0.0, t=0.1 * k)
        time.sleep(0.3)
        p.close()  # the robot's liveliness token disappears mid-episode
        assert wait_for(lambda: closed, 10)
    finally:
        svc.stop()
    assert closed[0]["reason"] == "robot-lost" and closed[0]["frames"] == 5


def test_router_restart_loss_is_bounded_and_reported(tmp_path):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    archive = tmp_path / "archive"
    router = spawn_cli("router", "--listen", ep)
    agg = None
    try:
        time.sleep(1.0)
        agg = spawn_cli("aggregator", "--archive", str(archive), "--connect", ep, "--idle-timeout", "30",
                        "--id", "aggr")
        robot_session = open_session(mode="client", connect=[ep])
        watch = open_session(mode="client", connect=[ep])
        closed, errors = _collect(watch, keys.ALL_CLOSED), _collect(watch, keys.ALL_ERRORS)
        assert wait_for(lambda: _alive(watch, "aggregator"), 30)
        p = Producer(robot_session, "fleetA", "steady")
        p.task(9.0, 0.0, task_id="t", t=0.0)
        sent = 0
        for k in range(20):
            p.robot(0.05 * k, 0.0, 0.0, t=0.05 * k)
            sent += 1
            time.sleep(0.05)
        os.killpg(router.pid, signal.SIGKILL)
        router.wait(10)
        outage_start = sent
        for k in range(20, 40):  # the router is down: these cannot be delivered
            p.robot(0.05 * k, 0.0, 0.0, t=0.05 * k)
            sent += 1
            time.sleep(0.05)
        router = spawn_cli("router", "--listen", ep)
        assert wait_for(lambda: _alive(watch, "aggregator") and _alive(watch, "robot"), 30)
        time.sleep(1.0)
        for k in range(40, 400):
            p.robot(0.05 * k, 0.0, 0.0, t=0.05 * k)
            sent += 1
            time.sleep(0.01)
        p.end("done", t=20.0)
        assert wait_for(lambda: closed, 20)
        watch.close()
        robot_session.close()
    finally:
        if agg is not None:
            stop_proc(agg)
        stop_proc(router)
    (ann,) = closed
    assert ann["reason"] == "done"
    lost = ann["lost_samples"]
    assert ann["frames"] + lost == sent  # every sample is either archived or counted as lost
    assert lost >= sent - outage_start - 360 and lost > 0  # the outage cost something, and it was noticed
    assert lost <= sent - outage_start  # ...but nothing from before the outage
    assert any(e["kind"] == "lost" and e["robot"] == "steady" for e in errors) or ann["lost_samples"] > 0
