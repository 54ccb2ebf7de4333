"""Issue 9: open episodes survive a restart (resumed from their `.active` journal), with the real core."""

from __future__ import annotations

import json
import shutil

from socnav_stream.aggregator.assembly import Rules
from socnav_stream.aggregator.core import Aggregator
from socnav_stream.archive import Layout, read_episode
from socnav_stream.testing import Clock, CollectingSink
from socnav_stream.wire import keys
from socnav_stream.wire.messages import EpisodeClosed, ErrorRecord

F, R = "fleetA", "r1"
NOW = 1.7e9


def make(root, **rules):
    sink, clock = CollectingSink(), Clock(start=0.0, wall=NOW)
    agg = Aggregator(root, sink, rules=Rules(**{"flush_interval": 0.0, "idle_timeout": 30.0, **rules}), clock=clock)
    return agg, sink, clock


def put(agg, stream, body, robot=R):
    agg.handle_sample(keys.stream(F, robot, stream), json.dumps(body).encode())


def rs(t, seq):
    return {"t": t, "x": t - NOW, "y": 0.0, "angle": 0.0, "seq": seq}


def closed(sink):
    return sink.decoded(EpisodeClosed, keys.ALL_CLOSED)


def open_run(root, n=5, eid="run-1", robot=R):
    agg, sink, clock = make(root)
    put(agg, "env", {"t": NOW, "walls": [[0, 1, 2, 1]], "seq": 0}, robot=robot)
    put(agg, "task", {"t": NOW, "task_id": "t1", "x": 4.0, "y": 0.0, "context": "museum", "seq": 0}, robot=robot)
    put(agg, "episode", {"t": NOW, "action": "start", "episode": eid, "seq": 0}, robot=robot)
    put(agg, "humans", {"t": NOW, "people": [{"id": 1, "x": 1.0, "y": 1.0, "angle": 0.0}], "seq": 0}, robot=robot)
    for k in range(n):
        put(agg, "robot", rs(NOW + 0.1 * k, k), robot=robot)
    return agg, sink, clock


def test_the_next_samples_continue_the_same_episode_with_its_state(tmp_path):
    agg, sink, _ = open_run(tmp_path)
    agg.suspend()
    b, sink2, _ = make(tmp_path)
    (name,) = b.start()
    assert name.endswith("/run-1") and b.counters["episodes_resumed"] == 1
    state = b.robots[(F, R)]
    assert state.episode.builder.episode == "run-1" and state.episode.started
    assert state.task[0].task_id == "t1" and state.env[0].walls == [(0, 1, 2, 1)]
    assert {s: q.last for s, q in state.seq.items()} == {"env": 0, "task": 0, "episode": 0, "humans": 0, "robot": 4}
    for k in range(5, 8):
        put(b, "robot", rs(NOW + 0.1 * k, k))
    put(b, "episode", {"t": NOW + 1, "action": "end", "reason": "arrived", "seq": 1})
    (ep,) = closed(sink2)
    assert not closed(sink)
    assert (ep.episode, ep.reason, ep.frames, ep.lost_samples) == ("run-1", "arrived", 8, 0)
    assert ep.trajectory["walls"] == [[0, 1, 2, 1]] and ep.trajectory["context_description"] == "museum"
    assert ep.trajectory["sequence"][0]["people"][0]["id"] == 1  # the humans held from before the restart
    meta = read_episode(ep.archive.mcap).meta["socnav.episode"]
    assert meta["resumed"] == "1" and meta["episode"] == "run-1"


def test_a_repeated_start_of_the_resumed_episode_continues_it(tmp_path):
    agg, _, _ = open_run(tmp_path)
    agg.suspend()
    b, sink, _ = make(tmp_path)
    b.start()
    put(b, "episode", {"t": NOW + 0.5, "action": "start", "episode": "run-1", "seq": 1})  # the producer reconnects
    for k in range(5, 7):
        put(b, "robot", rs(NOW + 0.1 * k, k))
    put(b, "episode", {"t": NOW + 1, "action": "end", "seq": 2})
    (ep,) = closed(sink)
    assert ep.episode == "run-1" and ep.frames == 7


