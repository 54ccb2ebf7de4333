"""The archive layout: ids → file names and back, claims that never overwrite, recovery that skips what
is not its own, score records out of reach of any id, one documented file mode (issue 10, issue 12.9)."""

from __future__ import annotations

import datetime as dt
import os
import stat
import time
from pathlib import Path

import pytest

from socnav_stream.archive import EpisodeRef, EpisodeWriter, Layout, ScoreStore, read_episode
from socnav_stream.errors import ArchiveError, SocnavError
from socnav_stream.wire import keys
from socnav_stream.wire.codec import Rejection, decode
from socnav_stream.wire.keys import InvalidId, check_id
from socnav_stream.wire.messages import EpisodeControl

DAY0 = dt.datetime(2026, 3, 1, 12, tzinfo=dt.UTC).timestamp()
DAY1 = DAY0 + 86400
ROBOT = b'{"v":1,"t":%d.0,"x":0.0,"y":0.0,"angle":0.0}'


def _closed(layout: Layout, fleet: str, robot: str, episode: str, opened_at: float = DAY0,
            frames: int = 3) -> EpisodeRef:
    ref = layout.claim(fleet, robot, episode, opened_at)
    w = EpisodeWriter(layout, ref, opened_at=opened_at)
    for i in range(frames):
        w.add("robot", ROBOT % i, time.time_ns(), i * 10**9)
    w.close(b'{"frames": %d}' % frames, {"reason": "end"})
    return ref


# ---------------------------------------------------------------- ids (issue 10.1, 10.4, 10.8)

@pytest.mark.parametrize("bad", ["r\n", "r\r\n", "\nr", "A.score.x", "A.score.sn26-gru-1", "ab.score", "r.mcap",
                                 "r.mcap.active", "r.mcap.active.recovering", "x.json", "X.JSON", "e.lock",
                                 "e.tmp", "a.Active.b", "a..b", ".hidden", "-x", "", "a/b", "a b", "x" * 65,
                                 "alive", "episodes", "errors", "scores", "rejected"])
def test_check_id_refuses_unsafe_ids_and_says_why(bad):
    with pytest.raises(InvalidId) as err:
        check_id(bad, "robot")
    assert "robot" in str(err.value) and repr(bad) in str(err.value)
    assert not keys.is_id(bad)


@pytest.mark.parametrize("good", ["r", "robot-01", "ep-20261216T101010-abc123-0001", "a.b_c-d", "x" * 64,
                                  "score", "mcap", "json2", "e1-2"])
def test_check_id_accepts_ordinary_ids(good):
    assert check_id(good) == good


def test_invalid_id_lives_in_errors_and_is_a_value_error():
    assert keys.InvalidId is InvalidId
    assert issubclass(InvalidId, SocnavError) and issubclass(InvalidId, ValueError)


@pytest.mark.parametrize("version", ["1.0", "true", "2", '"1"'])
def test_wire_version_must_be_the_integer_1(version):
    with pytest.raises(Rejection) as err:
        decode(EpisodeControl, b'{"v": %s, "t": 1.0, "action": "start"}' % version.encode())
    assert err.value.field == "v"
    assert decode(EpisodeControl, b'{"v": 1, "t": 1.0, "action": "start"}').v == 1


# ---------------------------------------------------------------- paths and parsing

def test_paths_parse_back_to_their_episode(tmp_path):
    layout = Layout(tmp_path)
    ref = layout.claim("fleetA", "robot1", "ep.1", DAY0)
    assert ref == EpisodeRef("fleetA", "robot1", "2026-03-01", "ep.1")
    paths = [layout.mcap_path(ref), layout.active_path(ref), layout.recovering_path(ref),
             layout.trajectory_path(ref), layout.score_path(ref, "sn26-gru-1"), layout.rejected_path(ref)]
    assert len(set(paths)) == len(paths)
    for p in paths:
        assert layout.parse(p) == ref, p
        assert p.is_relative_to(tmp_path / "fleetA" / "robot1" / "2026-03-01")
    assert ref.name == "fleetA/robot1/2026-03-01/ep.1"


@pytest.mark.parametrize("rel", ["fleetA/robot1/2026-03-01/ep.mcap.abc123.tmp", "fleetA/robot1/2026-03-01/x.txt",
                                 "fleetA/robot1/notaday/ep.mcap", "fleetA/robot1/2026-03-01/A.score.m.json",
                                 "fleetA/robot1/2026-03-01/.scores/ep/bad..id.json", "fleetA/ep.mcap",
                                 "fle et/robot1/2026-03-01/ep.mcap", "fleetA/robot1/2026-03-01/r\n.mcap"])
def test_parse_refuses_what_is_not_an_archive_name(tmp_path, rel):
    assert Layout(tmp_path).parse(tmp_path / rel) is None


