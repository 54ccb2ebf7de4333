"""Episode rules of the aggregator core, driven sample by sample (real archive files, no mocks).

Zenoh transport is covered in test_stream_roundtrip.py; here the same `Aggregator` class is fed
directly so each rule can be pinned to exact timestamps.
"""

from __future__ import annotations

import json

import pytest

from socnav_stream.aggregator.assembly import Rules
from socnav_stream.aggregator.core import Aggregator
from socnav_stream.archive import read_episode
from socnav_stream.wire import keys
from socnav_stream.wire.codec import decode
from socnav_stream.wire.messages import EpisodeClosed, ErrorRecord

F, R = "fleetA", "r1"


class Bus:
    def __init__(self):
        self.sent: list[tuple[str, bytes]] = []

    def __call__(self, key: str, payload: bytes) -> None:
        self.sent.append((key, payload))

    def closed(self) -> list[EpisodeClosed]:
        return [decode(EpisodeClosed, p, 1 << 30) for k, p in self.sent if k.endswith("/closed")]

    def errors(self) -> list[ErrorRecord]:
        return [decode(ErrorRecord, p) for k, p in self.sent if k.endswith("errors")]


@pytest.fixture
def agg(tmp_path):
    bus = Bus()
    a = Aggregator(tmp_path, bus, rules=Rules(idle_timeout=20.0, max_duration=5.0, staleness=0.5,
                                              reorder_window=0.5, flush_interval=0.0))
    a.bus = bus  # type: ignore[attr-defined]
    return a


def send(a: Aggregator, stream: str, body: dict, rx: float = 0.0, robot: str = R) -> None:
    a.handle_sample(keys.stream(F, robot, stream), json.dumps(body).encode(), rx=rx)


def robot(t: float, x: float = 0.0) -> dict:
    return {"t": t, "x": x, "y": 0.0, "angle": 0.0}


def task(t: float = 0.0, tid: str = "a", x: float = 5.0) -> dict:
    return {"t": t, "task_id": tid, "x": x, "y": 0.0, "context": "A delivery robot is navigating in a museum."}


def test_start_end_and_frame_assembly(agg):
    send(agg, "env", {"t": 0.0, "walls": [[0, -3, 10, -3]]})
    send(agg, "task", task())
    send(agg, "episode", {"t": 0.0, "action": "start"})
    send(agg, "humans", {"t": 0.0, "people": [{"id": 1, "x": 2.0, "y": 1.0, "angle": 0.0}]})
    for k in range(5):
        send(agg, "robot", robot(0.1 * k, 0.1 * k), rx=0.1 * k)
    send(agg, "episode", {"t": 0.5, "action": "end", "reason": "goal reached"})
    (ep,) = agg.bus.closed()
    assert ep.reason == "goal reached" and ep.frames == 5
    traj = ep.trajectory
    assert traj["walls"] == [[0, -3, 10, -3]]
    assert traj["context_description"] == "A delivery robot is navigating in a museum."
    seq = traj["sequence"]
    assert [f["timestamp"] for f in seq] == [0.0, 0.1, 0.2, 0.30000000000000004, 0.4]
    assert seq[0]["people"] == [{"id": 1, "x": 2.0, "y": 1.0, "angle": 0.0}]
    # sample-and-hold: humans at t=0 are used up to t=0.5 (staleness), so every frame here has the person
    assert all(len(f["people"]) == 1 for f in seq)
    assert seq[0]["goal"]["x"] == 5.0 and seq[0]["goal"]["pos_threshold"] == 0.3
    # the archive: an MCAP with every raw sample and the trajectory attachment, plus the JSON
    mcap = read_episode(ep.archive.mcap)
    assert not mcap.truncated and mcap.trajectory == traj
    assert [s.stream for s in mcap.samples].count("robot") == 5
    assert mcap.meta["socnav.close"]["reason"] == "goal reached"
    assert json.loads(open(ep.archive.trajectory).read()) == traj