def test_a_resumed_episode_whose_robot_never_returns_closes_idle_from_the_restart(tmp_path):
    """Its idle timeout counts from the restart plus `RESUME_GRACE` (the history query may hold back every
    producer's samples that long)."""
    from socnav_stream.aggregator.core import RESUME_GRACE

    agg, _, _ = open_run(tmp_path)
    agg.suspend()
    b, sink, clock = make(tmp_path, idle_timeout=30.0)
    b.start()
    clock.advance(29 + RESUME_GRACE)
    b.tick()
    assert not closed(sink)
    clock.advance(2)
    b.tick()
    (ep,) = closed(sink)
    assert ep.reason == "idle-timeout" and ep.frames == 5


def test_a_journal_that_already_ended_is_closed_at_once(tmp_path):
    agg, _, _ = open_run(tmp_path)
    ep = agg.robots[(F, R)].episode
    end = json.dumps({"t": NOW + 1, "action": "end", "reason": "goal", "seq": 1}).encode()
    ep.writer.add("episode", end, int(NOW * 1e9), int((NOW + 1) * 1e9))  # written, then killed before the close
    agg.suspend()
    b, sink, _ = make(tmp_path)
    b.start()
    (closed_ep,) = closed(sink)
    assert closed_ep.reason == "goal" and closed_ep.frames == 5 and not b.open_episodes()


def test_a_crash_during_a_resume_restarts_it_from_the_original(tmp_path):
    agg, _, _ = open_run(tmp_path)
    agg.suspend()
    layout = Layout(tmp_path)
    (active,) = list(layout.iter_active())
    ref = layout.parse(active)
    shutil.copy(active, layout.recovering_path(ref))  # the original, moved aside by the crashed resume
    active.write_bytes(active.read_bytes()[:200])  # ... and the partial copy it was writing
    b, sink, _ = make(tmp_path)
    b.start()
    put(b, "episode", {"t": NOW + 1, "action": "end", "seq": 1})
    (ep,) = closed(sink)
    assert ep.frames == 5 and not list(tmp_path.rglob("*.recovering"))


def test_a_cut_journal_resumes_its_readable_prefix_and_a_foreign_file_is_left_alone(tmp_path):
    agg, _, _ = open_run(tmp_path, n=20)
    agg.suspend()
    layout = Layout(tmp_path)
    (active,) = list(layout.iter_active())
    data = active.read_bytes()
    active.write_bytes(data[:-30])  # a kill -9 in the middle of a record
    junk = active.with_name("junk.mcap.active")
    junk.write_bytes(b"\x00not an mcap at all")
    b, sink, _ = make(tmp_path)
    assert len(b.start()) == 1
    assert junk.exists()
    (err,) = sink.decoded(ErrorRecord, keys.SERVICE_ERRORS)
    assert "junk.mcap.active" in err.reason
    put(b, "episode", {"t": NOW + 3, "action": "end", "seq": 1})
    (ep,) = closed(sink)
    assert 18 <= ep.frames <= 20


def test_each_robot_resumes_its_own_episode(tmp_path):
    root = tmp_path
    agg, _, _ = open_run(root, robot="ra", eid="a-1")
    agg.suspend()
    agg2, _, _ = open_run(root, robot="rb", eid="b-1")
    agg2.suspend()
    b, _, _ = make(root)
    assert sorted(n.rsplit("/", 1)[-1] for n in b.start()) == ["a-1", "b-1"]
    assert b.open_episodes() == {f"{F}/ra": "a-1", f"{F}/rb": "b-1"}


def test_an_aggregator_of_one_fleet_resumes_and_reannounces_only_its_own(tmp_path):
    agg, _, _ = open_run(tmp_path, robot="ra", eid="a-1")
    agg.suspend()
    other, _, _ = make(tmp_path)
    other.handle_sample(keys.stream("fleetB", "rb", "task"), json.dumps({"t": NOW, "x": 1.0, "y": 0.0}).encode())
    other.suspend()
    b, _, _ = make(tmp_path)
    assert [n.split("/")[0] for n in b.start(fleets={"fleetB"})] == ["fleetB"]
    assert len(list(tmp_path.rglob("*.mcap.active"))) == 2  # fleetA's journal left to fleetA's aggregator


