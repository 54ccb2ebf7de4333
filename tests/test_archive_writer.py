"""The episode writer and reader: final MCAPs, crash-safe journals, values MCAP cannot hold refused before
any byte is written, rejected payloads as raw bytes within a budget, bounded file descriptors (issue 10)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
import time

import pytest
from mcap.reader import make_reader

from socnav_stream.aggregator.assembly import EpisodeBuilder, Rules
from socnav_stream.archive import (
    ArchiveError,
    EpisodeWriter,
    Layout,
    read_episode,
    trajectory_from_mcap,
)
from socnav_stream.archive.writer import BUFFER_LIMIT

T0 = 1_700_000_000.0


def robot(t: float) -> bytes:
    return json.dumps({"v": 1, "t": t, "x": t, "y": 0.0, "angle": 0.0}).encode()


def task(t: float) -> bytes:
    return json.dumps({"v": 1, "t": t, "x": 5.0, "y": 0.0, "angle": 0.0, "context": "a museum"}).encode()


def open_writer(tmp_path, episode: str = "e", **kw) -> tuple[Layout, EpisodeWriter]:
    layout = Layout(tmp_path / "archive", **{k: kw.pop(k) for k in list(kw) if k == "max_open_files"})
    ref = layout.claim("f", "r", episode, T0)
    return layout, EpisodeWriter(layout, ref, meta={"aggregator": "test"}, opened_at=T0, **kw)


def test_closed_episode_reads_back_with_the_stock_reader(tmp_path):
    layout, w = open_writer(tmp_path)
    w.add("task", task(T0), int(T0 * 1e9), int(T0 * 1e9))
    for i in range(5):
        w.add("robot", robot(T0 + i), int((T0 + i) * 1e9) + 5, int((T0 + i) * 1e9))
    scene = ("/scene", "foxglove.SceneUpdate", "jsonschema", b'{"type": "object"}', "json", int(T0 * 1e9),
             b'{"entities": []}')
    mcap, js = w.close(b'{"sequence": []}', {"reason": "end"}, extra_messages=[scene])
    assert mcap == layout.mcap_path(w.ref) and js == layout.trajectory_path(w.ref)
    assert not layout.active_path(w.ref).exists() and js.read_bytes() == b'{"sequence": []}'
    read = read_episode(mcap)
    assert not read.truncated and read.trajectory == {"sequence": []}
    assert [s.stream for s in read.samples] == ["task"] + ["robot"] * 5
    assert read.samples[1].payload == robot(T0) and read.samples[1].publish_ns == int(T0 * 1e9)
    assert read.foreign == [("scene", int(T0 * 1e9), b'{"entities": []}')]
    assert read.episode["episode"] == "e" and read.episode["aggregator"] == "test"
    assert read.meta["socnav.close"]["reason"] == "end" and read.meta["foxglove"]["deviceId"] == "f/r"
    with open(mcap, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 7
        assert {c.topic for c in summary.channels.values()} == {"/task", "/robot", "/scene"}
        assert [a.name for a in reader.iter_attachments()] == ["trajectory.json"]
    with pytest.raises(ArchiveError, match="already closed"):
        w.add("robot", robot(T0), 1, 1)


# ---------------------------------------------------------------- timestamps MCAP cannot hold (issue 10.2)

@pytest.mark.parametrize("t", [1.85e10, 2e10, 5e11, 1e12])
def test_sample_time_beyond_mcap_range_is_refused_whole_and_the_file_reads_back(tmp_path, t):
    layout, w = open_writer(tmp_path, flush_interval=0)
    w.add("robot", robot(T0), int(T0 * 1e9), int(T0 * 1e9))
    size = w.size
    with pytest.raises(ArchiveError) as err:
        w.add("robot", robot(t), int(T0 * 1e9), int(t * 1e9))
    assert err.value.field == "publish_ns" and "2^64" in str(err.value)
    assert w.size == size and layout.active_path(w.ref).stat().st_size == size  # not a byte of it written
    w.add("robot", robot(T0 + 1), int((T0 + 1) * 1e9), int((T0 + 1) * 1e9))
    mcap, _ = w.close(b"{}", {"reason": "end"})
    read = read_episode(mcap)
    assert not read.truncated, read.error
    assert [s.payload for s in read.samples] == [robot(T0), robot(T0 + 1)]


@pytest.mark.parametrize(("args", "field"), [
    (("robot", b"{}", -1, 0), "receive_ns"), (("robot", b"{}", 1 << 64, 0), "receive_ns"),
    (("robot", b"{}", 1.5, 0), "receive_ns"), (("robot", b"{}", True, 0), "receive_ns"),
    (("robot", b"{}", 1, -5), "publish_ns"), (("robot", "text", 1, 1), "payload"), (("nope", b"{}", 1, 1), "stream"),
])
def test_bad_values_raise_a_clear_error_naming_the_field(tmp_path, args, field):
    _, w = open_writer(tmp_path)
    size = w.size
    with pytest.raises(ArchiveError) as err:
        w.add(*args)
    assert err.value.field == field and w.size == size


def test_bad_metadata_and_foreign_messages_write_nothing(tmp_path):
    _, w = open_writer(tmp_path)
    size = w.size
    with pytest.raises(ArchiveError):
        w.add_foreign("/robot", "x", "", b"", "json", 1, b"{}")  # the archive's own channel
    with pytest.raises(ArchiveError):
        w.add_foreign("/s", "x", "", b"", "json", -1, b"{}")
    good = ("/s", "x", "", b"", "json", 1, b"{}")
    with pytest.raises(ArchiveError):
        w.close(b"{}", {"reason": 5}, extra_messages=[good])  # type: ignore[dict-item]
    with pytest.raises(ArchiveError):
        w.close(b"{}", {"reason": "end"}, extra_messages=[good, ("/s", "other", "", b"", "json", 1, b"{}")])
    assert w.size == size
    mcap, _ = w.close(b"{}", {"reason": "end"}, extra_messages=[good])
    read = read_episode(mcap)
    assert not read.truncated and read.foreign == [("s", 1, b"{}")]


# ---------------------------------------------------------------- rejected payloads (issue 10.6)

def test_rejected_payload_is_stored_as_raw_bytes_with_small_overhead(tmp_path):
    _, w = open_writer(tmp_path, flush_interval=0)
    w.add_rejected("socnav/f/r/robot", b"\x00", "not JSON", "", "invalid", int(T0 * 1e9))  # channels registered
    before = w.size
    payload = b"\xff" * 100_000
    assert w.add_rejected("socnav/f/r/robot", payload, "not JSON (invalid utf-8)", "", "invalid", int(T0 * 1e9))
    assert w.size - before <= len(payload) + 256  # raw bytes, not escaped text
    mcap, _ = w.close(b"{}", {"reason": "end"})
    rejected = [s for s in read_episode(mcap).samples if s.stream == "rejected"]
    assert rejected[1].payload == payload
    assert rejected[1].info == {"key": "socnav/f/r/robot", "reason": "not JSON (invalid utf-8)", "field": "",
                                "kind": "invalid", "size": len(payload), "stored": True}
    with open(mcap, "rb") as fh:
        channels = {c.topic: c for c in make_reader(fh).get_summary().channels.values()}  # type: ignore[union-attr]
    assert channels["/rejected"].message_encoding == "application/octet-stream"
    assert channels["/rejected"].schema_id == 0


def test_rejected_bytes_beyond_the_budget_keep_only_the_reason(tmp_path):
    _, w = open_writer(tmp_path, rejected_budget=2500)
    stored = [w.add_rejected("k", b"\xff" * 1000, "bad", "", "invalid", 1) for _ in range(4)]
    assert stored == [True, True, False, False]
    assert (w.rejected, w.rejected_bytes, w.rejected_dropped, w.rejected_dropped_bytes) == (4, 2000, 2, 2000)
    mcap, _ = w.close(b"{}", {"reason": "end"})
    read = read_episode(mcap)
    rej = [s for s in read.samples if s.stream == "rejected"]
    assert [len(s.payload) for s in rej] == [1000, 1000, 0, 0]
    assert [s.info["stored"] for s in rej if s.info] == [True, True, False, False]
    assert read.meta["socnav.close"]["rejected_bytes"] == "2000"
    assert read.meta["socnav.close"]["rejected_bytes_dropped"] == "2000"
    layout = Layout(tmp_path / "archive")
    again = EpisodeWriter(layout, layout.claim("f", "r", "e", T0), rejected_budget=2500)
    for s in read.samples:  # what resuming a journal does: same bytes, same budget, same reasons
        again.copy(s)
    copy = read_episode(again.close(b"{}", {"reason": "end"})[0])
    assert [(s.payload, s.info) for s in copy.samples] == [(s.payload, s.info) for s in read.samples]
    assert copy.meta["socnav.close"]["rejected_bytes_dropped"] == "2000"


# ---------------------------------------------------------------- crash safety

def test_journal_is_a_readable_prefix_at_every_cut(tmp_path):
    layout, w = open_writer(tmp_path, flush_interval=0)
    for i in range(10):
        w.add("robot", robot(T0 + i), int((T0 + i) * 1e9), int((T0 + i) * 1e9))
    w.add_rejected("k", b"\xff" * 50, "bad", "", "invalid", 1)
    data = layout.active_path(w.ref).read_bytes()  # what a kill -9 leaves: no summary, no footer
    full = read_episode(layout.active_path(w.ref))
    assert len(full.samples) == 11 and full.trajectory is None
    counts = []
    for cut in range(0, len(data), 7):
        p = tmp_path / f"cut{cut}.mcap.active"
        p.write_bytes(data[:cut])
        read = read_episode(p)
        assert all(s.payload == robot(T0 + i) for i, s in enumerate(read.samples) if s.stream == "robot")
        counts.append(len(read.samples))
    assert counts == sorted(counts) and counts[-1] >= 10
    w.abandon()
    assert layout.active_path(w.ref).is_file() and layout.active_path(w.ref).read_bytes() == data


def test_bounded_flush_hands_data_to_the_os(tmp_path):
    layout, w = open_writer(tmp_path, flush_interval=3600)
    size = layout.active_path(w.ref).stat().st_size
    w.add("robot", robot(T0), 1, 1)
    assert layout.active_path(w.ref).stat().st_size == size  # buffered until the interval passes
    w.maybe_flush(time.monotonic() + 3601)
    assert layout.active_path(w.ref).stat().st_size == w.size
    for i in range(BUFFER_LIMIT // len(robot(T0)) + 10):
        w.add("robot", robot(T0 + i), 1, 1)
    assert layout.active_path(w.ref).stat().st_size > size + BUFFER_LIMIT // 2  # memory bound: flushed anyway


def test_discard_and_abandon(tmp_path):
    layout, w = open_writer(tmp_path)
    w.add("robot", robot(T0), 1, 1)
    w.discard()
    assert not layout.active_path(w.ref).exists()
    w2 = EpisodeWriter(layout, layout.claim("f", "r", "e", T0))
    w2.add("robot", robot(T0), 1, 1)
    w2.abandon()
    assert len(read_episode(layout.active_path(w2.ref)).samples) == 1


def test_a_journal_with_data_is_never_overwritten(tmp_path):
    layout, w = open_writer(tmp_path, flush_interval=0)
    w.add("robot", robot(T0), 1, 1)
    w.abandon()
    before = layout.active_path(w.ref).read_bytes()
    with pytest.raises(ArchiveError, match="already holds data"):
        EpisodeWriter(layout, w.ref)
    assert layout.active_path(w.ref).read_bytes() == before


def test_episode_without_trajectory(tmp_path):
    layout, w = open_writer(tmp_path)
    w.add("robot", robot(T0), 1, 1)
    mcap, js = w.close(None, {"reason": "end"})
    assert js is None and not layout.trajectory_path(w.ref).exists() and read_episode(mcap).trajectory is None


# ---------------------------------------------------------------- trajectories out of MCAPs

def test_trajectory_from_attachment_or_rebuilt_from_raw_channels(tmp_path):
    layout, w = open_writer(tmp_path, flush_interval=0)
    w.add("task", task(T0), 1, int(T0 * 1e9))
    for i in range(4):
        w.add("robot", robot(T0 + 0.1 * i), 2 + i, int((T0 + 0.1 * i) * 1e9))
    w.abandon()
    journal = layout.active_path(w.ref)
    with pytest.raises(ArchiveError, match="no trajectory attachment"):
        trajectory_from_mcap(journal)
    rebuilt = trajectory_from_mcap(journal, lambda f, r, e: EpisodeBuilder(f, r, e, Rules()))
    assert len(rebuilt["sequence"]) == 4 and rebuilt["context_description"] == "a museum"
    shutil.copy(journal, tmp_path / "copy.mcap.active")
    w2 = EpisodeWriter(layout, layout.claim("f", "r", "e", T0))
    mcap, _ = w2.close(json.dumps(rebuilt).encode(), {"reason": "end"})
    assert trajectory_from_mcap(mcap) == rebuilt


# ---------------------------------------------------------------- file descriptors (issue 10.11)

def test_writers_share_a_bounded_number_of_descriptors(tmp_path):
    layout = Layout(tmp_path / "a", max_open_files=4)
    writers = [EpisodeWriter(layout, layout.claim("f", f"r{i}", "e", T0), flush_interval=0) for i in range(20)]
    for round_ in range(3):
        for i, w in enumerate(writers):
            w.add("robot", robot(T0 + round_ + i / 100), 1, 1)
            assert len(layout.fds) <= 4
    writers[0].suspend()
    for w in writers:
        mcap, _ = w.close(b"{}", {"reason": "end"})
        read = read_episode(mcap)
        assert not read.truncated and len(read.samples) == 3
    assert len(layout.fds) == 0 and layout.fds.reopened > 0


def test_ten_thousand_open_episodes_under_ulimit_1024(tmp_path):
    script = textwrap.dedent("""
        import resource, sys, time
        from socnav_stream.archive import EpisodeWriter, Layout, read_episode
        resource.setrlimit(resource.RLIMIT_NOFILE, (1024, 1024))
        layout = Layout(sys.argv[1])
        sample = b'{"v":1,"t":1.0,"x":0.0,"y":0.0,"angle":0.0}'
        writers = [EpisodeWriter(layout, layout.claim("f", f"r{i % 100}", f"e{i}", 1.7e9), flush_interval=0)
                   for i in range(10000)]
        for w in writers:
            w.add("robot", sample, 1, 1)
        for w in writers:
            w.add("robot", sample, 2, 2)
        for w in writers[:200]:  # closing works under the limit too (each close fsyncs: only a few here)
            w.close(b"{}", {"reason": "end"})
        for w in writers[200:]:
            w.abandon()
        assert len(list(layout.iter_closed())) == 200
        journals = list(layout.iter_active())
        assert len(journals) == 9800, len(journals)
        assert all(len(read_episode(p).samples) == 2 for p in journals[::97])
        print("ok", len(journals) + 200, layout.fds.reopened)
    """)
    proc = subprocess.run([sys.executable, "-c", script, str(tmp_path / "a")], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.startswith("ok 10000")