def test_staleness_limits_sample_and_hold(agg):
    send(agg, "task", task())
    send(agg, "humans", {"t": 0.0, "people": [{"id": 1, "x": 2.0, "y": 1.0, "angle": 0.0}]})
    for k, t in enumerate((0.0, 0.4, 0.6, 1.0)):
        send(agg, "robot", robot(t), rx=k * 0.1)
    send(agg, "episode", {"t": 1.0, "action": "end"})
    seq = agg.bus.closed()[0].trajectory["sequence"]
    assert [len(f["people"]) for f in seq] == [1, 1, 0, 0]  # 0.6 s after the humans sample: stale


def test_reorder_window_and_late_samples(agg):
    send(agg, "task", task())
    for t in (0.0, 0.2, 0.4):
        send(agg, "robot", robot(t, t))
    send(agg, "robot", robot(0.1, 0.1))  # out of order but within 0.5 s: put in place
    send(agg, "robot", robot(1.0, 1.0))
    send(agg, "robot", robot(0.3, 0.3))  # 0.7 s older than the newest: late, archived raw, not used
    send(agg, "episode", {"t": 1.0, "action": "end"})
    (ep,) = agg.bus.closed()
    assert [f["timestamp"] for f in ep.trajectory["sequence"]] == [0.0, 0.1, 0.2, 0.4, 1.0]
    assert ep.late_samples == 1 and agg.counters["late"] == 1
    raw = [json.loads(s.payload)["t"] for s in read_episode(ep.archive.mcap).samples if s.stream == "robot"]
    assert 0.3 in raw  # nothing received is lost


def test_idle_timeout(agg):
    send(agg, "task", task())
    send(agg, "robot", robot(0.0), rx=99.9)
    send(agg, "robot", robot(0.1), rx=100.0)
    agg.tick(119.0)
    assert not agg.bus.closed()
    agg.tick(120.5)
    (ep,) = agg.bus.closed()
    assert ep.reason == "idle-timeout" and ep.frames == 2


def test_max_duration_splits_into_a_new_episode(agg):
    send(agg, "task", task())
    for k in range(8):
        send(agg, "robot", robot(float(k)), rx=float(k) * 0.01)
    send(agg, "episode", {"t": 8.0, "action": "end"})
    first, second = agg.bus.closed()
    assert first.reason == "max-duration" and first.frames == 6  # t = 0..5
    assert second.reason == "end" and second.frames == 2
    assert second.task["task_id"] == "a"  # continues the same task


def test_new_task_closes_and_opens(agg):
    send(agg, "task", task(tid="a"))
    send(agg, "robot", robot(0.0))
    send(agg, "robot", robot(0.1))
    send(agg, "task", task(t=0.1, tid="a", x=6.0))  # same task, moving goal: same episode
    send(agg, "robot", robot(0.2))
    send(agg, "task", task(t=0.3, tid="b"))  # a new task
    send(agg, "robot", robot(0.4))
    send(agg, "robot", robot(0.45))
    send(agg, "episode", {"t": 0.5, "action": "end"})
    first, second = agg.bus.closed()
    assert first.reason == "new-task" and first.frames == 3
    assert [f["goal"]["x"] for f in first.trajectory["sequence"]] == [5.0, 6.0, 6.0]
    assert second.task["task_id"] == "b" and second.frames == 2


def test_abort_and_restart(agg):
    send(agg, "episode", {"t": 0.0, "action": "start", "episode": "mine-1"})
    send(agg, "robot", robot(0.0))
    send(agg, "robot", robot(0.05))
    send(agg, "episode", {"t": 0.1, "action": "start"})  # start while running: restart
    send(agg, "robot", robot(0.2))
    send(agg, "robot", robot(0.25))
    send(agg, "episode", {"t": 0.3, "action": "abort"})
    first, second = agg.bus.closed()
    assert first.episode == "mine-1" and first.reason == "restarted"
    assert second.reason == "aborted" and second.frames == 2


def test_samples_before_an_episode_are_counted_and_humans_kept(agg):
    send(agg, "humans", {"t": 0.0, "people": [{"id": 3, "x": 1.0, "y": 1.0, "angle": 0.0}]}, rx=0.0)
    send(agg, "robot", robot(0.0), rx=0.0)
    assert agg.counters["outside_episode"] == 2
    send(agg, "task", task(t=0.05), rx=0.1)
    send(agg, "robot", robot(0.1), rx=0.2)
    send(agg, "robot", robot(0.15), rx=0.25)
    send(agg, "episode", {"t": 0.2, "action": "end"})
    (ep,) = agg.bus.closed()
    assert ep.trajectory["sequence"][0]["people"][0]["id"] == 3