def test_locate_finds_the_archive_of_a_file(tmp_path):
    layout = Layout(tmp_path / "archive")
    ref = _closed(layout, "f", "r", "e")
    for p in (layout.mcap_path(ref), layout.trajectory_path(ref), layout.score_path(ref, "m"),
              layout.rejected_path(ref)):
        found = Layout.locate(p)
        assert found is not None and found[0].root == tmp_path / "archive" and found[1] == ref
    assert Layout.locate(tmp_path / "x.mcap") is None and Layout.locate("/e.mcap") is None


def test_parse_refuses_paths_outside_the_root(tmp_path):
    layout = Layout(tmp_path / "archive")
    assert layout.parse(tmp_path / "other" / "f" / "r" / "2026-03-01" / "e.mcap") is None
    assert layout.parse("/etc/hostname") is None


def test_score_records_are_out_of_reach_of_any_id(tmp_path):
    """Issue 10.4: an episode id `A.score.<model>` cannot exist, and score records live in `.scores/`, a
    directory name no id can have (ids start with a letter or digit)."""
    layout = Layout(tmp_path)
    ref = _closed(layout, "f", "r", "A")
    with pytest.raises(InvalidId):
        layout.claim("f", "r", "A.score.sn26-gru-1", DAY0)
    with pytest.raises(InvalidId):
        layout.score_path(ref, "../../etc")
    score = layout.score_path(ref, "sn26-gru-1")
    assert score.parent.parent.name == ".scores"
    with pytest.raises(InvalidId):
        check_id(score.parent.parent.name)


# ---------------------------------------------------------------- claims never overwrite (issue 10.3)

def test_reused_episode_id_keeps_both_episodes(tmp_path):
    layout = Layout(tmp_path)
    first = _closed(layout, "f", "r", "1", frames=40)
    ScoreStore(layout).record(first, {"model_id": "m", "score": 0.5})
    second = _closed(Layout(tmp_path), "f", "r", "1", frames=12)  # a restart: a fresh Layout, same id again
    third = _closed(Layout(tmp_path), "f", "r", "1", DAY1, frames=5)  # another day: still not reused
    assert (first.episode, second.episode, third.episode) == ("1", "1-2", "1-3")
    assert read_episode(layout.mcap_path(first)).trajectory == {"frames": 40}
    assert read_episode(layout.mcap_path(second)).trajectory == {"frames": 12}
    assert read_episode(layout.mcap_path(third)).trajectory == {"frames": 5}
    assert list(layout.iter_closed()) == [first, second, third]
    scores = ScoreStore(layout)
    assert scores.has(first, "m") and not scores.has(second, "m") and not scores.has(third, "m")


def test_an_open_journal_is_never_claimed_twice(tmp_path):
    layout = Layout(tmp_path)
    a = layout.claim("f", "r", "e", DAY0)
    b = layout.claim("f", "r", "e", DAY0)
    c = Layout(tmp_path).claim("f", "r", "e", DAY1)
    assert len({a.episode, b.episode, c.episode}) == 3
    assert all(layout.active_path(x).is_file() for x in (a, b, c))


def test_a_rejected_episode_keeps_its_id(tmp_path):
    layout = Layout(tmp_path)
    ref = layout.claim("f", "r", "e", DAY0)
    w = EpisodeWriter(layout, ref)
    record = w.reject("1 frame, fewer than 2", {"frames": "1"})
    assert record == layout.rejected_path(ref) and record.is_file() and not layout.active_path(ref).exists()
    assert layout.claim("f", "r", "e", DAY0).episode == "e-2"
    assert layout.find("f", "r", "e") == ref


def test_suffixed_ids_stay_valid_at_full_length(tmp_path):
    layout = Layout(tmp_path)
    long = "e" * 64
    refs = [layout.claim("f", "r", long, DAY0) for _ in range(12)]
    assert refs[0].episode == long
    assert refs[1].episode == "e" * 62 + "-2" and refs[11].episode == "e" * 61 + "-12"
    assert all(check_id(r.episode) and len(r.episode) <= 64 for r in refs)


def test_find_looks_on_every_day(tmp_path):
    layout = Layout(tmp_path)
    ref = _closed(layout, "f", "r", "e", DAY1)
    assert layout.find("f", "r", "e") == ref
    assert layout.find("f", "r", "nope") is None
    assert layout.find("f", "r\n", "e") is None


# ---------------------------------------------------------------- recovery sees only its own files (issue 10.1)

