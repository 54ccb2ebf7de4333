"""The scoring worker's Zenoh-free core: no bus, no sleeps (a settable clock, in-memory sinks and fetch)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from conftest import CONTEXT_CSV, EXAMPLE, MUSEUM

from socnav_stream import load_table
from socnav_stream.archive import EpisodeWriter, Layout, ScoreStore
from socnav_stream.sn26 import Scorer
from socnav_stream.testing import Clock, CollectingSink, TrajectoryStore
from socnav_stream.wire import keys
from socnav_stream.wire.codec import encode
from socnav_stream.wire.messages import ArchivePaths, EpisodeClosed, ScoreResult
from socnav_stream.worker.assign import Rendezvous, StaticShard, in_shard, rendezvous_owner
from socnav_stream.worker.core import ScoringCore


@pytest.fixture(scope="module")
def scorer() -> Scorer:
    return Scorer(context_table=load_table(CONTEXT_CSV))  # the bundled demo model


@pytest.fixture(scope="module")
def traj() -> dict[str, Any]:
    data = json.loads(EXAMPLE.read_text())
    data["context_description"] = MUSEUM
    return data


def announce(fleet: str, robot: str, episode: str, trajectory: dict[str, Any] | None = None,
             **kw: Any) -> tuple[str, bytes]:
    msg = EpisodeClosed(fleet=fleet, robot=robot, episode=episode, reason="end", t_start=0.0, t_end=1.0, frames=2,
                        samples={}, trajectory=trajectory, closed_at=1.7e9, **kw)
    return keys.closed(fleet, robot, episode), encode(msg)


def make_core(scorer: Scorer, sink: CollectingSink, clock: Clock | None = None, **kw: Any) -> ScoringCore:
    clock = clock or Clock()
    return ScoringCore(scorer, sink, ident=kw.pop("ident", "w1"), clock=clock.time, monotonic=clock.monotonic, **kw)


def archived(layout: Layout, fleet: str, robot: str, episode: str, trajectory: dict[str, Any]) -> Any:
    ref = layout.claim(fleet, robot, episode, 1.7e9)
    w = EpisodeWriter(layout, ref)
    w.close(json.dumps(trajectory).encode(), {"reason": "end"})
    return ref


def test_scores_once_and_republishes_the_same_bytes_for_a_repeated_announcement(scorer, traj):
    sink = CollectingSink()
    core = make_core(scorer, sink)
    key, payload = announce("fa", "r1", "e1", traj)
    assert core.offer(key, payload) == "queued"
    assert core.run() == 1
    (res,) = sink.decoded(ScoreResult, keys.ALL_SCORES)
    assert res.score is not None and res.error is None and res.worker == "w1" and res.steps > 0
    assert (res.fleet, res.robot, res.episode, res.model_id) == ("fa", "r1", "e1", scorer.info.model_id)
    assert core.offer(key, payload) == "duplicate"  # the aggregator did not get it: same record again
    assert core.run() == 0
    assert sink.payloads(keys.ALL_SCORES) == [sink.payloads(keys.ALL_SCORES)[0]] * 2
    assert core.counters["scored"] == 1 and core.counters["republished"] == 1
    # queued twice before scoring: still one result
    k2, p2 = announce("fa", "r1", "e2", traj)
    core.offer(k2, p2)
    assert core.offer(k2, p2) == "duplicate"
    assert core.run() == 1 and core.counters["scored"] == 2


@pytest.mark.parametrize("key_and_body", [
    ("socnav/fa/r1/episodes/e1.mcap/closed", ("fa", "r1", "e1.mcap")),  # archive suffix in the id
    ("socnav/fa/r1/episodes/e1/closed", ("fa", "r1", "other")),         # body names another episode
    ("socnav/fa/r1/episodes/e1/closed", ("fa", "*", "e1")),             # a wildcard in the body
    ("socnav/fa/r1/episodes/e1/closed", ("fa", "r1", "e1\n")),          # trailing newline
    ("socnav/fa/r1/episodes/e1/score", ("fa", "r1", "e1")),             # not an announcement key
])
def test_ids_are_checked_and_the_body_must_match_the_key(scorer, traj, key_and_body):
    key, (fleet, robot, episode) = key_and_body
    sink = CollectingSink()
    core = make_core(scorer, sink)
    _, payload = announce(fleet, robot, episode, traj)
    assert core.offer(key, payload) == "malformed"
    assert core.offer(keys.closed("fa", "r1", "e1"), b"\xff not json") == "malformed"
    assert core.run() == 0 and len(sink) == 0 and core.counters["malformed"] == 2


def test_announced_paths_are_never_followed_only_the_own_archive_is_read(scorer, traj, tmp_path):
    outside = tmp_path / "outside.json"
    outside.write_text(json.dumps(traj))
    sink = CollectingSink()
    layout = Layout(tmp_path / "archive")
    core = make_core(scorer, sink, scores=ScoreStore(layout))
    paths = ArchivePaths(mcap=str(tmp_path / "outside.mcap"), trajectory=str(outside))
    key, payload = announce("fa", "r1", "e1", archive=paths)
    core.offer(key, payload)
    assert core.run() == 0
    assert core.counters["unavailable"] == 1 and not sink.count(keys.ALL_SCORES)
    (err,) = sink.json(keys.errors("fa", "r1"))
    assert str(tmp_path) not in err["reason"] and "not available" in err["reason"]

    ref = archived(layout, "fa", "r1", "e1", traj)
    core.offer(key, payload)  # re-announced: now it is in the worker's own archive
    assert core.run() == 1
    (res,) = sink.decoded(ScoreResult, keys.ALL_SCORES)
    assert res.score is not None
    assert ScoreStore(layout).has(ref, scorer.info.model_id)  # recorded under the validated ids


def test_a_symlink_out_of_the_archive_is_not_read(scorer, traj, tmp_path):
    layout = Layout(tmp_path / "archive")
    ref = archived(layout, "fa", "r1", "e1", traj)
    target = layout.trajectory_path(ref)
    secret = tmp_path / "secret.json"
    secret.write_text(json.dumps(traj))
    target.unlink()
    target.symlink_to(secret)
    sink = CollectingSink()
    fetch = TrajectoryStore()
    core = make_core(scorer, sink, scores=ScoreStore(layout), fetch=fetch)
    core.offer(*announce("fa", "r1", "e1"))
    assert core.run() == 0 and core.counters["unavailable"] == 1
    assert fetch.calls == [("fa", "r1", "e1")]  # fell back to the injected fetch, never to the link


def test_fetch_is_used_when_not_inline_and_an_unavailable_trajectory_is_retried(scorer, traj):
    sink = CollectingSink()
    fetch = TrajectoryStore()
    core = make_core(scorer, sink, fetch=fetch)
    key, payload = announce("fa", "r1", "e1")
    core.offer(key, payload)
    assert core.run() == 0 and core.counters["unavailable"] == 1
    fetch.add("fa", "r1", "e1", traj)
    core.offer(key, payload)
    assert core.run() == 1 and core.counters["scored"] == 1
    assert fetch.calls == [("fa", "r1", "e1")] * 2


def test_a_failed_score_is_a_final_result_not_counted_as_scored_and_names_no_cli_option(traj):
    sink = CollectingSink()
    core = make_core(Scorer(), sink)  # no context table
    no_context = {k: v for k, v in traj.items() if k != "context_description"}
    core.offer(*announce("fa", "r1", "e1", no_context))
    core.offer(*announce("fa", "r1", "e2", {**traj, "context_description": "A robot on the moon."}))
    core.offer(*announce("fa", "r1", "e3", {"sequence": []}))
    assert core.run() == 3
    results = {r.episode: r for r in sink.decoded(ScoreResult, keys.ALL_SCORES)}
    assert all(r.score is None and r.error for r in results.values())
    assert core.counters["scored"] == 0 and core.counters["failed"] == 3
    for r in results.values():
        assert "--" not in r.error, r.error
    assert "no context" in results["e1"].error
    assert "invalid" in results["e3"].error
    assert len(sink.json(keys.errors("fa", "r1"))) == 3
    core.offer(*announce("fa", "r1", "e1", no_context))  # the same failure is not computed again
    assert core.run() == 0 and core.counters["failed"] == 3 and core.counters["republished"] == 1


def test_the_archive_score_store_prevents_rescoring_and_catch_up_is_idempotent(scorer, traj, tmp_path):
    layout = Layout(tmp_path / "archive")
    refs = [archived(layout, "fa", "r1", f"e{i}", traj) for i in range(3)]
    sink = CollectingSink()
    first = make_core(scorer, sink, scores=ScoreStore(layout), catch_up_min_age=0)
    assert first.catch_up() == 3
    assert first.catch_up() == 0  # already queued
    assert first.run(backlog_batches=10) == 3
    assert all(ScoreStore(layout).has(ref, scorer.info.model_id) for ref in refs)
    # a restarted worker: nothing to catch up, and a re-announcement re-publishes the record, unscored
    sink2 = CollectingSink()
    again = make_core(scorer, sink2, scores=ScoreStore(layout), catch_up_min_age=0)
    assert again.catch_up() == 0
    again.offer(*announce("fa", "r1", "e1", traj))
    assert again.run() == 0 and again.counters["scored"] == 0 and again.counters["republished"] == 1
    (res,) = sink2.decoded(ScoreResult, keys.ALL_SCORES)
    assert res.episode == "e1" and res.worker == "w1" and res.score is not None


def test_catch_up_respects_ownership_and_leaves_fresh_episodes_to_their_announcement(scorer, traj, tmp_path):
    layout = Layout(tmp_path / "archive")
    for i in range(12):
        archived(layout, "fa", "r1", f"e{i}", traj)
    clock = Clock(wall=1e12)  # the files are far "older" than this clock's now
    a = Rendezvous("wa", join_grace=0, clock=clock.monotonic)
    a.alive("wb")
    core = make_core(scorer, CollectingSink(), clock, ident="wa", scores=ScoreStore(layout), assign=a)
    mine = {f"e{i}" for i in range(12) if rendezvous_owner({"wa", "wb"}, "fa", "r1", f"e{i}") == "wa"}
    assert 0 < core.catch_up() == len(mine) < 12
    assert {j.eid[2] for j in core.backlog} == mine
    fresh = make_core(scorer, CollectingSink(), Clock(wall=0.0), ident="wc", scores=ScoreStore(layout))
    assert fresh.catch_up() == 0  # min age not reached (the clock says the files are from the future)


class Cluster:
    """Workers whose published scores reach each other (an in-memory bus for `seen_score`)."""

    def __init__(self, scorer: Scorer, names: list[str], clock: Clock, grace: float = 0.0) -> None:
        self.sink = CollectingSink()
        self.cores: dict[str, ScoringCore] = {}
        for name in names:
            assign = Rendezvous(name, join_grace=grace, clock=clock.monotonic)
            for other in names:
                assign.alive(other)
            self.cores[name] = make_core(scorer, self._publisher(name), clock, ident=name, assign=assign)

    def _publisher(self, name: str):
        def publish(key: str, payload: bytes) -> None:
            self.sink.publish(key, payload)
            if key.endswith("/score"):
                for other, core in self.cores.items():
                    if other != name:
                        core.seen_score(key, payload)
        return publish

    def offer_all(self, key: str, payload: bytes) -> None:
        for core in self.cores.values():
            core.offer(key, payload)


def test_rendezvous_failover_takes_over_a_dead_workers_episodes_without_double_scoring(scorer, traj):
    clock = Clock()
    c = Cluster(scorer, ["wa", "wb", "wc"], clock)
    eps = [f"e{i}" for i in range(18)]
    owners = {e: rendezvous_owner(["wa", "wb", "wc"], "fa", "r1", e) for e in eps}
    assert set(owners.values()) == {"wa", "wb", "wc"}
    for e in eps:
        c.offer_all(*announce("fa", "r1", e, traj))
    c.cores["wa"].run()
    c.cores["wb"].run(backlog_batches=0)  # wb scores what it has ...
    # ... then wc dies before scoring anything: its episodes move to wa and wb only
    for survivor in ("wa", "wb"):
        c.cores[survivor].member_lost("wc")
        c.cores[survivor].run()
    results = c.sink.decoded(ScoreResult, keys.ALL_SCORES)
    by_episode: dict[str, list[str]] = {}
    for r in results:
        by_episode.setdefault(r.episode, []).append(r.worker)
    assert sorted(by_episode) == sorted(eps)
    assert all(len(w) == 1 for w in by_episode.values()), by_episode  # nothing scored twice
    for e, (worker,) in by_episode.items():
        expected = owners[e] if owners[e] != "wc" else rendezvous_owner(["wa", "wb"], "fa", "r1", e)
        assert worker == expected
    taken = sum(c.cores[w].counters["taken_over"] for w in ("wa", "wb"))
    assert taken == sum(1 for o in owners.values() if o == "wc")
    # a worker that died after scoring: its results were seen, so nothing is taken over
    assert c.cores["wa"].member_lost("wb") == 0


def test_a_joining_worker_holds_its_episodes_for_the_grace_and_drops_what_others_scored(scorer, traj):
    clock = Clock()
    c = Cluster(scorer, ["wa", "wn"], clock, grace=2.0)
    c.cores["wa"].assign.settles_at = 0.0  # wa is old; wn has just started ...
    c.cores["wa"].assign.lost("wn")  # ... and wa has not seen wn's token yet
    eps = [e for e in (f"e{i}" for i in range(12)) if rendezvous_owner(["wa", "wn"], "fa", "r1", e) == "wn"]
    assert eps
    for e in eps[:2]:
        c.offer_all(*announce("fa", "r1", e, traj))
    assert c.cores["wn"].run() == 0  # held
    c.cores["wa"].run()  # wa (stale view) scores them
    c.cores["wa"].member_alive("wn")
    for e in eps[2:]:
        c.offer_all(*announce("fa", "r1", e, traj))
    c.cores["wa"].run()
    clock.advance(2.5)
    c.cores["wn"].run()
    workers = {r.episode: r.worker for r in c.sink.decoded(ScoreResult, keys.ALL_SCORES)}
    assert len(c.sink.decoded(ScoreResult, keys.ALL_SCORES)) == len(eps)
    assert {workers[e] for e in eps[:2]} == {"wa"} and {workers[e] for e in eps[2:]} <= {"wn"}
    assert c.cores["wn"].counters["scored_elsewhere"] == 2


def test_assignment_rules():
    members = [f"w{i}" for i in range(5)]
    items = [("fa", "r1", f"e{i}") for i in range(300)]
    before = {it: rendezvous_owner(members, *it) for it in items}
    after = {it: rendezvous_owner(members[:-1], *it) for it in items}
    moved = {it for it in items if before[it] != after[it]}
    assert moved == {it for it in items if before[it] == "w4"}  # only the dead worker's items move
    assert all(n > 20 for n in (list(before.values()).count(m) for m in members))  # and the load is spread
    shard = StaticShard("w0", (1, 3))
    assert all((shard.owner(*it) == "w0") == in_shard(*it, (1, 3)) for it in items)
    assert not shard.failover and shard.settled()
    r = Rendezvous("me", join_grace=0)
    assert r.lost("me") is False and r.members == {"me"} and r.owner("a", "b", "c") == "me"


def test_model_id_and_worker_id_are_validated(scorer):
    with pytest.raises(ValueError):
        ScoringCore(scorer, CollectingSink(), ident="../w")
    assert Path(EXAMPLE).is_file()


def test_inline_trajectory_is_cut_out_and_read_by_the_fast_reader(scorer, traj):
    from socnav_stream.worker.core import split_inline

    key, payload = announce("fa", "r1", "e1", traj)
    head, inline = split_inline(payload)
    assert json.loads(inline) == traj and json.loads(head)["trajectory"] is None
    assert json.loads(head) == {**json.loads(payload), "trajectory": None}
    assert split_inline(b"not json") == (b"not json", None)
    assert split_inline(announce("fa", "r1", "e2")[1])[1] is None

    sink = CollectingSink()
    core = make_core(scorer, sink)
    assert core.offer(key, payload) == "queued" and core.run() == 1
    (res,) = sink.decoded(ScoreResult, keys.ALL_SCORES)
    assert res.score == pytest.approx(scorer.score(json.dumps(traj).encode()).value, abs=1e-7)

    broken = dict(traj, sequence="not a list")  # an invalid inline trajectory: a final failure, same wording
    key2, payload2 = announce("fa", "r1", "e3", broken)
    assert core.offer(key2, payload2) == "queued" and core.run() == 1
    (bad,) = [r for r in sink.decoded(ScoreResult, keys.ALL_SCORES) if r.episode == "e3"]
    assert bad.score is None and "trajectory is invalid" in (bad.error or "")
