"""The Zenoh-free aggregator core and the service's batch logic, without a bus and without sleeps."""

from __future__ import annotations

import json

from socnav_stream.aggregator.accounting import ErrorLimiter, StreamSeq
from socnav_stream.aggregator.assembly import Rules
from socnav_stream.aggregator.core import Aggregator
from socnav_stream.aggregator.service import AggregatorService
from socnav_stream.archive import read_episode
from socnav_stream.bus.service import Inbound
from socnav_stream.testing import Clock, CollectingSink
from socnav_stream.wire import keys
from socnav_stream.wire.messages import EpisodeClosed, ErrorRecord

F, R = "fleetA", "r1"
NOW = 1.7e9


def make(tmp_path, **rules):
    sink, clock = CollectingSink(), Clock(start=0.0, wall=NOW)
    agg = Aggregator(tmp_path, sink, rules=Rules(**{"flush_interval": 0.0, "idle_timeout": 1e6, **rules}),
                     clock=clock)
    return agg, sink, clock


def put(agg, stream, body, rx=None):
    agg.handle_sample(keys.stream(F, R, stream), json.dumps(body).encode(), rx=rx)


def rs(t, seq=None):
    return {"t": t, "x": 0.0, "y": 0.0, "angle": 0.0, **({"seq": seq} if seq is not None else {})}


def closed(sink):
    return sink.decoded(EpisodeClosed, keys.ALL_CLOSED)


def errors(sink, kind=None):
    return [e for e in sink.decoded(ErrorRecord, keys.ALL_ERRORS) if kind is None or e.kind == kind]


def start(agg, eid="e1", seq=None):
    sq = {} if seq is None else {"seq": seq}
    put(agg, "task", {"t": NOW, "task_id": "a", "x": 1.0, "y": 0.0, **sq})
    put(agg, "episode", {"t": NOW, "action": "start", "episode": eid, **sq})


def test_stream_seq_gaps_fill_expire_and_reset():
    s = StreamSeq()
    assert [s.see(q, 0.0, float(q)).kind for q in (0, 1, 5)] == ["fresh", "fresh", "fresh"]
    assert s.pending == 3
    assert s.see(3, 1.0).kind == "filled" and s.pending == 2
    assert s.see(3, 1.0).kind == "duplicate" and s.see(1, 1.0).kind == "duplicate"
    assert s.expire(5.0, 10.0) == 0 and s.expire(10.0, 10.0) == 2 and s.pending == 0
    assert s.see(0, 11.0, 2.0).kind == "duplicate"  # a replay of the first sample (old time)
    assert s.see(0, 11.0, 9.0).kind == "reset" and s.last == 0  # the producer restarted (its clock went on)


def test_error_limiter_bursts_then_summarises():
    lim = ErrorLimiter(burst=3, rate=1.0, summary_interval=10.0)
    assert [lim.allow("k", "invalid", 0.0) for _ in range(5)] == [True, True, True, False, False]
    assert lim.allow("k", "lost", 0.0)  # another kind has its own bucket
    assert lim.due_summaries(5.0) == []
    assert lim.due_summaries(10.0) == [("k", {"invalid": 2})]
    assert lim.allow("k", "invalid", 12.0)  # refilled at 1/s


def test_a_gap_filled_by_late_samples_is_not_lost(tmp_path):
    agg, sink, _ = make(tmp_path, gap_window=10.0)
    start(agg)
    for q in (0, 1, 4, 5):
        put(agg, "robot", rs(NOW + 0.1 * q, q), rx=0.0)
    put(agg, "robot", rs(NOW + 0.2, 2), rx=1.0)  # recovered by the transport, within the reorder window
    put(agg, "robot", rs(NOW + 0.3, 3), rx=1.0)
    put(agg, "robot", rs(NOW + 0.3, 3), rx=1.0)  # a duplicate delivery
    agg.tick(20.0)
    put(agg, "episode", {"t": NOW + 1, "action": "end", "seq": 1})
    (ep,) = closed(sink)
    assert ep.lost_samples == 0 and ep.frames == 6 and not errors(sink, "lost")
    assert agg.counters["recovered_samples"] == 2 and agg.counters["duplicates"] == 1