def test_history_replayed_after_a_restart_does_not_archive_a_closed_episode_twice(tmp_path):
    agg, sink, _ = open_run(tmp_path)
    put(agg, "episode", {"t": NOW + 1, "action": "end", "seq": 1})
    assert len(closed(sink)) == 1
    b, sink2, _ = make(tmp_path)
    b.start()
    # what the producers' caches hand a restarted aggregator: the same task, start, samples and end again
    put(b, "task", {"t": NOW, "task_id": "t1", "x": 4.0, "y": 0.0, "context": "museum", "seq": 0})
    put(b, "episode", {"t": NOW, "action": "start", "episode": "run-1", "seq": 0})
    for k in range(5):
        put(b, "robot", rs(NOW + 0.1 * k, k))
    put(b, "episode", {"t": NOW + 1, "action": "end", "seq": 1})
    assert not closed(sink2) and b.counters["duplicates"] >= 7
    put(b, "task", {"t": NOW + 10, "task_id": "t2", "x": 4.0, "y": 0.0, "seq": 1})  # live again: a new episode
    for k in range(5, 8):
        put(b, "robot", rs(NOW + 10 + 0.1 * k, k))
    put(b, "episode", {"t": NOW + 11, "action": "end", "seq": 2})
    (ep,) = closed(sink2)
    assert ep.frames == 3 and ep.task["task_id"] == "t2"


def test_a_replayed_first_sample_is_a_duplicate_not_a_producer_restart(tmp_path):
    agg, sink, _ = open_run(tmp_path)
    put(agg, "episode", {"t": NOW + 1, "action": "end", "seq": 1})
    put(agg, "episode", {"t": NOW, "action": "start", "episode": "run-1", "seq": 0})  # history: seq 0, old t
    assert not agg.open_episodes() and agg.counters["duplicates"] == 1
    put(agg, "episode", {"t": NOW + 50, "action": "start", "episode": "run-2", "seq": 0})  # a real restart
    assert agg.open_episodes() == {f"{F}/{R}": "run-2"}
    assert len(closed(sink)) == 1


def test_samples_reported_lost_before_a_restart_stay_counted_in_the_resumed_episode(tmp_path):
    """A gap reported lost into an open episode is journalled (`/socnav/lost`): after a kill and resume the
    episode still counts it, per stream, and the final MCAP holds the loss report."""
    agg, _sink, clock = open_run(tmp_path, n=3, eid="run-1")
    put(agg, "robot", rs(NOW + 0.6, 6))  # seq 3..5 never arrive
    clock.advance(agg.rules.gap_window + 1)
    agg.tick()
    assert agg.robots[(F, R)].episode.builder.lost == 3
    agg.suspend()  # like a kill: the journal stays
    b, sink2, _ = make(tmp_path)
    b.start()
    assert b.robots[(F, R)].episode.builder.lost == 3
    put(b, "robot", rs(NOW + 0.7, 7))
    put(b, "episode", {"t": NOW + 1, "action": "end", "reason": "arrived", "seq": 1})
    (ep,) = closed(sink2)
    assert ep.lost_samples == 3
    read = read_episode(Layout(tmp_path).mcap_path(Layout(tmp_path).find(F, R, "run-1")))
    assert json.loads(read.meta["socnav.close"]["lost_streams"]) == {"robot": 3}
    reports = [json.loads(d) for topic, _, d in read.foreign if topic == "socnav/lost"]
    assert reports == [{"stream": "robot", "lost": 3, "reason": reports[0]["reason"]}]


