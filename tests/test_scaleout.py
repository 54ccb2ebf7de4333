"""Fleet operations with real processes: sharded aggregators and workers, liveliness, router restart."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections import Counter

from conftest import free_port, listening, spawn_cli, stop_proc, subscribed, wait_for

from socnav_stream.aggregator.assembly import Rules
from socnav_stream.aggregator.service import AggregatorService
from socnav_stream.bus import open_session
from socnav_stream.producer import Producer
from socnav_stream.testing import CollectingSink, wait_until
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
        wait_until(lambda: listening(port), 30, message=f"the router listening on {ep}")
        watch = open_session(mode="client", connect=[ep])
        closed, scores = _collect(watch, keys.ALL_CLOSED), _collect(watch, keys.ALL_SCORES)
        statuses = CollectingSink()
        watch.declare_subscriber(keys.ALL_STATUS, statuses.on_sample)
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
        mark = len(statuses)
        # both aggregators report (in a status sent after the simulations ended) no open episode, nothing queued
        statuses.wait_for(lambda st: {a["id"] for a in st.json("socnav/@svc/aggregator/*/status")[mark:]
                                      if not a.get("open_episodes") and not a.get("queue_depth")}
                          >= {"agg-fleetA", "agg-fleetB"}, 60, message="both aggregators idle")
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
        wait_until(lambda: subscribed(robot_session, keys.stream("fleetA", "vanishing", "robot")), 10,
                   message="the aggregator's subscription seen by the robot's session")
        p = Producer(robot_session, "fleetA", "vanishing")
        p.task(3.0, 0.0, task_id="t", t=0.0)
        for k in range(5):
            p.robot(0.1 * k, 0.0, 0.0, t=0.1 * k)
        wait_until(lambda: svc.status().counters.get("samples", 0) >= 6, 10, message="task and 5 robot samples in")
        p.close()  # the robot's liveliness token disappears mid-episode
        assert wait_for(lambda: closed, 10)
    finally:
        svc.stop()
    assert closed[0]["reason"] == "robot-lost" and closed[0]["frames"] == 5


def test_router_restart_loses_nothing(tmp_path):
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    archive = tmp_path / "archive"
    router = spawn_cli("router", "--listen", ep)
    agg = None
    try:
        wait_until(lambda: listening(port), 30, message=f"the router listening on {ep}")
        agg = spawn_cli("aggregator", "--archive", str(archive), "--connect", ep, "--idle-timeout", "30",
                        "--id", "aggr")
        robot_session = open_session(mode="client", connect=[ep])
        watch = open_session(mode="client", connect=[ep])
        closed, errors = _collect(watch, keys.ALL_CLOSED), _collect(watch, keys.ALL_ERRORS)
        statuses = CollectingSink()
        watch.declare_subscriber(keys.status("aggregator", "aggr"), statuses.on_sample)
        assert wait_for(lambda: _alive(watch, "aggregator"), 30)
        wait_until(lambda: subscribed(robot_session, keys.stream("fleetA", "steady", "robot")), 10,
                   message="the aggregator's subscription seen by the robot's session")
        p = Producer(robot_session, "fleetA", "steady")
        p.task(9.0, 0.0, task_id="t", t=0.0)
        sent = 0
        for k in range(20):
            p.robot(0.05 * k, 0.0, 0.0, t=0.05 * k)
            sent += 1
        # everything sent before the outage has reached the aggregator (task + 20 robot samples)
        statuses.wait_for(lambda st: any(a["counters"].get("samples", 0) >= 21 for a in st.json()), 20,
                          message="the aggregator's status counting the 21 samples sent before the outage")
        os.killpg(router.pid, signal.SIGKILL)
        router.wait(10)
        outage_start = sent
        for k in range(20, 40):  # the router is down: these cannot be delivered
            p.robot(0.05 * k, 0.0, 0.0, t=0.05 * k)
            sent += 1
        router = spawn_cli("router", "--listen", ep)
        assert wait_for(lambda: _alive(watch, "aggregator") and _alive(watch, "robot"), 30)
        wait_until(lambda: subscribed(robot_session, keys.stream("fleetA", "steady", "robot")), 30,
                   message="the aggregator's subscription seen again through the restarted router")
        for k in range(40, 400):
            p.robot(0.05 * k, 0.0, 0.0, t=0.05 * k)
            sent += 1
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
    # the outage is far shorter than the producer's cache (30 s): the advanced subscriber recovers every
    # sample sent while the router was down (issue 9), nothing is lost, nothing is reported lost
    assert ann["frames"] == sent and lost == 0, (ann["frames"], lost, sent, outage_start)
    assert not any(e["kind"] == "lost" and e["robot"] == "steady" for e in errors)