def test_an_unfilled_gap_is_reported_once_after_the_window(tmp_path):
    agg, sink, _ = make(tmp_path, gap_window=10.0)
    start(agg)
    for q in (0, 1, 7, 8):
        put(agg, "robot", rs(NOW + 0.1 * q, q), rx=0.0)
    agg.tick(5.0)
    assert not errors(sink, "lost")
    agg.tick(10.0)
    agg.tick(30.0)
    (lost,) = errors(sink, "lost")
    assert "5 robot sample(s) missing" in lost.reason and lost.field == "seq"
    put(agg, "episode", {"t": NOW + 1, "action": "end", "seq": 1})
    (ep,) = closed(sink)
    assert ep.lost_samples == 5 and agg.counters["lost"] == 5


def test_a_control_gap_flags_the_episode(tmp_path):
    agg, sink, _ = make(tmp_path, gap_window=1.0)
    start(agg, seq=0)
    for q in range(3):
        put(agg, "robot", rs(NOW + 0.1 * q, q), rx=0.0)
    put(agg, "task", {"t": NOW + 0.3, "task_id": "a", "x": 2.0, "y": 0.0, "seq": 3}, rx=0.0)  # 1, 2 lost
    agg.tick(5.0)
    put(agg, "episode", {"t": NOW + 1, "action": "end", "seq": 1})
    (ep,) = closed(sink)
    assert read_episode(ep.archive.mcap).meta["socnav.close"]["flags"] == "control-gap"
    assert ep.lost_samples == 2


def test_latched_values_are_not_sequence_checked_and_open_nothing(tmp_path):
    agg, _, _ = make(tmp_path)
    for _ in range(3):
        agg.handle_sample(keys.stream(F, R, "task"), json.dumps({"t": NOW, "x": 1.0, "y": 0.0, "seq": 4}).encode(),
                          latched=True)
    assert agg.counters["duplicates"] == 0 and not agg.open_episodes()
    assert agg.robots[(F, R)].task is not None


def test_closed_unscored_episodes_are_reannounced_with_backoff_until_scored(tmp_path):
    agg, sink, clock = make(tmp_path, announce_retry=10.0, announce_retry_max=40.0)
    start(agg)
    for q in range(3):
        put(agg, "robot", rs(NOW + 0.1 * q))
    put(agg, "episode", {"t": NOW + 1, "action": "end"})
    assert sink.count(keys.ALL_CLOSED) == 1
    seen = []
    for _ in range(100):
        clock.advance(1.0)
        agg.tick()
        seen.append(sink.count(keys.ALL_CLOSED))
    # re-announced at +10, +30 (10 + 20), +70 (30 + 40), then every 40 s
    assert [i + 1 for i in range(1, 100) if seen[i] > seen[i - 1]] == [10, 30, 70]
    (ep,) = closed(sink)[:1]
    again = closed(sink)[-1]
    assert again.episode == ep.episode and again.trajectory is None and again.archive == ep.archive
    body = {"fleet": F, "robot": R, "episode": ep.episode, "model_id": "m1", "flavour": "f", "training_data": "d",
            "feature_mode": "x", "score": 0.1}
    assert agg.record_score(keys.score(F, R, ep.episode), json.dumps(body).encode())
    n = sink.count(keys.ALL_CLOSED)
    for _ in range(100):
        clock.advance(5.0)
        agg.tick()
    assert sink.count(keys.ALL_CLOSED) == n and not agg.pending