def test_a_robot_seen_from_its_first_message_reports_what_came_before_its_first_sample(tmp_path):
    """A producer whose first message (order counter 0) arrives and of which nothing was ever archived:
    robot samples before the first one received were sent and lost (e.g. a cache shorter than the time no
    aggregator processed it), so they are reported — but not for a robot the archive already knows."""
    agg, sink, _ = make(tmp_path)
    agg.producer_started(keys.stream(F, R, "env"))
    assert agg.robots[(F, R)].from_start
    put(agg, "task", {"t": NOW, "task_id": "t1", "x": 4.0, "y": 0.0, "seq": 0})
    put(agg, "episode", {"t": NOW, "action": "start", "episode": "run-1", "seq": 0})
    for k in range(7, 10):  # seq 0..6 of the robot stream never arrived
        put(agg, "robot", rs(NOW + 0.1 * k, k))
    put(agg, "episode", {"t": NOW + 1, "action": "end", "reason": "arrived", "seq": 1})
    (ep,) = closed(sink)
    assert ep.lost_samples == 7
    assert json.loads(read_episode(ep.archive.mcap).meta["socnav.close"]["lost_streams"]) == {"robot": 7}
    other, _sink2, _ = make(tmp_path)  # the archive knows this robot now: no inference
    other.producer_started(keys.stream(F, R, "env"))
    assert not other.robots[(F, R)].from_start


def _age_archive(root, seconds):
    """Make every archived file look `seconds` older than the test clock's wall time (past HISTORY_GUARD)."""
    import os

    for path in root.rglob("*.mcap"):
        os.utime(path, (NOW - seconds, NOW - seconds))


def _first_run(tmp_path, robot_samples):
    """A run that sees producer instance 01.. and archives one episode with robot seq 0..robot_samples-1."""
    agg, sink, _ = make(tmp_path)
    agg.producer_seen(keys.stream(F, R, "env"), b"\x01" * 8, 3)
    put(agg, "task", {"t": NOW, "task_id": "t1", "x": 4.0, "y": 0.0, "seq": 0})
    put(agg, "episode", {"t": NOW, "action": "start", "episode": "run-1", "seq": 0})
    for k in range(robot_samples):
        put(agg, "robot", rs(NOW + 0.1 * k, k))
    put(agg, "episode", {"t": NOW + 0.1 * robot_samples, "action": "end", "reason": "arrived", "seq": 1})
    (ep,) = closed(sink)
    return ep


def _second_run(tmp_path, instance, counter, first_seq):
    """A restarted aggregator (the archive's last episode of the robot older than HISTORY_GUARD) that sees
    the producer `instance` from order counter `counter`, then an episode with robot seq first_seq.. +2."""
    b, sink, _ = make(tmp_path)
    b.start()
    if instance is not None:
        b.producer_seen(keys.stream(F, R, "robot"), instance, counter)
    put(b, "episode", {"t": NOW + 10, "action": "start", "episode": "run-2", "seq": 2})
    for k in range(first_seq, first_seq + 3):
        put(b, "robot", rs(NOW + 10 + 0.1 * k, k))
    put(b, "episode", {"t": NOW + 12, "action": "end", "reason": "arrived", "seq": 3})
    (ep,) = closed(sink)
    return b, ep


def test_a_robot_s_sequence_numbers_outlive_the_restart_window(tmp_path):
    """Issue 9.6: every close records the robot's last sequence numbers and producer instance
    (`<root>/<fleet>/<robot>/.seq.json`); a run started long after (no recent episode to read them from)
    that sees the same producer instance continues its streams, so what it sent while no aggregator ran
    and its cache no longer holds is reported lost."""
    first = _first_run(tmp_path, robot_samples=5)
    assert first.lost_samples == 0
    saved = json.loads(Layout(tmp_path).seq_state_path(F, R).read_bytes())
    assert saved["instance"] == "01" * 8 and saved["streams"]["robot"][0] == 4 and saved["streams"]["episode"][0] == 1
    _age_archive(tmp_path, 1000)
    b, ep = _second_run(tmp_path, b"\x01" * 8, 40, first_seq=10)
    assert ep.lost_samples == 5 and b.counters["lost"] == 5  # robot seq 5..9 never arrived
    assert json.loads(read_episode(ep.archive.mcap).meta["socnav.close"]["lost_streams"]) == {"robot": 5}


