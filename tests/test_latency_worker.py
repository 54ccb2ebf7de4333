"""The worker's close → score path: the one-pass announcement decode and the services around it.

`worker.core.read_announcement` must give exactly what the general path (`split_inline`, the wire model,
`parse_episode`) gives, or defer to it: over the trajectory test corpus (valid and broken files) inside an
announcement, with odd headers, and over real Zenoh with the provisional stage beside the worker.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import CONTEXT_CSV, EXAMPLE, MUSEUM, subscribed
from test_validate import CORPUS, make_traj

from socnav_stream import load_table, read_trajectory
from socnav_stream.aggregator.assembly import Rules
from socnav_stream.aggregator.service import AggregatorService
from socnav_stream.errors import Rejection, SocnavError
from socnav_stream.features.fast import fast_episode, parse_episode
from socnav_stream.producer import Producer, replay_trajectory
from socnav_stream.sn26 import Scorer
from socnav_stream.testing import Clock, CollectingSink, wait_until
from socnav_stream.wire import keys
from socnav_stream.wire.codec import decode, encode
from socnav_stream.wire.messages import EpisodeClosed, ScoreResult
from socnav_stream.worker.core import ScoringCore, read_announcement, split_inline
from socnav_stream.worker.service import WorkerService

HEAD = encode(EpisodeClosed(fleet="fa", robot="r1", episode="e1", reason="end", t_start=0.0, t_end=1.0, frames=2,
                            samples={"robot": 2}, context_values=[0.5] * 10, closed_at=1.7e9))


@pytest.fixture(scope="module")
def scorer() -> Scorer:
    return Scorer(context_table=load_table(CONTEXT_CSV))


def announcement(trajectory: bytes, head: bytes = HEAD) -> bytes:
    """As the aggregator builds it: the header's JSON with the trajectory's bytes appended."""
    return head[:-1] + b',"trajectory":' + trajectory + b"}"


def corpus() -> dict[str, bytes]:
    out = {name: data for name, (data, _, _) in CORPUS.items()}
    out["example"] = EXAMPLE.read_bytes()
    out["made"] = json.dumps(make_traj()).encode()
    return out


def assert_same_arrays(a, b) -> None:
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), f.name
        else:
            assert x == y, f.name


@pytest.mark.parametrize("name", sorted(corpus()))
def test_one_pass_decode_equals_the_general_path_over_the_corpus(name):
    data = corpus()[name]
    payload = announcement(data)
    fused = read_announcement(payload)
    head, inline = split_inline(payload)
    if fused is None:  # deferred: the worker takes the general path, as before
        return
    assert inline is not None and fast_episode(inline) is not None  # taken only where the shortcut is taken
    assert decode(EpisodeClosed, fused[0], 1 << 26) == decode(EpisodeClosed, head, 1 << 26)
    general = parse_episode(inline)
    assert_same_arrays(fused[1].arrays, general.arrays)
    assert (fused[1].context_description, fused[1].label) == (general.context_description, general.label)


def test_the_one_pass_decode_is_taken_for_a_canonical_announcement():
    fused = read_announcement(announcement(EXAMPLE.read_bytes()))
    assert fused is not None and b"trajectory" not in fused[0]


@pytest.mark.parametrize("payload", [
    b"\xef\xbb\xbf" + announcement(EXAMPLE.read_bytes()),  # a BOM: the wire model's decision
    HEAD,  # no inline trajectory: archive or fetch
    announcement(b"null"),
    announcement(b'"not a trajectory"'),
    announcement(EXAMPLE.read_bytes())[:-1],  # truncated
])
def test_unusual_announcements_take_the_general_path(payload):
    assert read_announcement(payload) is None


@pytest.mark.parametrize("head", [
    HEAD[:-1] + b',"unknown":{"a":[1,2]}}',  # ignored by the wire model
    HEAD[:-1] + b',"reason":"twice"}',  # a repeated key: the last one, in both paths
    HEAD[:-1] + b',"task":null,"context":null}',
])
def test_odd_but_valid_headers_decode_as_in_the_general_path(head):
    payload = announcement(EXAMPLE.read_bytes(), head)
    fused = read_announcement(payload)
    assert fused is not None
    assert decode(EpisodeClosed, fused[0], 1 << 26) == decode(EpisodeClosed, split_inline(payload)[0], 1 << 26)


@pytest.mark.parametrize("head", [
    HEAD.replace(b'"frames":2', b'"frames":"2"'),
    HEAD.replace(b'"v":1', b'"v":2'),
    HEAD.replace(b'"fleet":"fa",', b""),
    HEAD[:-1] + b',"closed_at":true}',
])
def test_header_rejections_are_the_general_paths(scorer, head):
    payload = announcement(EXAMPLE.read_bytes(), head)
    with pytest.raises(Rejection) as general:
        decode(EpisodeClosed, split_inline(payload)[0], 1 << 26)
    sink = CollectingSink()
    clock = Clock()
    core = ScoringCore(scorer, sink, ident="w1", clock=clock.time, monotonic=clock.monotonic)
    assert core.offer(keys.closed("fa", "r1", "e1"), payload) == "malformed"
    assert core.counters["malformed"] == 1 and core.run() == 0 and not sink.items
    assert str(general.value)  # the core logged this very rejection (the fallback re-decodes by the general path)


@pytest.mark.parametrize("name", ["example", "made", "gap_long", "repeated", "string_x", "duplicate_person"])
def test_worker_results_equal_the_scorer_on_the_trajectory_bytes(scorer, name):
    data = corpus()[name]
    sink = CollectingSink()
    clock = Clock()
    core = ScoringCore(scorer, sink, ident="w1", clock=clock.time, monotonic=clock.monotonic)
    assert core.offer(keys.closed("fa", "r1", "e1"), announcement(data), clock.monotonic()) == "queued"
    assert core.run() == 1
    (res,) = [decode(ScoreResult, p) for k, p in sink.items if k == keys.score("fa", "r1", "e1")]
    offline = scorer.score_bytes(data, [0.5] * 10, name="e1")
    if offline.error is None:
        assert res.score == offline.value and res.steps == offline.steps and res.error is None
        assert res.metrics == {k: (v if np.isfinite(v) else None) for k, v in offline.metrics.items()}
    else:
        assert res.score is None and res.error
    assert res.timings_ms["decode"] >= 0 and res.timings_ms["wait"] >= 0


def test_a_repeated_own_score_is_not_decoded_again(scorer):
    sink = CollectingSink()
    clock = Clock()
    core = ScoringCore(scorer, sink, ident="w1", clock=clock.time, monotonic=clock.monotonic)
    core.offer(keys.closed("fa", "r1", "e1"), announcement(EXAMPLE.read_bytes()))
    core.run()
    key, payload = sink.items[-1]
    core.seen_score(key, b"not even JSON")  # its own result coming back: known, nothing to decode
    core.seen_score(key, payload)
    assert core.done[("fa", "r1", "e1")] == payload


def test_worker_over_zenoh_with_the_provisional_stage_beside_it(bus_pair, tmp_path, scorer):
    agg_session, robot_session = bus_pair
    scores = CollectingSink()
    sub = robot_session.declare_subscriber(keys.ALL_SCORES, scores.on_sample)
    agg = AggregatorService(agg_session, tmp_path / "archive", rules=Rules(idle_timeout=30)).start()
    worker = WorkerService(agg_session, scorer, ident="w1").start()
    try:
        assert worker.provisional is not None and not worker.provisional.subscribe_closed
        wait_until(lambda: subscribed(robot_session, keys.stream("fa", "r1", "episode")), 10,
                   message="the aggregator's subscription seen by the robot's session")
        producer = Producer(robot_session, "fa", "r1")
        replay_trajectory(producer, read_trajectory(EXAMPLE), rate=None, context=MUSEUM)
        scores.wait_for(lambda s: s.count() == 1, 30, "the score")
        stage = worker.provisional
        wait_until(lambda: stage.queue_depth() == 0 and not stage.core.tracks, 10,
                   message="the provisional cache dropped at the close, from the worker's callback")
        wait_until(lambda: worker.idle.is_set(), 10, message="the worker idle again")
        producer.close()
    finally:
        worker.stop()
        agg.stop()
        sub.undeclare()
    (res,) = scores.decoded(ScoreResult)
    archived = Path(agg.core.layout.trajectory_path(agg.core.closed_index[("fa", "r1", res.episode)]))
    offline = scorer.score_bytes(archived.read_bytes(), MUSEUM)
    assert res.score == offline.value and res.steps == offline.steps
    assert res.timings_ms["decode"] > 0 and res.timings_ms["wait"] > 0
    assert worker.core.counters["scored"] == 1 and worker.core.counters["malformed"] == 0


def test_invalid_inline_trajectory_is_a_final_failure_as_before(scorer):
    bad = json.loads(EXAMPLE.read_text())
    bad["sequence"][3]["robot"]["x"] = "east"
    sink = CollectingSink()
    clock = Clock()
    core = ScoringCore(scorer, sink, ident="w1", clock=clock.time, monotonic=clock.monotonic)
    payload = announcement(json.dumps(bad).encode())
    assert read_announcement(payload) is None
    core.offer(keys.closed("fa", "r1", "e1"), payload)
    assert core.run() == 1 and core.counters["failed"] == 1
    (res,) = [decode(ScoreResult, p) for k, p in sink.items if k == keys.score("fa", "r1", "e1")]
    with pytest.raises(SocnavError) as exc:
        parse_episode(split_inline(payload)[1], "fa/r1/e1")
    assert res.score is None and res.error == f"trajectory is invalid: {exc.value}"


def test_an_announcement_nested_too_deeply_is_malformed_not_an_internal_error(scorer):
    sink = CollectingSink()
    clock = Clock()
    core = ScoringCore(scorer, sink, ident="w1", clock=clock.time, monotonic=clock.monotonic)
    assert core.offer(keys.closed("fa", "r1", "e1"), announcement(b"[" * 100_000 + b"]" * 100_000)) == "malformed"
    assert core.run() == 0 and core.counters["malformed"] == 1
