"""Issue 10, aggregator side: each numbered hostile case against the real core and real archive files."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from socnav_stream.aggregator.assembly import Rules
from socnav_stream.aggregator.core import Aggregator
from socnav_stream.archive import Layout, ScoreStore, read_episode
from socnav_stream.testing import Clock, CollectingSink
from socnav_stream.wire import keys
from socnav_stream.wire.messages import EpisodeClosed, ErrorRecord

F, R = "fleetA", "r1"
NOW = 1.7e9  # the settable clock's wall time


def make(tmp_path, **rules):
    sink, clock = CollectingSink(), Clock(start=0.0, wall=NOW)
    agg = Aggregator(tmp_path, sink, rules=Rules(**{"flush_interval": 0.0, "idle_timeout": 1e6, **rules}),
                     clock=clock)
    return agg, sink, clock


def put(agg, stream, body, robot=R, fleet=F, raw=None):
    agg.handle_sample(keys.stream(fleet, robot, stream), raw if raw is not None else json.dumps(body).encode())


def rs(t, **kw):
    return {"t": t, "x": 0.0, "y": 0.0, "angle": 0.0, **kw}


def closed(sink):
    return sink.decoded(EpisodeClosed, keys.ALL_CLOSED)


def errors(sink):
    return sink.decoded(ErrorRecord, keys.ALL_ERRORS) + sink.decoded(ErrorRecord, keys.SERVICE_ERRORS)


def episode(agg, n, t0=NOW, robot=R, eid=None, dt=0.1):
    put(agg, "task", {"t": t0, "task_id": "a", "x": 1.0, "y": 0.0}, robot=robot)
    put(agg, "episode", {"t": t0, "action": "start", **({"episode": eid} if eid else {})}, robot=robot)
    for k in range(n):
        put(agg, "robot", rs(t0 + dt * k), robot=robot)


def test_case1_archive_suffix_ids_are_refused_and_a_planted_directory_never_stops_a_start(tmp_path):
    agg, sink, _ = make(tmp_path)
    for bad in ("x.mcap.active", "x.mcap.active.recovering", "r\n"):
        put(agg, "robot", rs(NOW), robot=bad)
    assert [e.kind for e in errors(sink)] == ["bad-key"] * 3
    assert not list(tmp_path.rglob("*"))
    planted = tmp_path / F / R / "2026-01-01" / "e1.mcap.active"
    planted.mkdir(parents=True)  # what the old bug left behind: a directory where a journal is expected
    episode(agg, 3)
    agg.suspend()
    again, _sink2, _ = make(tmp_path)
    assert len(again.start()) == 1 and planted.is_dir()  # the good journal resumed, the directory ignored


def test_case2_time_beyond_mcap_is_an_error_record_and_the_episode_is_untouched(tmp_path):
    agg, sink, _ = make(tmp_path)
    episode(agg, 3)
    put(agg, "robot", rs(5e10))
    put(agg, "robot", rs(NOW + 2 * 86400))
    for k in range(3, 6):
        put(agg, "robot", rs(NOW + 0.1 * k))
    put(agg, "episode", {"t": NOW + 1, "action": "end"})
    (ep,) = closed(sink)
    assert ep.frames == 6
    bad = [e for e in errors(sink) if e.kind == "clock"]
    assert len(bad) == 2 and all(e.field == "t" and "86400 s of the receive clock" in e.reason for e in bad)
    read = read_episode(ep.archive.mcap)
    assert not read.truncated and [s.stream for s in read.samples].count("robot") == 6
    assert agg.counters["time_rejected"] == 2


def test_case3_a_reused_episode_id_never_overwrites_and_both_are_scored(tmp_path):
    agg, sink, _ = make(tmp_path)
    episode(agg, 40, eid="run-1")
    put(agg, "episode", {"t": NOW + 5, "action": "end"})
    again, sink2, _ = make(tmp_path)  # a restarted aggregator, the robot counts from 1 again
    again.start()
    episode(again, 12, eid="run-1", t0=NOW + 100)
    put(again, "episode", {"t": NOW + 200, "action": "end"})
    (first,), (second,) = closed(sink), closed(sink2)
    assert first.episode == "run-1" and second.episode == "run-1-2"
    assert first.frames == 40 and second.frames == 12
    assert json.loads(open(first.archive.trajectory).read())["sequence"][39]["timestamp"] == NOW + 3.9
    for ep in (first, second):
        body = {"fleet": F, "robot": R, "episode": ep.episode, "model_id": "m1", "flavour": "f",
                "training_data": "d", "feature_mode": "x", "score": 0.5}
        assert again.record_score(keys.score(F, R, ep.episode), json.dumps(body).encode())
    store = ScoreStore(Layout(tmp_path))
    assert [sorted(store.get(ref)) for ref in Layout(tmp_path).iter_closed()] == [["m1"], ["m1"]]


def test_case4_a_score_suffix_episode_id_cannot_touch_another_episode(tmp_path):
    agg, sink, _ = make(tmp_path)
    episode(agg, 3, eid="A")
    put(agg, "episode", {"t": NOW + 1, "action": "end"})
    body = {"fleet": F, "robot": R, "episode": "A", "model_id": "m1", "flavour": "f", "training_data": "d",
            "feature_mode": "x", "score": 0.5}
    assert agg.record_score(keys.score(F, R, "A"), json.dumps(body).encode())
    episode(agg, 3, eid="A.score.m1", t0=NOW + 10)
    put(agg, "episode", {"t": NOW + 11, "action": "end"})
    _a, b = closed(sink)
    assert b.episode.startswith("ep-")  # the hostile id was replaced by a generated one
    ref = Layout(tmp_path).find(F, R, "A")
    assert ScoreStore(Layout(tmp_path)).get(ref)["m1"]["score"] == 0.5


def test_case5_memory_budgets_reject_samples_but_keep_the_episode(tmp_path):
    agg, sink, _ = make(tmp_path, max_episode_memory=2 << 20)
    episode(agg, 2)
    people = [{"id": i, "x": 1.0, "y": 2.0, "angle": 0.0, "keypoints": [[0.1, 0.2, 0.3]] * 18}
              for i in range(500)]
    for k in range(30):
        put(agg, "humans", {"t": NOW + 0.01 * k, "people": people})
    for k in range(2, 5):
        put(agg, "robot", rs(NOW + 0.1 * k))
    assert agg.counters["budget_rejected"] > 0
    assert agg.memory <= 2 << 20
    put(agg, "episode", {"t": NOW + 1, "action": "end"})
    (ep,) = closed(sink)
    assert ep.frames == 5
    budget = [e for e in errors(sink) if e.kind == "budget"]
    assert budget and "max_episode_memory" in budget[0].reason
    assert agg.memory == 0


def test_case5_new_robot_ids_are_bounded_and_idle_state_evicted(tmp_path):
    agg, _sink, clock = make(tmp_path, max_robots=100)
    for i in range(1000):
        put(agg, "robot", rs(NOW), robot=f"r{i}")
    assert len(agg.robots) <= 100 and agg.counters["robots_evicted"] >= 900
    episode(agg, 2, robot="keep")  # a robot with an open episode is never evicted
    clock.advance(1000)
    agg.tick()
    assert list(agg.robots) == [(F, "keep")]


def test_case6_rejected_payloads_are_raw_and_bounded_and_short_episodes_are_not_archived(tmp_path):
    # (the flood of starts below is within one clock second: lift the control limiter, tested elsewhere)
    agg, sink, _ = make(tmp_path, max_rejected_bytes=10_000, control_rate_limit=1e6)
    episode(agg, 2)
    for _ in range(100):
        put(agg, "robot", None, raw=b"\xff" * 1000)
    put(agg, "episode", {"t": NOW + 1, "action": "end"})
    (ep,) = closed(sink)
    stored = [s for s in read_episode(ep.archive.mcap).samples if s.stream == "rejected"]
    assert len(stored) == 100 and sum(len(s.payload) for s in stored) == 10_000
    assert stored[0].payload == b"\xff" * 1000
    # raw bytes, not escaped text: the rejected payloads add about their own size to the file
    plain, plain_sink, _ = make(tmp_path / "plain", max_rejected_bytes=10_000)
    episode(plain, 2)
    put(plain, "episode", {"t": NOW + 1, "action": "end"})
    (base,) = closed(plain_sink)
    assert os.path.getsize(ep.archive.mcap) - os.path.getsize(base.archive.mcap) < 10_000 + 100 * 200
    for k in range(1500):  # a flood of starts: episodes without 2 frames
        put(agg, "episode", {"t": NOW + 10 + k, "action": "start"}, robot="flood")
    put(agg, "episode", {"t": NOW + 2000, "action": "end"}, robot="flood")
    assert len(closed(sink)) == 1 and agg.counters["episodes_rejected"] == 1500
    layout = Layout(tmp_path)
    assert [r.robot for r in layout.iter_closed()] == [R]
    assert not list(tmp_path.rglob("*.active"))
    assert len(list(tmp_path.rglob(".rejected/*.json"))) == 1500  # one small record each, no MCAP, no JSON


def test_case7_error_records_are_rate_limited_per_key_with_a_summary(tmp_path):
    agg, sink, clock = make(tmp_path)
    for i in range(20000):
        agg.handle_sample(f"socnav/bad..{i}/r/robot", b"{}")
    assert agg.counters["rejected"] == 20000
    assert sink.count(keys.SERVICE_ERRORS) == agg.rules.error_burst
    clock.advance(agg.rules.error_summary + 1)
    agg.tick()
    (summary,) = [e for e in errors(sink) if e.kind == "suppressed"]
    assert f"{20000 - agg.rules.error_burst} error record(s) suppressed" in summary.reason


def test_case8_a_trailing_newline_id_and_a_float_version_are_refused(tmp_path):
    agg, sink, _ = make(tmp_path)
    episode(agg, 2)
    agg.handle_sample("socnav/fleetA/r\n/robot", json.dumps(rs(NOW)).encode())
    put(agg, "robot", {**rs(NOW + 0.5), "v": 1.0})
    assert sorted((e.kind, e.field) for e in errors(sink)) == [("bad-key", "key"), ("invalid", "v")]
    assert [p.name for p in (tmp_path / F).iterdir()] == [R]


def test_case9_scores_are_recorded_only_under_the_keys_own_ids_with_a_valid_model_id(tmp_path):
    agg, _sink, _ = make(tmp_path)
    episode(agg, 3, eid="e1")
    put(agg, "episode", {"t": NOW + 1, "action": "end"})
    good = {"fleet": F, "robot": R, "episode": "e1", "model_id": "m1", "flavour": "f", "training_data": "d",
            "feature_mode": "x", "score": 0.5}
    assert not agg.record_score(keys.score(F, R, "e1"), json.dumps({**good, "episode": "other"}).encode())
    assert not agg.record_score(keys.score(F, R, "e1"), json.dumps({**good, "model_id": "../x"}).encode())
    assert not agg.record_score(keys.score(F, R, "e1"), json.dumps({**good, "model_id": "A-ok.score."}).encode())
    assert not agg.record_score("socnav/*/r1/episodes/e1/score", json.dumps(good).encode())
    assert agg.counters["scores_refused"] == 4
    assert not [p for p in tmp_path.rglob("*") if ".score." in p.name or p.name == "x.json"]
    assert agg.record_score(keys.score(F, R, "e1"), json.dumps(good).encode())


def test_case10_a_clock_jump_does_not_split_and_a_first_sample_at_minus_1e12_loses_nothing(tmp_path):
    agg, sink, _ = make(tmp_path)
    put(agg, "task", {"t": NOW, "task_id": "a", "x": 1.0, "y": 0.0})
    put(agg, "episode", {"t": NOW, "action": "start", "episode": "mine"})
    put(agg, "robot", rs(-1e12))  # a first sample from a broken clock
    for k in range(5):
        put(agg, "robot", rs(NOW + 0.1 * k))
    put(agg, "robot", rs(NOW + 3600))  # one sample jumped +1 h
    for k in range(5, 10):
        put(agg, "robot", rs(NOW + 0.1 * k))
    put(agg, "episode", {"t": NOW + 1, "action": "end", "reason": "done"})
    (ep,) = closed(sink)
    assert ep.episode == "mine" and ep.reason == "done" and ep.frames == 10
    kinds = [(e.kind, e.field) for e in errors(sink)]
    assert kinds == [("clock", "t"), ("clock", "t")]
    assert agg.counters["clock_jumps"] == 1


def test_case10_a_confirmed_clock_step_closes_as_clock_jump(tmp_path):
    agg, sink, _ = make(tmp_path)
    episode(agg, 5)
    for k in range(5):
        put(agg, "robot", rs(NOW + 3600 + 0.1 * k))
    put(agg, "episode", {"t": NOW + 3601, "action": "end"})
    first, second = closed(sink)
    assert first.reason == "clock-jump" and first.frames == 5
    assert second.frames == 5 and second.task["task_id"] == "a"


def test_case11_thousands_of_open_episodes_under_a_low_descriptor_limit(tmp_path):
    script = textwrap.dedent(f"""
        import json, resource
        resource.setrlimit(resource.RLIMIT_NOFILE, (128, 128))
        from socnav_stream.aggregator.assembly import Rules
        from socnav_stream.aggregator.core import Aggregator
        sent = []
        agg = Aggregator({str(tmp_path)!r}, lambda k, p: sent.append(k), rules=Rules(flush_interval=0.0,
                         idle_timeout=1e9, max_open_writers=32))
        n = 1500  # > 11 x the descriptor limit, as 3000 / 256
        for i in range(n):
            k = f"socnav/f/r{{i}}/"
            agg.handle_sample(k + "task", json.dumps({{"t": 1.0, "task_id": "a", "x": 1.0, "y": 0.0}}).encode())
            agg.handle_sample(k + "robot", json.dumps({{"t": 1.0, "x": 0.0, "y": 0.0, "angle": 0.0}}).encode())
        for i in range(n):
            body = {{"t": 1.1, "x": 0.0, "y": 0.0, "angle": 0.0}}
            agg.handle_sample(f"socnav/f/r{{i}}/robot", json.dumps(body).encode())
        agg.shutdown()
        print(json.dumps({{"closed": sum(k.endswith("/closed") for k in sent), "rejected": agg.counters["rejected"]}}))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert json.loads(out.stdout.strip().splitlines()[-1]) == {"closed": 1500, "rejected": 0}