def test_a_restarted_producer_counts_from_zero_and_without_an_instance_nothing_is_inferred(tmp_path):
    """Another instance than the recorded one restarted since the robot's last close: nothing of it was
    archived, so its streams count from 0 (its seq 0..9 are reported lost, not compared with the old
    instance's numbers). A producer without an order attachment (no instance) gets no inference."""
    _first_run(tmp_path, robot_samples=20)
    _age_archive(tmp_path, 1000)
    keep = tmp_path.parent / f"{tmp_path.name}-copy"
    shutil.copytree(tmp_path, keep)
    _b, ep = _second_run(tmp_path, b"\x02" * 8, 40, first_seq=10)
    assert ep.lost_samples == 10 + 2  # robot seq 0..9 and episode seq 0..1 of the new instance
    _c, ep = _second_run(keep, None, 40, first_seq=10)
    assert ep.lost_samples == 0


def test_a_gap_the_killed_run_had_not_reported_is_waited_for_again_and_then_reported(tmp_path):
    """A run saw robot seq 2..3 missing and was killed before its gap window reported them: the resumed
    episode restores that gap from the journal's sequence numbers (not from memory), so a late sample from
    a cache still fills it, and what never comes is reported lost at the close."""
    agg, _sink, _ = make(tmp_path)
    put(agg, "task", {"t": NOW, "task_id": "t1", "x": 4.0, "y": 0.0, "seq": 0})
    put(agg, "episode", {"t": NOW, "action": "start", "episode": "run-1", "seq": 0})
    for k in (0, 1, 4, 5, 7):  # 2, 3 and 6 missing
        put(agg, "robot", rs(NOW + 0.1 * k, k))
    agg.suspend()  # killed: nothing reported yet
    b, sink2, _ = make(tmp_path)
    b.start()
    assert [(g.first, g.last) for g in b.robots[(F, R)].seq["robot"].gaps] == [(2, 3), (6, 6)]
    put(b, "robot", rs(NOW + 0.6, 6))  # recovered from a cache after the restart
    put(b, "robot", rs(NOW + 0.8, 8))
    put(b, "episode", {"t": NOW + 1, "action": "end", "reason": "arrived", "seq": 1})
    (ep,) = closed(sink2)
    assert ep.lost_samples == 2 and b.counters["recovered_samples"] == 1


def test_holes_already_reported_are_not_reported_twice():
    from socnav_stream.aggregator.recovery import unreported_holes

    assert unreported_holes({"robot": {0, 1, 4, 5, 9}}, {"robot": 3}) == {"robot": [(7, 8)]}
    assert unreported_holes({"robot": {0, 1, 4, 5, 9}}, {"robot": 2}) == {"robot": [(6, 8)]}
    assert unreported_holes({"robot": {0, 1, 4}, "humans": {3}}, {}) == {"robot": [(2, 3)]}


def test_the_resume_point_of_a_producer_is_what_the_journal_or_the_sequence_record_holds(tmp_path):
    """`Aggregator.resume_point` (what `CausalOrder` continues a producer from after a restart): per stream
    in `wire.keys.STREAMS` order, the messages of the same instance already handled: from the resumed
    journal (it names the instance), else from `.seq.json`; another instance, or none known: None."""
    agg, _sink, _ = make(tmp_path)
    agg.producer_seen(keys.stream(F, R, "env"), b"\x07" * 8, 0)
    put(agg, "env", {"t": NOW, "walls": [[0, 1, 2, 1]], "seq": 0})
    put(agg, "task", {"t": NOW, "task_id": "t1", "x": 4.0, "y": 0.0, "seq": 0})
    put(agg, "episode", {"t": NOW, "action": "start", "episode": "run-1", "seq": 0})
    for k in range(4):
        put(agg, "robot", rs(NOW + 0.1 * k, k))
    agg.suspend()
    b, _sink2, _ = make(tmp_path)
    b.start()
    src = f"socnav/{F}/{R}"
    assert keys.STREAMS == ("robot", "humans", "objects", "task", "env", "episode")
    assert b.resume_point(src, b"\x07" * 8) == [4, 0, 0, 1, 1, 1]
    assert b.resume_point(src, b"\x08" * 8) is None and b.resume_point(f"socnav/{F}/other", b"\x07" * 8) is None
    first = _first_run(tmp_path / "closed", robot_samples=5)  # closed: only `.seq.json` tells
    assert first.lost_samples == 0
    c, _sink3, _ = make(tmp_path / "closed")
    assert c.resume_point(src, b"\x01" * 8) == [5, 0, 0, 1, 0, 2]
    assert c.resume_point(src, b"\x02" * 8) is None


