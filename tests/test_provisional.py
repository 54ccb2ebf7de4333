"""Provisional scores of open episodes: cached per-kept-frame geometry equals a full recomputation of the
prefix, the aggregator's deltas equal the final trajectory's frames, the published values equal the
offline score of the same prefix, nothing is published after the close, and one run over real Zenoh."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import CONTEXT_CSV, EXAMPLE, subscribed

from socnav_stream import load_table
from socnav_stream.aggregator.assembly import Rules
from socnav_stream.aggregator.core import Aggregator
from socnav_stream.features.fast import parse_episode
from socnav_stream.features.matrix import feature_matrix
from socnav_stream.features.steps import compute_steps
from socnav_stream.sim import example_trajectory
from socnav_stream.sn26 import Scorer
from socnav_stream.testing import Clock, CollectingSink, samples_from_trajectory, wait_until
from socnav_stream.wire import keys
from socnav_stream.wire.codec import encode
from socnav_stream.wire.messages import EpisodeClosed, EpisodeFrames, ScoreResult
from socnav_stream.worker.provisional import EpisodeCache, ProvisionalCore

CTX = [50.0, 20.0, 70.0, 10.0, 40.0, 60.0, 30.0, 80.0, 0.0, 100.0]


def _prefix_bytes(traj: dict, n: int) -> bytes:
    return json.dumps({**traj, "sequence": traj["sequence"][:n]}).encode()


@pytest.mark.parametrize("mode", ["reference", "clean"])
def test_cached_steps_equal_a_full_recomputation_of_every_prefix(mode):
    traj = json.loads(EXAMPLE.read_text())
    full = parse_episode(json.dumps(traj).encode()).arrays
    cache = EpisodeCache(mode)
    rng = np.random.default_rng(7)
    done = 0
    while done < full.n:
        k = int(rng.integers(1, 9))
        cache.add(full.take(np.arange(done, min(full.n, done + k))))
        done = min(full.n, done + k)
        if done < 2:
            continue
        want = feature_matrix(compute_steps(parse_episode(_prefix_bytes(traj, done)).arrays, mode), CTX)
        got = feature_matrix(cache.steps(), CTX)
        assert got.shape == want.shape
        assert np.array_equal(got, want, equal_nan=True), f"prefix of {done} frames"
    assert cache.size < 100_000


def _long_samples(duration: float = 35.0):
    traj = example_trajectory(duration=duration)
    return traj, samples_from_trajectory(traj, "fleetA", "r1", episode="long")


def test_provisional_scores_of_a_long_open_episode_equal_the_offline_score_of_the_prefix(tmp_path):
    scorer = Scorer(context_table=load_table(CONTEXT_CSV))
    _, samples = _long_samples()
    sink = CollectingSink()
    agg = Aggregator(tmp_path, sink, rules=Rules(flush_interval=0.0), clock=Clock(start=0.0, wall=1.7e9))
    prov_sink = CollectingSink()
    core = ProvisionalCore(scorer, prov_sink)
    results: list[ScoreResult] = []
    for key, payload, t in samples:
        agg.handle_sample(key, payload, rx=t)
        agg.tick(t)
        for k, p in sink.by_key(keys.ALL_FRAMES)[len(results) + core.counters["provisional_failed"]:]:
            if keys.parse(k).kind == "frames":
                out = core.offer(k, p)
                if out is not None:
                    results.append(out)
    (closed,) = sink.decoded(EpisodeClosed, keys.ALL_CLOSED)
    deltas = sink.decoded(EpisodeFrames, keys.ALL_FRAMES)
    assert len(results) >= 3 and all(r.provisional for r in results)  # every 10 s of a 35 s episode
    assert [r.frames for r in results] == sorted({r.frames for r in results})
    # no delta after the close: every delta was published before the announcement
    order = [k for k, _ in sink.items if k.endswith(("/frames", "/closed"))]
    assert order[-1].endswith("/closed") and order.count(order[-1]) == 1
    final = closed.trajectory
    assert json.loads(open(closed.archive.trajectory, "rb").read()) == final  # announced before the files were
    assert open(closed.archive.mcap, "rb").read(8).startswith(b"\x89MCAP")  # finished, at the announced paths
    sent = [f for d in deltas for f in d.sequence]
    assert sent == final["sequence"][:len(sent)]  # the deltas are the final trajectory's frames
    for r in results:
        offline = scorer.score(_prefix_bytes(final, r.frames), None)
        assert r.score == offline.value and r.steps == offline.steps
    assert prov_sink.count(keys.ALL_PROVISIONAL) == len(results)
    # a provisional result is never recorded as the episode's score
    r = results[-1]
    assert not agg.record_score(keys.provisional("fleetA", "r1", closed.episode), encode(r))
    assert not agg.record_score(keys.score("fleetA", "r1", closed.episode), encode(r))
    assert agg.scores.get(agg.closed_index[("fleetA", "r1", closed.episode)]) == {}
    # after the close the core drops the cache and ignores late deltas
    core.closed(keys.closed("fleetA", "r1", closed.episode))
    assert core.offer(*sink.by_key(keys.ALL_FRAMES)[0]) is None and not core.tracks


def test_provisional_scores_over_zenoh_stop_at_close(bus_pair, tmp_path):
    from socnav_stream.aggregator.service import AggregatorService
    from socnav_stream.worker.service import WorkerService

    agg_session, robot_session = bus_pair
    scorer = Scorer(context_table=load_table(CONTEXT_CSV))
    prov, scores, closed = CollectingSink(), CollectingSink(), CollectingSink()
    subs = [robot_session.declare_subscriber(keys.ALL_PROVISIONAL, prov.on_sample),
            robot_session.declare_subscriber(keys.ALL_SCORES, scores.on_sample),
            robot_session.declare_subscriber(keys.ALL_CLOSED, closed.on_sample)]
    agg = AggregatorService(agg_session, tmp_path / "archive", rules=Rules(idle_timeout=30)).start()
    worker = WorkerService(agg_session, scorer, ident="w1").start()
    try:
        wait_until(lambda: subscribed(robot_session, keys.stream("fleetA", "r1", "robot")), 10,
                   message="the aggregator's subscription seen by the robot's session")
        _, samples = _long_samples()
        end = len(samples) - 1
        for upto, want in ((12.5, 1), (24.5, 2), (None, None)):  # publish a third, wait for its provisional
            while samples and (upto is None or samples[0][2] < upto):
                key, payload, _ = samples.pop(0)
                robot_session.put(key, payload)
            if want is not None:
                prov.wait_for(lambda s, w=want: s.count(keys.ALL_PROVISIONAL) >= w, 20, f"{want} provisional")
        scores.wait_for(lambda s: s.count(keys.ALL_SCORES) == 1, 30, "the final score")
        stage = worker.provisional
        wait_until(lambda: stage.queue_depth() == 0 and not stage.core.tracks, 10, message="cache dropped")
    finally:
        worker.stop()
        agg.stop()
        for sub in subs:
            sub.undeclare()
    assert end > 300
    (ann,) = closed.decoded(EpisodeClosed)
    results = prov.decoded(ScoreResult)
    assert len(results) >= 2 and all(r.provisional for r in results)
    assert all(r.frames < ann.frames for r in results)
    for r in results:
        assert r.score == scorer.score(_prefix_bytes(ann.trajectory, r.frames), None).value
    (final,) = scores.decoded(ScoreResult)
    assert not final.provisional and final.score == scorer.score(json.dumps(ann.trajectory).encode()).value
    assert agg.core.counters["scores_recorded"] == 1


def test_prometheus_shows_the_latest_provisional_score_per_robot_until_the_close():
    from exporters.prometheus import PrometheusExporter

    exp = PrometheusExporter(None, server=False, publish_status=False, max_robots_per_fleet=2)

    def prov(robot, episode, value, frames):
        r = ScoreResult(fleet="fa", robot=robot, episode=episode, model_id="m1", flavour="f", training_data="d",
                        feature_mode="reference", score=value, provisional=True, frames=frames)
        exp.process("provisional", keys.provisional("fa", robot, episode), encode(r))

    def get(name, robot):
        return exp.registry.get_sample_value(name, {"fleet": "fa", "robot": robot, "model_id": "m1"})

    prov("r1", "e1", 0.4, 100)
    prov("r1", "e1", 0.6, 200)
    prov("r2", "e9", 0.3, 100)
    prov("r3", "e8", 0.2, 100)  # beyond 2 robots: folded into "_other"
    assert get("socnav_sn26_score_provisional", "r1") == 0.6 and get("socnav_sn26_provisional_frames", "r1") == 200
    assert get("socnav_sn26_score_provisional", "r2") == 0.3 and get("socnav_sn26_score_provisional", "_other") == 0.2
    final = ScoreResult(fleet="fa", robot="r1", episode="e1", model_id="m1", flavour="f", training_data="d",
                        feature_mode="reference", score=0.7)
    exp.process("score", keys.score("fa", "r1", "e1"), encode(final))
    assert get("socnav_sn26_score_provisional", "r1") is None  # closed: no provisional series left
    prov("r1", "e1", 0.5, 210)  # a late provisional of the closed episode is ignored
    assert get("socnav_sn26_score_provisional", "r1") is None
    assert get("socnav_sn26_score_last", "r1") == 0.7