def test_a_restart_queues_every_closed_unscored_episode(tmp_path):
    agg, _, _ = make(tmp_path)
    for eid in ("e1", "e2"):
        start(agg, eid)
        for q in range(3):
            put(agg, "robot", rs(NOW + 0.1 * q))
        put(agg, "episode", {"t": NOW + 1, "action": "end"})
    body = {"fleet": F, "robot": R, "episode": "e1", "model_id": "m1", "flavour": "f", "training_data": "d",
            "feature_mode": "x", "score": 0.1}
    agg.record_score(keys.score(F, R, "e1"), json.dumps(body).encode())
    again, sink2, _ = make(tmp_path)
    assert again.start() == []
    assert sink2.count(keys.ALL_CLOSED) == 0  # nothing before the caller has subscribed to scores
    again.tick()
    assert [c.episode for c in closed(sink2)] == ["e2"]


def _service(tmp_path, **rules):
    svc = AggregatorService(None, tmp_path, rules=Rules(**{"flush_interval": 0.0, **rules}), ident="agg-t")
    sink = CollectingSink()
    svc.core.publish = sink  # the batch logic without a bus: what it would publish is collected
    return svc, sink


def item(kind, stream, body, rx, robot=R):
    return Inbound(kind, keys.stream(F, robot, stream), json.dumps(body).encode(), rx, int((NOW + rx) * 1e9))


def test_control_messages_wait_for_the_samples_received_before_them(tmp_path):
    """The priority queue hands an `end` over before the bulk samples that preceded it; it must not close
    the episode before they are in."""
    svc, sink = _service(tmp_path)
    svc.handle_batch([item("control", "task", {"t": NOW, "task_id": "a", "x": 1.0, "y": 0.0}, 0.0),
                      item("control", "episode", {"t": NOW, "action": "start", "episode": "e1"}, 0.0)])
    robots = [item("sample", "robot", rs(NOW + 0.1 * k), 0.1 * k + 0.01) for k in range(10)]
    end = item("control", "episode", {"t": NOW + 1, "action": "end", "reason": "done"}, 0.55)
    for r in robots[3:]:  # still waiting in the bulk queue when the end is handed over
        svc._inbox.put(r, "bulk")
    svc.handle_batch([end, *robots[:3]])
    assert not closed(sink)
    svc.handle_batch(svc._inbox.take(100, 0.0))
    (ep,) = closed(sink)
    assert ep.reason == "done" and ep.frames == 6  # the samples received before the end, not after
    assert svc.core.counters["outside_episode"] == 4


def test_idle_timeout_runs_at_the_processing_position_not_the_wall_clock(tmp_path):
    svc, sink = _service(tmp_path, idle_timeout=5.0)
    svc.handle_batch([item("control", "task", {"t": NOW, "task_id": "a", "x": 1.0, "y": 0.0}, 0.0)])
    svc.handle_batch([item("sample", "robot", rs(NOW + 0.1 * k), 0.1 * k) for k in range(5)])
    svc._inbox.put(item("sample", "robot", rs(NOW + 0.5), 0.5), "bulk")  # the queue lags far behind
    svc.tick(100.0)
    assert svc.core.open_episodes()  # idle is measured at the processing position (0.4), not at 100
    svc.handle_batch(svc._inbox.take(100, 0.0))
    svc.tick(100.0)  # caught up (queue empty): now the present counts
    assert [c.reason for c in closed(sink)] == ["idle-timeout"]


def test_stop_leaves_episodes_resumable_or_closes_them_with_close_on_exit(tmp_path):
    for close_on_exit in (False, True):
        root = tmp_path / str(close_on_exit)
        svc, sink = _service(root)
        svc.close_on_exit = close_on_exit
        svc.handle_batch([item("control", "task", {"t": NOW, "task_id": "a", "x": 1.0, "y": 0.0}, 0.0),
                          *[item("sample", "robot", rs(NOW + 0.1 * k), 0.1 * k) for k in range(3)]])
        svc.on_stop()
        assert [c.reason for c in closed(sink)] == (["shutdown"] if close_on_exit else [])
        assert len(list(root.rglob("*.mcap.active"))) == (0 if close_on_exit else 1)