def test_an_empty_journal_left_by_a_kill_during_its_claim_is_removed_and_its_id_reused(tmp_path):
    """A kill between claiming an episode (its empty `.active` file) and writing its header leaves a
    0-byte journal: it holds nothing, so the next start removes it, and the episode (replayed from the
    producer's cache) is archived under its own id, not `<id>-2`."""
    ref = Layout(tmp_path).claim(F, R, "run-7", NOW)
    active = Layout(tmp_path).active_path(ref)
    assert active.exists() and active.stat().st_size == 0
    b, sink, _ = make(tmp_path)
    assert b.start() == [] and not active.exists()
    assert not sink.decoded(ErrorRecord, keys.SERVICE_ERRORS)
    put(b, "task", {"t": NOW, "task_id": "t1", "x": 4.0, "y": 0.0, "seq": 0})
    put(b, "episode", {"t": NOW, "action": "start", "episode": "run-7", "seq": 0})
    for k in range(3):
        put(b, "robot", rs(NOW + 0.1 * k, k))
    put(b, "episode", {"t": NOW + 1, "action": "end", "reason": "arrived", "seq": 1})
    (ep,) = closed(sink)
    assert ep.episode == "run-7" and ep.frames == 3


def test_after_a_restart_the_idle_grace_counts_from_the_subscription_and_an_unheard_robot_gets_the_outage_grace(
        tmp_path):
    """`Aggregator.listening` (called once the samples are subscribed, after `start`): Zenoh holds each
    stream's live samples until its history query is over, so a resumed episode without a robot sample
    since then is not idle before `Rules.outage_grace`; one heard from again times out as usual, from
    `RESUME_GRACE` after the subscription."""
    from socnav_stream.aggregator.core import RESUME_GRACE

    for robot in ("r1", "r2"):
        agg, _, _ = open_run(tmp_path, robot=robot, eid=f"{robot}-run")
        agg.suspend()
    b, sink, clock = make(tmp_path, idle_timeout=5.0, outage_grace=30.0)
    b.start()
    clock.advance(20.0)  # a slow start: the grace counts from the subscription, not from here
    b.listening()
    clock.advance(0.5)
    put(b, "robot", rs(NOW + 0.5, 5), robot="r2")
    clock.advance(RESUME_GRACE + 5.0 + 0.5)
    b.tick()
    assert {c.robot for c in closed(sink)} == {"r2"}  # heard from, then silent past the idle timeout
    clock.advance(30.0 - RESUME_GRACE - 6.0 - 1.0)
    b.tick()
    assert {c.robot for c in closed(sink)} == {"r2"}  # r1 not heard from since: within the outage grace
    clock.advance(2.0)
    b.tick()
    assert {c.robot for c in closed(sink)} == {"r1", "r2"}
    assert {c.reason for c in closed(sink)} == {"idle-timeout"}


def test_listening_after_a_first_start_changes_nothing(tmp_path):
    b, _sink, _clock = make(tmp_path, idle_timeout=5.0)
    b.start()
    b.listening()
    assert b.machine.quiet_until == float("-inf") and b.machine.reconnected_at == float("-inf")


def test_the_handled_points_are_what_a_restarted_aggregator_may_drop_from_the_replayed_history(tmp_path):
    """`Aggregator.handled_points`: per stream key, the producer instance and the index below which its
    messages are handled: up to the first gap not yet reported for a resumed episode (the replay may fill
    it), else the last number + 1; a robot without an open episode from its `.seq.json`."""
    agg, _sink, _ = make(tmp_path)
    agg.producer_seen(keys.stream(F, R, "env"), b"\x07" * 8, 0)
    put(agg, "task", {"t": NOW, "task_id": "t1", "x": 4.0, "y": 0.0, "seq": 0})
    put(agg, "episode", {"t": NOW, "action": "start", "episode": "run-1", "seq": 0})
    for k in (0, 1, 4, 5):  # 2 and 3 missing, not reported yet
        put(agg, "robot", rs(NOW + 0.1 * k, k))
    agg.suspend()
    b, _sink2, _ = make(tmp_path)
    b.start()
    points = b.handled_points()
    assert points == {keys.stream(F, R, "robot"): (b"\x07" * 8, 2), keys.stream(F, R, "task"): (b"\x07" * 8, 1),
                      keys.stream(F, R, "episode"): (b"\x07" * 8, 1)}
    _first_run(tmp_path / "closed", robot_samples=5)
    c, _sink3, _ = make(tmp_path / "closed")
    c.start()
    assert c.handled_points() == {keys.stream(F, R, "robot"): (b"\x01" * 8, 5),
                                  keys.stream(F, R, "task"): (b"\x01" * 8, 1),
                                  keys.stream(F, R, "episode"): (b"\x01" * 8, 2)}