def test_robot_lost_and_shutdown(agg):
    send(agg, "task", task())
    send(agg, "robot", robot(0.0), rx=9.9)
    send(agg, "robot", robot(0.1), rx=10.0)
    agg.robot_lost(F, R, now=10.5)
    agg.tick(11.0)  # within the grace period: still open
    assert not agg.bus.closed()
    agg.robot_lost(F, R, now=11.0)
    agg.robot_alive(F, R)  # it came back (e.g. a router restart)
    agg.tick(19.9)
    assert not agg.bus.closed()
    agg.robot_lost(F, R, now=12.0)
    agg.tick(17.5)
    send(agg, "task", task(tid="z"), robot="r2")
    send(agg, "robot", robot(0.0), robot="r2")
    send(agg, "robot", robot(0.1), robot="r2")
    agg.shutdown()
    reasons = sorted(e.reason for e in agg.bus.closed())
    assert reasons == ["robot-lost", "shutdown"]


def test_rejections_name_robot_key_field_and_reason(agg):
    send(agg, "task", task())
    agg.handle_sample(keys.stream(F, R, "robot"), b'{"t": 0.1, "x": "1.5", "y": 0, "angle": 0}')
    agg.handle_sample(keys.stream(F, R, "humans"), b'{"t": 0.1, "people": [{"id": 1, "x": NaN, "y": 0, "angle": 0}]}')
    agg.handle_sample(keys.stream(F, R, "robot"), b"\xff\xfe")
    agg.handle_sample("socnav/fleetA/..%2F/robot", b"{}")
    agg.handle_sample(keys.stream(F, R, "robot"), b" " * (2 << 20))
    send(agg, "robot", robot(0.0))
    send(agg, "robot", robot(0.1))
    errs = agg.bus.errors()
    assert [(e.kind, e.field) for e in errs] == [("invalid", "x"), ("invalid", "people[0].x"), ("invalid", ""),
                                                ("bad-key", "key"), ("oversize", "")]
    assert errs[0].robot == R and errs[0].key == "socnav/fleetA/r1/robot" and "not a number" in errs[0].reason
    assert "not a finite number" in errs[1].reason
    assert errs[3].fleet is None
    targets = [k for k, _ in agg.bus.sent if k.endswith("errors")]
    assert targets[0] == keys.errors(F, R) and targets[3] == keys.SERVICE_ERRORS
    send(agg, "episode", {"t": 1.0, "action": "end"})
    (ep,) = agg.bus.closed()
    assert ep.rejected_samples == 3  # the invalid ones are archived on /rejected (not the oversize one)
    rejected = [s for s in read_episode(ep.archive.mcap).samples if s.stream == "rejected"]
    assert len(rejected) == 3 and rejected[0].info["field"] == "x"
    assert rejected[2].payload == b"\xff\xfe"  # raw bytes, as received (not escaped text)


def test_rate_limit(tmp_path):
    bus = Bus()
    a = Aggregator(tmp_path, bus, rules=Rules(rate_limit=10, rate_burst=1.0))
    send(a, "task", task(), rx=0.0)
    for k in range(30):
        send(a, "robot", robot(k * 0.01), rx=0.001 * k)
    assert a.counters["throttled"] == 20  # the task has its own (control) limiter
    assert [e.kind for e in bus.errors()] == ["rate-limit"]


