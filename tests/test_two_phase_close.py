"""Two-phase close (issue 11.3): phase A commits (trajectory JSON) and announces on the processing thread,
phase B (scene messages, MCAP summary, `.active` -> `.mcap`) runs on the closer. Real MCAP files, real
subprocess kill -9 between the phases, readers in the window between them."""

from __future__ import annotations

import copy
import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

from mcap.data_stream import RecordBuilder
from mcap.reader import make_reader
from mcap.records import Metadata

from socnav_stream.aggregator import recovery
from socnav_stream.aggregator.assembly import Rules
from socnav_stream.aggregator.core import Aggregator
from socnav_stream.aggregator.service import CloseWorker
from socnav_stream.archive import TRAJECTORY_ATTACHMENT, Layout, read_episode
from socnav_stream.catalogue import Catalogue
from socnav_stream.cli._archive import _resolve_episode, episode_summary
from socnav_stream.sim import example_trajectory
from socnav_stream.testing import Clock, CollectingSink, samples_from_trajectory
from socnav_stream.wire import keys
from socnav_stream.wire.codec import encode
from socnav_stream.wire.messages import EpisodeClosed, ScoreResult

F = "fleetA"
NOW = 1.7e9
SCENE_TOPICS = {"scene", "tf", "events", "metrics", "grid"}


def feed(agg: Aggregator, robot: str, episode: str) -> None:
    """One whole episode of the example trajectory (as a replaying robot sends it), closed by its `end`."""
    for key, payload, _t in samples_from_trajectory(example_trajectory(), F, robot, episode=episode):
        agg.handle_sample(key, payload)


def make(root: Path, closer=None) -> tuple[Aggregator, CollectingSink]:
    sink = CollectingSink()
    kw = {} if closer is None else {"closer": closer}
    agg = Aggregator(root, sink, rules=Rules(flush_interval=0.0, idle_timeout=1e6, announce_retry=1.0),
                     clock=Clock(start=0.0, wall=NOW), **kw)
    return agg, sink


def announced(sink: CollectingSink, episode: str) -> list[EpisodeClosed]:
    return [m for m in sink.decoded(EpisodeClosed, keys.ALL_CLOSED) if m.episode == episode]


def score_payload(robot: str, episode: str) -> tuple[str, bytes]:
    res = ScoreResult(fleet=F, robot=robot, episode=episode, model_id="m1", flavour="f", training_data="t",
                      feature_mode="clean", score=0.5)
    return keys.score(F, robot, episode), encode(res)