def test_iter_active_skips_hostile_entries_and_keeps_going(tmp_path):
    layout = Layout(tmp_path)
    good = layout.claim("f", "r", "e", DAY0)
    day = layout.active_path(good).parent
    (day / "x.mcap.active").mkdir()  # a directory where a leftover file is expected
    (day / "y.mcap.active").symlink_to("/etc/hostname")
    (day / "bad..id.mcap.active").write_bytes(b"")
    (day / "z.mcap.active.abc.tmp").write_bytes(b"")
    (tmp_path / "f" / "r.mcap.active" / "2026-03-01").mkdir(parents=True)  # a robot dir with a suffix name
    (tmp_path / "f" / "r.mcap.active" / "2026-03-01" / "e.mcap.active").write_bytes(b"")
    (tmp_path / "f" / "r2" / "2026-03-01" / "w.mcap.active").mkdir(parents=True)
    (tmp_path / "stray-file").write_bytes(b"")
    unreadable = tmp_path / "f" / "r3" / "2026-03-01"
    unreadable.mkdir(parents=True)
    (unreadable / "u.mcap.active").write_bytes(b"")
    os.chmod(unreadable, 0)
    try:
        found = list(layout.iter_active())
    finally:
        os.chmod(unreadable, 0o755)
    assert layout.active_path(good) in found
    assert all(p.is_file() and not p.is_symlink() and layout.parse(p) is not None for p in found)
    assert day / "x.mcap.active" not in found and day / "y.mcap.active" not in found


def test_iter_recovering_and_closed_only_list_regular_files(tmp_path):
    layout = Layout(tmp_path)
    ref = _closed(layout, "f", "r", "e")
    day = layout.mcap_path(ref).parent
    (day / "d.mcap").mkdir()
    (day / "s.mcap").symlink_to(layout.mcap_path(ref))
    (day / "q.mcap.active.recovering").write_bytes(b"")
    (day / "qd.mcap.active.recovering").mkdir()
    assert list(layout.iter_closed()) == [ref]
    assert list(layout.iter_recovering()) == [day / "q.mcap.active.recovering"]


# ---------------------------------------------------------------- score records (issue 11.3, 12.5, 12.9)

def test_score_store_is_idempotent_and_never_touches_the_mcap(tmp_path):
    layout = Layout(tmp_path)
    ref = _closed(layout, "f", "r", "e")
    mcap = layout.mcap_path(ref)
    before = mcap.read_bytes()
    store = ScoreStore(layout)
    assert not store.has(ref, "m") and store.get(ref) == {}
    failed = {"model_id": "m", "score": None, "error": "too short"}
    assert store.record(ref, failed) is True
    assert not store.has(ref, "m") and store.has(ref, "m", failed=True)  # a failed score is not "scored"
    assert store.record(ref, failed) is False
    ok = {"model_id": "m", "score": 0.25, "scored_at": 1.0}
    assert store.record(ref, ok) is True and store.has(ref, "m")
    assert store.record(ref, {**ok, "scored_at": 2.0}) is False  # a repeated score is the same score
    assert store.record(ref, {"model_id": "m2", "score": 0.5}) is True
    assert store.get(ref) == {"m": ok, "m2": {"model_id": "m2", "score": 0.5}}
    assert mcap.read_bytes() == before
    names = [p.name for p in tmp_path.rglob("*")]
    assert not [n for n in names if n.endswith((".lock", ".tmp"))]
    with pytest.raises(InvalidId):
        store.record(ref, {"model_id": "../x", "score": 1.0})
    with pytest.raises(ArchiveError):
        store.record(ref, {"score": 1.0})


# ---------------------------------------------------------------- one documented file mode (issue 12.9)

def _modes(root: Path) -> set[tuple[str, int]]:
    return {("d" if p.is_dir() else "f", stat.S_IMODE(p.stat().st_mode)) for p in root.rglob("*")}


def test_default_modes_are_0644_and_0755_whatever_the_umask(tmp_path):
    old = os.umask(0o077)
    try:
        layout = Layout(tmp_path / "a")
        ref = _closed(layout, "f", "r", "e")
        ScoreStore(layout).record(ref, {"model_id": "m", "score": 1.0})
        EpisodeWriter(layout, layout.claim("f", "r", "e", DAY0)).reject("too short")
        layout.claim("f", "r", "open", DAY0)
    finally:
        os.umask(old)
    assert _modes(tmp_path / "a") == {("f", 0o644), ("d", 0o755)}


def test_modes_are_configurable(tmp_path):
    layout = Layout(tmp_path / "a", file_mode=0o640, dir_mode=0o750)
    ref = _closed(layout, "f", "r", "e")
    ScoreStore(layout).record(ref, {"model_id": "m", "score": 1.0})
    assert _modes(tmp_path / "a") == {("f", 0o640), ("d", 0o750)}


def test_unwritable_root_is_one_clear_error(tmp_path):
    afile = tmp_path / "afile"
    afile.write_bytes(b"")
    with pytest.raises(ArchiveError, match=r"(?i)not a directory"):
        Layout(afile).ensure_writable()
    with pytest.raises(ArchiveError, match=r"(?i)not a directory"):
        Layout(afile).claim("f", "r", "e", DAY0)