ids = st.one_of(st.text(max_size=70), st.sampled_from(["a.mcap", "b.json", "c.score.m", "x\n", "..", "ok-1", "A"]))
times = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([-1e12, 1e12, 5e10, NOW, 0.0]),
                  st.floats(NOW - 2 * 86400, NOW + 2 * 86400))


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(ids, ids, ids, times), max_size=15))
def test_fuzzed_ids_and_times_never_raise_and_never_escape_the_archive(tmp_path_factory, items):
    root = tmp_path_factory.mktemp("fz")
    agg, sink, _ = make(root, max_robots=5)
    for fleet, robot, eid, t in items:
        key = f"socnav/{fleet}/{robot}/"
        body = {"t": t, "action": "start", "episode": eid}
        try:
            raw = json.dumps(body, allow_nan=True).encode("utf-8", "surrogatepass")
        except (ValueError, TypeError):
            continue
        agg.handle_sample(key + "episode", raw)
        agg.handle_sample(key + "robot", json.dumps(rs(t), allow_nan=True).encode())
        agg.handle_sample(key + "robot", json.dumps(rs(t + 0.1 if t == t else 0.0), allow_nan=True).encode())
    agg.shutdown()
    for p in root.rglob("*"):
        rel = p.relative_to(root)
        assert ".." not in rel.parts and "\n" not in str(rel)
    for ep in closed(sink):
        assert not read_episode(ep.archive.mcap).truncated
    for e in errors(sink):
        assert e.reason and e.kind


@pytest.mark.parametrize("t", [1.85e10, 1e12 - 1, -1.0])
def test_times_outside_what_mcap_holds_are_refused(tmp_path, t):
    agg, sink, _ = make(tmp_path)
    episode(agg, 2)
    put(agg, "robot", rs(t))
    (err,) = [e for e in errors(sink) if e.kind == "clock"]
    assert err.field == "t" and err.sample_t == t