def assert_final(layout: Layout, ref, json_bytes: bytes) -> None:
    """The final MCAP is complete, readable by `mcap` and by the archive reader, with the JSON's bytes."""
    mcap = layout.mcap_path(ref)
    assert mcap.is_file() and not layout.active_path(ref).exists() and not layout.recovering_path(ref).exists()
    assert layout.trajectory_path(ref).read_bytes() == json_bytes
    read = read_episode(mcap)
    assert not read.truncated, read.error
    assert read.trajectory == json.loads(json_bytes)
    assert read.meta["socnav.close"]["reason"] and read.meta["socnav.close"]["frames"]
    assert SCENE_TOPICS <= {t.split("/")[0] for t, _ns, _d in read.foreign}
    with open(mcap, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count > 0
        attachments = list(reader.iter_attachments())
        assert [a.name for a in attachments] == [TRAJECTORY_ATTACHMENT] and attachments[0].data == json_bytes
        assert sum(1 for _ in reader.iter_messages()) == summary.statistics.message_count


# ---------------------------------------------------------------- the two phases

def test_inline_closer_finishes_at_once(tmp_path):
    agg, sink = make(tmp_path)
    feed(agg, "r1", "e1")
    ref = agg.layout.find(F, "r1", "e1")
    assert ref is not None and len(announced(sink, "e1")) == 1
    assert_final(agg.layout, ref, agg.layout.trajectory_path(ref).read_bytes())
    assert agg.counters["finish_failed"] == 0


def test_committed_journal_after_kill9_between_phases_is_finished_not_resumed(tmp_path):
    """A real process closes an episode and is killed -9 by its closer (between phase A and phase B): the
    next start finishes the MCAP (same trajectory bytes), does not resume it, and announces it once."""
    script = f"""
import os, signal, sys
sys.path.insert(0, {str(Path(__file__).parent)!r})
from test_two_phase_close import feed, make
from pathlib import Path
agg, sink = make(Path({str(tmp_path)!r}), closer=lambda job: os.kill(os.getpid(), signal.SIGKILL))
feed(agg, "r1", "e1")
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    layout = Layout(tmp_path)
    ref = layout.find(F, "r1", "e1")
    assert ref is not None and layout.active_path(ref).is_file() and not layout.mcap_path(ref).exists()
    json_bytes = layout.trajectory_path(ref).read_bytes()
    assert read_episode(layout.active_path(ref)).meta["socnav.close"]["reason"]  # in the journal before the JSON

    agg, sink = make(tmp_path)
    assert agg.start() == []  # nothing resumed as open
    assert agg.open_episodes() == {}
    assert_final(layout, ref, json_bytes)
    close = read_episode(layout.mcap_path(ref)).meta["socnav.close"]
    assert close["reason"] == json.loads(json.loads(json_bytes)["metadata"])["close_reason"]
    assert "close-meta-rebuilt" not in close.get("flags", "")
    agg.tick(10.0)
    assert len(announced(sink, "e1")) == 1
    assert agg.record_score(*score_payload("r1", "e1"))
    agg.tick(100.0)
    agg.tick(1000.0)
    assert len(announced(sink, "e1")) == 1  # scored: never announced again
    assert agg.start() == [] and layout.mcap_path(ref).is_file()  # a second start changes nothing


def test_close_metadata_lost_from_the_journal_is_rebuilt_from_the_json(tmp_path):
    """Only a power loss can drop the journal's close record (handed to the OS before the JSON, not
    fsynced): recovery then rebuilds it from the JSON and the journal, flagged."""
    jobs: list = []
    agg, _ = make(tmp_path, closer=jobs.append)  # phase B never runs
    feed(agg, "r1", "e1")
    ref = agg.layout.find(F, "r1", "e1")
    active = agg.layout.active_path(ref)
    meta = read_episode(active).meta["socnav.close"]
    b = RecordBuilder()
    Metadata(name="socnav.close", metadata=meta).write(b)
    size = active.stat().st_size - len(b.end())  # the close record is the journal's last record
    os.truncate(active, size)
    assert "socnav.close" not in read_episode(active).meta
    json_bytes = agg.layout.trajectory_path(ref).read_bytes()
    agg2, _ = make(tmp_path)
    assert agg2.start() == []
    assert_final(agg2.layout, ref, json_bytes)
    close = read_episode(agg2.layout.mcap_path(ref)).meta["socnav.close"]
    assert close["flags"] == "close-meta-rebuilt" and close["reason"] == meta["reason"]
    assert close["frames"] == meta["frames"]


def test_complete_journal_killed_before_its_rename_is_only_renamed(tmp_path):
    agg, _ = make(tmp_path)
    feed(agg, "r1", "e1")
    layout = agg.layout
    ref = layout.find(F, "r1", "e1")
    final = layout.mcap_path(ref).read_bytes()
    os.replace(layout.mcap_path(ref), layout.active_path(ref))  # as if killed between fsync and rename
    assert make(tmp_path)[0].start() == []
    assert layout.mcap_path(ref).read_bytes() == final and not layout.active_path(ref).exists()


# ---------------------------------------------------------------- the closer thread, readers in the window

def test_close_worker_runs_phase_b_off_thread_and_stop_drains_it(tmp_path):
    gate = threading.Event()
    closer = CloseWorker(size=8).start()
    closer(gate.wait)  # holds the worker: every close below waits between phase A and phase B
    agg, sink = make(tmp_path, closer=closer)
    for i in range(3):
        feed(agg, f"r{i}", f"e{i}")
    layout = agg.layout
    refs = [layout.find(F, f"r{i}", f"e{i}") for i in range(3)]
    assert all(r is not None for r in refs)
    assert [len(announced(sink, f"e{i}")) for i in range(3)] == [1, 1, 1]  # announced in phase A
    ref = refs[0]
    active = layout.active_path(ref)
    json_bytes = layout.trajectory_path(ref).read_bytes()
    assert active.is_file() and not layout.mcap_path(ref).exists()

    # readers in the window between phase A and phase B
    assert layout.committed(ref) and layout.closed_mcap(ref) == active
    assert list(layout.iter_closed()) == []  # listed once final
    assert [r.episode for r in layout.iter_closed(finishing=True)] == ["e0", "e1", "e2"]
    read = read_episode(layout.closed_mcap(ref))
    assert read.samples and read.meta["socnav.close"]["reason"] and read.trajectory is None
    assert agg.trajectory_bytes(F, "r0", "e0") == json_bytes  # the trajectory queryable
    msg = recovery.announcement(layout, ref, "agg")
    assert msg is not None and msg.frames == len(json.loads(json_bytes)["sequence"]) and msg.reason
    assert agg.record_score(*score_payload("r0", "e0"))  # a score arriving in the window is recorded
    assert agg.scores.get(ref)["m1"]["score"] == 0.5
    assert _resolve_episode(f"{F}/r0/e0", str(tmp_path), None) == active  # `socnav info FLEET/ROBOT/EP`
    summary = episode_summary(active, str(tmp_path))
    assert summary["finishing"] and summary["trajectory_file"]["size"] == len(json_bytes)
    with Catalogue.open(tmp_path / "cat.sqlite", archive_root=tmp_path) as cat:
        report = cat.sync(layout)
        assert report.unreadable == [] and cat.find("e0") == []
    # a restart in the window would finish it (not resume it): see the kill -9 test above

    gate.set()
    closer.stop()  # drains: every MCAP final before it returns
    assert closer.depth() == 0 and agg.counters["finish_failed"] == 0
    for r in refs:
        assert_final(layout, r, layout.trajectory_path(r).read_bytes())
    assert sorted(x.episode for x in layout.iter_closed()) == ["e0", "e1", "e2"]
    with Catalogue.open(tmp_path / "cat.sqlite", archive_root=tmp_path) as cat:
        cat.sync(layout)
        assert [r.episode for r in cat.find("e0")] == ["e0"]
    closer(lambda: None)  # after stop: inline, no thread


def test_phase_b_failure_leaves_a_committed_journal_for_the_next_start(tmp_path):
    jobs: list = []
    agg, _ = make(tmp_path, closer=jobs.append)
    feed(agg, "r1", "e1")
    layout = agg.layout
    ref = layout.find(F, "r1", "e1")
    json_bytes = layout.trajectory_path(ref).read_bytes()
    active = layout.active_path(ref)
    os.replace(active, tmp_path / "journal")
    active.mkdir()  # phase B cannot append to the journal
    jobs.pop()()
    assert agg.counters["finish_failed"] == 1 and not layout.mcap_path(ref).exists()
    active.rmdir()
    os.replace(tmp_path / "journal", active)
    assert make(tmp_path)[0].start() == []
    assert_final(layout, ref, json_bytes)


# ---------------------------------------------------------------- the grid of phase A, without the scene

def _variants() -> list[dict]:
    """The example trajectory and variants that exercise every tolerant reading rule of `describe`."""
    base = example_trajectory()
    out = [copy.deepcopy(base)]
    t = copy.deepcopy(base)  # moving object, polygon object, ints, bools, missing goal, robot radius
    for k, f in enumerate(t["sequence"]):
        f["objects"][0]["x"] += 0.01 * k
        f["objects"].append({"id": 9, "type": "plant", "x": 2, "y": True, "angle": 0,
                             "shape": {"type": "Polygon", "points": [[0, 0], [0.5, 0], [0.2, 0.4]]}})
        f["objects"].append("not an object")
        f["people"].append({"id": 7, "x": float("nan"), "y": 3})
        if k % 3 == 0:
            del f["goal"]
        if k == 5:
            f["robot"] = {"x": 1, "y": 2.0, "angle": 0.0, "radius": 0.4}
        if k == 9:
            f["robot"]["shape"] = {"type": "rectangle", "width": 0.6, "height": 0.9}
    t["walls"].append([0, 0, "x", 1])
    out.append(t)
    t = copy.deepcopy(base)  # no walls, no objects
    t["walls"] = []
    for f in t["sequence"]:
        f["objects"] = []
    out.append(t)
    out.append({"sequence": [], "walls": []})
    return out


def test_grid_without_scene_equals_grid_from_scene():
    from socnav_stream.scene import describe
    from socnav_stream.scene.grid import occupancy_grid

    for t in _variants():
        assert occupancy_grid(t) == occupancy_grid(describe(t))


def test_service_announces_in_phase_a_and_its_stop_drains_phase_b(tmp_path, bus_pair):
    """Real Zenoh: the service's closer thread is held, so closed episodes wait between the phases (their
    announcements already out); `stop` runs every queued phase B before it returns."""
    from socnav_stream.aggregator.service import AggregatorService
    from socnav_stream.producer.simulate import make_fleet, run_fleet
    from socnav_stream.testing import wait_until

    services, robots = bus_pair
    seen = CollectingSink()
    sub = robots.declare_subscriber("socnav/twopc/*/episodes/*/closed", seen.on_sample)
    agg = AggregatorService(services, tmp_path, key_exprs=["socnav/twopc/**"], ident="twopc-agg").start()
    gate = threading.Event()
    try:
        agg.closer(gate.wait)  # the closer thread waits here: phase B of every close queues behind it
        fleet = make_fleet(robots, 2, seed=11, fleet="twopc")
        run_fleet(fleet, 60.0, rate=None)
        for r in fleet:
            r.producer.close()
        got = wait_until(lambda: seen.decoded(EpisodeClosed) or None, timeout=30, message="an announcement")
        layout = Layout(tmp_path)
        ref = layout.find(got[0].fleet, got[0].robot, got[0].episode)
        assert ref is not None and layout.committed(ref)
        assert not layout.mcap_path(ref).exists() and layout.closed_mcap(ref) == layout.active_path(ref)
        assert agg.status().counters["closes_finishing"] >= 2  # the gate and this close at least
    finally:
        gate.set()
        agg.stop()
        sub.undeclare()
    closed = [m.episode for m in seen.decoded(EpisodeClosed)]
    layout = Layout(tmp_path)
    assert closed and not [p for p in layout.iter_active() if layout.committed(layout.parse(p))]
    for m in seen.decoded(EpisodeClosed):
        r = layout.find(m.fleet, m.robot, m.episode)
        assert_final(layout, r, layout.trajectory_path(r).read_bytes())