def test_a_restart_reads_only_each_robot_s_newest_closed_episode(tmp_path, monkeypatch):
    """`recovery.recent_ends` reads one episode per robot (the newest), not every recent one: on a
    busy archive that took 108 s of a restart."""
    import os

    from socnav_stream.aggregator import recovery

    agg, sink, _ = make(tmp_path)
    for n in range(3):
        put(agg, "task", {"t": NOW + n, "task_id": f"t{n}", "x": 4.0, "y": 0.0, "seq": n})
        put(agg, "episode", {"t": NOW + n, "action": "start", "episode": f"run-{n}", "seq": 2 * n})
        for k in range(3):
            put(agg, "robot", rs(NOW + n + 0.1 * k, 3 * n + k))
        put(agg, "episode", {"t": NOW + n + 0.5, "action": "end", "reason": "arrived", "seq": 2 * n + 1})
    assert len(closed(sink)) == 3
    for ep, age in zip(closed(sink), (30, 20, 10), strict=True):
        os.utime(ep.archive.mcap, (NOW - age, NOW - age))
    reads: list[str] = []
    real = recovery.read_episode
    monkeypatch.setattr(recovery, "read_episode", lambda path: reads.append(str(path)) or real(path))
    ends = recovery.recent_ends(Layout(tmp_path), 120.0, NOW)
    assert len(reads) == 1 and reads[0].endswith("run-2.mcap")
    end = ends[(F, R)]
    assert end.last_seq == {"task": 2, "episode": 5, "robot": 8} and end.t_end == NOW + 2.2


def test_the_chaos_ledger_counts_the_samples_of_a_refused_short_episode_as_reported(tmp_path):
    """`producer.scripted.check_archive`: an episode closed with fewer than `min_frames` frames is refused
    (its `.rejected` record names the reason and counts the samples it held, and the losses reported into
    it); those samples are reported, not silent."""
    from types import SimpleNamespace

    from socnav_stream.producer.scripted import Planned, check_archive

    agg, sink, _ = make(tmp_path)
    put(agg, "task", {"t": NOW, "task_id": "t1", "x": 4.0, "y": 0.0, "seq": 0})
    put(agg, "episode", {"t": NOW, "action": "start", "episode": "e0", "seq": 0})
    for k in (0, 1):
        put(agg, "robot", rs(NOW + 0.1 * k, k))
    put(agg, "episode", {"t": NOW + 0.2, "action": "end", "reason": "arrived", "seq": 1})
    put(agg, "episode", {"t": NOW + 0.2, "action": "start", "episode": "e1", "seq": 2})
    put(agg, "robot", rs(NOW + 0.5, 5))  # 2..4 never arrive: e1 closes with one frame
    put(agg, "episode", {"t": NOW + 0.6, "action": "end", "reason": "arrived", "seq": 3})
    assert [c.episode for c in closed(sink)] == ["e0"]
    ledger = SimpleNamespace(episodes=[
        Planned(R, "e0", [round(NOW + 0.1 * k, 6) for k in (0, 1)], ended=True),
        Planned(R, "e1", [round(NOW + 0.1 * k, 6) for k in (2, 3, 4, 5)], ended=True)])
    rep = check_archive(tmp_path, F, [ledger], [])
    assert (rep.sent, rep.archived, rep.lost_reported, rep.lost_silent) == (6, 2, 4, 0), rep.problems