def test_throttled_samples_are_refused_not_lost_and_never_throttle_control(tmp_path):
    """A robot over its rate limit: the refused samples count as the episode's rejected samples (the
    aggregator's own drop), their sequence numbers are accounted (no gap reported as lost in transit), and
    its start/end still get through."""
    bus = Bus()
    a = Aggregator(tmp_path, bus, rules=Rules(rate_limit=10, rate_burst=1.0, gap_window=0.0))
    send(a, "task", {**task(), "seq": 0}, rx=0.0)
    send(a, "episode", {"t": 0.0, "action": "start", "seq": 1}, rx=0.0)
    for k in range(30):
        send(a, "robot", {**robot(k * 0.01, x=0.01 * k), "seq": k}, rx=0.001 * k)
    send(a, "episode", {"t": 0.5, "action": "end", "seq": 2}, rx=0.05)
    a.tick(10.0)
    (ep,) = bus.closed()
    assert ep.reason == "end" and a.counters["throttled"] == 20 and a.counters["lost"] == 0
    assert ep.rejected_samples == 20 and ep.lost_samples == 0 and ep.frames == 10
    assert [e.kind for e in bus.errors()] == ["rate-limit"]


def test_restart_resumes_the_active_file(tmp_path):
    bus = Bus()
    a = Aggregator(tmp_path, bus, rules=Rules(flush_interval=0.0))
    send(a, "env", {"t": 0.0, "walls": [[0, 1, 2, 1]]})
    send(a, "task", task())
    send(a, "episode", {"t": 0.0, "action": "start", "episode": "run-7"})
    for k in range(7):
        send(a, "robot", {**robot(0.1 * k), "seq": k})
    a.suspend()  # a clean stop (or what a kill leaves behind): the .active journal stays
    assert len(list(tmp_path.rglob("*.mcap.active"))) == 1 and not bus.closed()
    bus2 = Bus()
    b = Aggregator(tmp_path, bus2, rules=Rules(flush_interval=0.0, idle_timeout=120.0))
    assert b.start() == [f"{F}/{R}/" + next(tmp_path.rglob("*.mcap.active")).parent.name + "/run-7"]
    assert b.open_episodes() == {f"{F}/{R}": "run-7"}
    for k in range(10, 13):  # seq 7..9 were lost while the aggregator was down
        send(b, "robot", {**robot(0.1 * k), "seq": k})
    b.tick(60.0)  # past the gap window: the gap is reported as lost
    send(b, "episode", {"t": 1.3, "action": "end", "reason": "goal reached"})
    (ep,) = bus2.closed()
    assert ep.episode == "run-7" and ep.reason == "goal reached" and ep.frames == 10
    assert ep.lost_samples == 3 and b.counters["lost"] == 3
    assert ep.trajectory["walls"] == [[0, 1, 2, 1]] and ep.task["task_id"] == "a"
    assert not list(tmp_path.rglob("*.active*"))
    robots = [s for s in read_episode(ep.archive.mcap).samples if s.stream == "robot"]
    assert len(robots) == 10


def test_hostile_ids_never_reach_the_file_system(agg, tmp_path):
    for bad in ("..", "../x", ".hidden", "a/b", "x" * 65, "alive", "é"):
        agg.handle_sample(f"socnav/{bad}/r1/task", json.dumps(task()).encode())
        agg.handle_sample(f"socnav/fleetA/{bad}/task", json.dumps(task()).encode())
    send(agg, "episode", {"t": 0.0, "action": "start", "episode": "../../etc"})
    send(agg, "robot", robot(0.0))
    send(agg, "robot", robot(0.1))
    agg.shutdown()
    for p in tmp_path.rglob("*"):
        assert ".." not in p.relative_to(tmp_path).parts
    assert {e.kind for e in agg.bus.errors()} == {"bad-key", "invalid"}
    (ep,) = agg.bus.closed()
    assert ep.episode.startswith("ep-")  # the hostile episode id was replaced


def test_the_rate_limit_is_sustained_with_bursts_of_rate_burst_seconds():
    """A token bucket: a recovered backlog (many samples at one receive time) passes up to `burst` s worth;
    a sustained flood is held to `limit` per second once the bucket is empty."""
    from socnav_stream.aggregator.accounting import RateLimiter

    lim = RateLimiter(100.0, burst=30.0)
    assert all(lim.allow(0.0) for _ in range(3000)) and not lim.allow(0.0)  # 30 s worth at once, not more
    assert sum(lim.allow(0.001 * (k + 1)) for k in range(1000)) == 100  # then 100 per second
    assert lim.dropped == 901
