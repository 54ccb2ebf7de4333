"""Producer → Zenoh → aggregator → archive → worker → score, on real loopback sessions."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import CONTEXT_CSV, EXAMPLE, MUSEUM, alive, queryable, subscribed, wait_for

from socnav_stream import load_table, read_trajectory
from socnav_stream.aggregator.assembly import Rules
from socnav_stream.aggregator.service import AggregatorService
from socnav_stream.archive import Layout, ScoreStore, read_episode
from socnav_stream.producer import Producer, replay_trajectory
from socnav_stream.sn26 import Scorer
from socnav_stream.testing import CollectingSink, wait_until
from socnav_stream.wire import keys
from socnav_stream.worker.service import WorkerService, in_shard


class Collector:
    def __init__(self, session, key):
        self.items: list[dict] = []
        self.sub = session.declare_subscriber(key, lambda s: self.items.append(json.loads(s.payload.to_bytes())))


@pytest.fixture
def scorer(small_model, shared_data):
    return Scorer(small_model[0], context_table=load_table(CONTEXT_CSV))


def test_replay_round_trip_and_score_equals_offline(bus_pair, tmp_path, scorer, shared_data):
    agg_session, robot_session = bus_pair
    closed = Collector(agg_session, keys.ALL_CLOSED)
    scores = Collector(agg_session, keys.ALL_SCORES)
    agg = AggregatorService(agg_session, tmp_path / "archive", rules=Rules(idle_timeout=3)).start()
    worker = WorkerService(agg_session, scorer, ident="w1").start()
    try:
        wait_until(lambda: subscribed(robot_session, keys.stream("fleetA", "r1", "episode")), 10,
                   message="the aggregator's subscription seen by the robot's session")
        producer = Producer(robot_session, "fleetA", "r1")
        traj = read_trajectory(EXAMPLE)
        replay_trajectory(producer, traj, rate=None, context=MUSEUM)
        assert wait_for(lambda: scores.items, 20)
    finally:
        worker.stop()
        agg.stop()
    (ann,) = closed.items
    assert ann["reason"] == "replay finished" and ann["frames"] == 132
    archived = json.loads(Path(ann["archive"]["trajectory"]).read_text())
    # the frames equal the input's (shape type is canonical lower case)
    assert archived["sequence"] == traj.to_json_dict()["sequence"]
    assert archived["walls"] == traj.to_json_dict()["walls"]
    assert archived["context_description"] == MUSEUM
    (res,) = scores.items
    offline = scorer.score(traj, MUSEUM)
    assert res["score"] == pytest.approx(offline.value, abs=1e-6)
    assert res["model_id"] == offline.model_id and res["steps"] == 84
    assert res["metrics"]["min_dist_human"] == pytest.approx(offline.metrics["min_dist_human"])
    # the aggregator recorded the score in the archive's score record; the MCAP stays as closed (final)
    layout = Layout(tmp_path / "archive")
    ref = layout.parse(ann["archive"]["trajectory"])
    assert ref is not None
    assert wait_for(lambda: ScoreStore(layout).has(ref, res["model_id"]), 5)
    meta = read_episode(ann["archive"]["mcap"]).meta
    assert f"socnav.score.{res['model_id']}" not in meta and meta["socnav.close"]["reason"] == "replay finished"


def test_late_joining_aggregator_gets_latched_env_and_task(bus_pair, tmp_path):
    agg_session, robot_session = bus_pair
    producer = Producer(robot_session, "fleetA", "late")
    producer.environment([[0, 0, 5, 0]], t=0.0)
    producer.task(3.0, 0.0, task_id="t1", context=MUSEUM, t=0.0)
    wait_until(lambda: queryable(agg_session, keys.stream("fleetA", "late", "env")), 10,
               message="the producer's latched queryables seen by the aggregator's session")
    closed = Collector(agg_session, keys.ALL_CLOSED)
    agg = AggregatorService(agg_session, tmp_path, rules=Rules(idle_timeout=30, rate_limit=1e6)).start()
    try:
        # the aggregator queries the producers' latched env/task on start
        wait_until(lambda: agg.status().counters.get("samples", 0) >= 2, 10, message="latched env and task received")
        wait_until(lambda: subscribed(robot_session, keys.stream("fleetA", "late", "episode")), 10,
                   message="the aggregator's subscription seen by the robot's session")
        producer.start(t=0.0)
        for k in range(5):
            producer.robot(0.1 * k, 0.0, 0.0, t=0.1 * k)
        producer.end(t=0.5)
        assert wait_for(lambda: closed.items, 10)
    finally:
        agg.stop()
    traj = closed.items[0]["trajectory"]
    assert traj["walls"] == [[0, 0, 5, 0]] and traj["context_description"] == MUSEUM
    assert traj["sequence"][0]["goal"]["x"] == 3.0


def test_two_worker_shards_split_without_overlap_or_gap(bus_pair, tmp_path, scorer, shared_data):
    agg_session, robot_session = bus_pair
    scores = Collector(agg_session, keys.ALL_SCORES)
    agg = AggregatorService(agg_session, tmp_path, rules=Rules(idle_timeout=30, rate_limit=1e6)).start()
    w0 = WorkerService(agg_session, scorer, shard=(0, 2), ident="w0").start()
    w1 = WorkerService(robot_session, scorer, shard=(1, 2), ident="w1").start()
    n = 8
    try:
        wait_until(lambda: subscribed(robot_session, keys.stream("fleetA", "r2", "episode")), 10,
                   message="the aggregator's subscription seen by the robot's session")
        wait_until(lambda: alive(agg_session, keys.alive("worker", "w1")), 10,
                   message="worker w1 seen from the aggregator's session")
        producer = Producer(robot_session, "fleetA", "r2")
        traj = read_trajectory(EXAMPLE)
        for i in range(n):
            replay_trajectory(producer, traj, rate=None, task_id=f"t{i}", context=MUSEUM, t_offset=100.0 * i)
        assert wait_for(lambda: len(scores.items) >= n, 30)
        # both workers have handled every announcement (scored, failed, duplicate or other shard)
        handled = ("scored", "failed", "duplicates", "other_shard")
        wait_until(lambda: all(sum(w.status().counters.get(c, 0) for c in handled) >= n for w in (w0, w1)), 10,
                   message="both workers handled all announcements")
    finally:
        w0.stop()
        w1.stop()
        agg.stop()
    episodes = [r["episode"] for r in scores.items]
    assert len(episodes) == len(set(episodes)) == n
    by_worker = {r["worker"] for r in scores.items}
    for r in scores.items:
        shard = 0 if r["worker"] == "w0" else 1
        assert in_shard(r["fleet"], r["robot"], r["episode"], (shard, 2))
    assert by_worker <= {"w0", "w1"}


def test_worker_restart_catches_up_without_duplicates(bus_pair, tmp_path, scorer, shared_data):
    agg_session, robot_session = bus_pair
    archive = tmp_path / "archive"
    scores = Collector(agg_session, keys.ALL_SCORES)
    agg = AggregatorService(agg_session, archive, rules=Rules(idle_timeout=30, rate_limit=1e6)).start()
    try:
        wait_until(lambda: subscribed(robot_session, keys.stream("fleetA", "r3", "episode")), 10,
                   message="the aggregator's subscription seen by the robot's session")
        producer = Producer(robot_session, "fleetA", "r3")
        traj = read_trajectory(EXAMPLE)
        for i in range(3):  # no worker running: episodes are archived unscored
            replay_trajectory(producer, traj, rate=None, task_id=f"t{i}", context=MUSEUM, t_offset=50.0 * i)
        assert wait_for(lambda: len(list(archive.rglob("*.mcap"))) == 3, 10)
        w = WorkerService(agg_session, scorer, archive=archive, ident="wc").start()
        assert wait_for(lambda: len(scores.items) == 3, 20)
        w.stop()
        assert w.counters["caught_up"] == 3
        # a restarted worker finds every episode scored for its model and publishes nothing new
        w2_status = CollectingSink()
        status_sub = agg_session.declare_subscriber(keys.status("worker", "wc2"), w2_status.on_sample)
        w2 = WorkerService(agg_session, scorer, archive=archive, ident="wc2").start()
        w2_status.wait_for(lambda s: len(s) >= 1, 10, message="a status of the restarted worker (after catch-up)")
        status_sub.undeclare()
        w2.stop()
        assert w2.counters["caught_up"] == 0
    finally:
        agg.stop()
    assert len(scores.items) == 3
    assert len({r["episode"] for r in scores.items}) == 3


def test_large_episodes_are_announced_without_inline_trajectory_and_served_by_query(bus_pair, tmp_path,
                                                                                     shared_data):
    agg_session, robot_session = bus_pair
    closed = Collector(agg_session, keys.ALL_CLOSED)
    agg = AggregatorService(agg_session, tmp_path, rules=Rules(idle_timeout=30, inline_limit=0)).start()
    try:
        wait_until(lambda: subscribed(robot_session, keys.stream("fleetA", "big", "episode")), 10,
                   message="the aggregator's subscription seen by the robot's session")
        producer = Producer(robot_session, "fleetA", "big")
        traj = read_trajectory(EXAMPLE)
        replay_trajectory(producer, traj, rate=None, context=MUSEUM)
        assert wait_for(lambda: closed.items, 10)
        ann = closed.items[0]
        assert ann.get("trajectory") is None  # over the inline limit: not carried in the announcement
        replies = [r.ok for r in robot_session.get(keys.trajectory("fleetA", "big", ann["episode"]), timeout=5.0)
                   if r.ok is not None]
    finally:
        agg.stop()
    assert len(replies) == 1
    served = json.loads(replies[0].payload.to_bytes())
    assert served["sequence"] == traj.to_json_dict()["sequence"]
