"""The test helpers of `socnav_stream.testing`, on their own and driving the aggregator core without a bus."""

from __future__ import annotations

import json
import threading

import pytest

from socnav_stream.aggregator.core import Aggregator
from socnav_stream.sim import example_trajectory
from socnav_stream.testing import (
    Clock,
    CollectingSink,
    TrajectoryStore,
    key_matches,
    samples_from_trajectory,
    wait_until,
)
from socnav_stream.wire import keys
from socnav_stream.wire.messages import EpisodeClosed, RobotSample


def test_wait_until_returns_the_value_or_fails_naming_what_it_waited_for():
    calls = iter([0, [], "ready"])
    assert wait_until(lambda: next(calls), timeout=5, interval=0.001) == "ready"
    with pytest.raises(AssertionError, match=r"timed out after 0.05 s waiting for the moon; last value: None"):
        wait_until(lambda: None, timeout=0.05, interval=0.01, message="the moon")


def test_clock_moves_only_when_told():
    clock = Clock(start=5.0, wall=100.0)
    assert (clock.monotonic(), clock.time(), clock()) == (5.0, 100.0, 100.0)
    clock.advance(1.5)
    assert (clock.monotonic(), clock.time_ns()) == (6.5, 101_500_000_000)
    clock.set(10.0)
    assert (clock.monotonic(), clock.time()) == (10.0, 105.0)
    with pytest.raises(ValueError):
        clock.advance(-1)


def test_key_matches_follows_zenoh():
    assert key_matches(keys.ALL_CLOSED, keys.closed("f", "r", "e1"))
    assert not key_matches(keys.ALL_CLOSED, keys.score("f", "r", "e1"))
    assert key_matches("socnav/**", "socnav/f/r/robot") and not key_matches("socnav/*", "socnav/f/r")


def test_collecting_sink_filters_decodes_and_waits_across_threads():
    sink = CollectingSink()
    sink(keys.stream("f", "r", "robot"), json.dumps({"t": 1.0, "x": 0.0, "y": 0.0, "angle": 0.0}).encode())
    sink.publish(keys.errors("f", "r"), b'{"x": 1}')
    assert sink.count() == 2 and sink.count(keys.ALL_ERRORS) == 1
    assert [m.t for m in sink.decoded(RobotSample, "socnav/*/*/robot")] == [1.0]
    assert sink.json(keys.ALL_ERRORS) == [{"x": 1}]
    sink.publish(keys.status("aggregator", "a1"), b'{"id": "a1"}')  # "**" misses @svc chunks; None does not
    assert sink.count() == 3 and sink.count("socnav/**") == 2 and sink.json(keys.ALL_STATUS) == [{"id": "a1"}]
    threading.Timer(0.05, sink.publish, (keys.closed("f", "r", "e"), b"{}")).start()
    assert sink.wait_for(lambda s: s.count(keys.ALL_CLOSED), timeout=10) == 1
    with pytest.raises(AssertionError, match="a score"):
        sink.wait_for(lambda s: s.count(keys.ALL_SCORES), timeout=0.05, message="a score")


def test_trajectory_store_serves_and_records_fetches():
    store = TrajectoryStore({("f", "r", "e1"): {"sequence": []}})
    assert json.loads(store("f", "r", "e1") or b"") == {"sequence": []}
    assert store("f", "r", "nope") is None and store.calls == [("f", "r", "e1"), ("f", "r", "nope")]


def test_samples_from_trajectory_drive_the_aggregator_core_without_a_bus(tmp_path):
    traj = example_trajectory()
    samples = samples_from_trajectory(traj, "fleetA", "r1", task_id="t1")
    streams = [k.rsplit("/", 1)[1] for k, _, _ in samples]
    assert streams[:3] == ["env", "task", "episode"] and streams[-1] == "episode"
    assert streams.count("robot") == len(traj["sequence"])
    assert [t for _, _, t in samples] == sorted(t for _, _, t in samples)  # in time order, as a robot sends
    sink, clock = CollectingSink(), Clock()
    core = Aggregator(tmp_path, sink, clock=clock)
    for key, payload, t in samples:
        clock.set(t)
        core.handle_sample(key, payload, rx=t)
    (closed,) = sink.decoded(EpisodeClosed, keys.ALL_CLOSED)
    assert closed.frames == len(traj["sequence"]) and closed.reason == "replay finished"
    # the same file again, shifted: a second episode (a new task id opens it)
    for key, payload, t in samples_from_trajectory(traj, "fleetA", "r1", task_id="t2", t_offset=100.0):
        clock.set(t)
        core.handle_sample(key, payload, rx=t)
    assert sink.count(keys.ALL_CLOSED) == 2
