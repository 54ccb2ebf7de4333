"""The episode archive format: an MCAP file of every raw sample as received, plus the SocNav trajectory JSON.

Crash safety: while an episode is open its MCAP is written unchunked to `<episode>.mcap.active`, so each
record goes straight to the file object, which is flushed to the OS at least every `flush_interval`
seconds (0: after every sample). A kill -9 therefore loses at most the last interval. On close the
trajectory is attached, close metadata is added, the summary is written, the file is fsynced and
renamed to `<episode>.mcap`; the trajectory JSON is written beside it (temp file + rename).

Channels: one per stream (`/robot`, `/humans`, ...) with the JSON Schema of its wire message, plus
`/rejected` for samples that failed validation (kept, so nothing received is lost). Log time is the
aggregator's receive time; publish time is the producer's timestamp.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import json
import os
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from socnav_stream.wire.keys import STREAMS, check_id
from socnav_stream.wire.messages import STREAM_MODELS

ACTIVE_SUFFIX = ".mcap.active"
PROFILE = "socnav"
TRAJECTORY_ATTACHMENT = "trajectory.json"
REJECTED = "rejected"
_REJECTED_SCHEMA = {
    "title": "socnav rejected sample",
    "type": "object",
    "properties": {"key": {"type": "string"}, "reason": {"type": "string"}, "field": {"type": "string"},
                   "kind": {"type": "string"}, "raw": {"type": "string", "description": "payload as received "
                                                                                         "(latin-1 decoded)"}},
}


def episode_dir(root: Path, fleet: str, robot: str, opened_at: float) -> Path:
    day = _dt.datetime.fromtimestamp(opened_at, tz=_dt.UTC).strftime("%Y-%m-%d")
    return root / check_id(fleet, "fleet") / check_id(robot, "robot") / day


@dataclass
class ArchivedSample:
    stream: str
    payload: bytes
    receive_ns: int
    publish_ns: int


class EpisodeArchive:
    """Writer for one open episode."""

    def __init__(self, root: str | os.PathLike[str], fleet: str, robot: str, episode: str, *,
                 opened_at: float | None = None, meta: dict[str, str] | None = None,
                 flush_interval: float = 1.0) -> None:
        self.opened_at = opened_at if opened_at is not None else time.time()
        self.dir = episode_dir(Path(root), fleet, robot, self.opened_at)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.episode = check_id(episode, "episode")
        self.active = self.dir / f"{self.episode}{ACTIVE_SUFFIX}"
        self.final = self.dir / f"{self.episode}.mcap"
        self.json_path = self.dir / f"{self.episode}.json"
        self.flush_interval = flush_interval
        self._fh = open(self.active, "wb")
        self._w = Writer(self._fh, use_chunking=False, compression=CompressionType.NONE)
        self._w.start(profile=PROFILE, library="socnav-stream")
        self._channels: dict[str, int] = {}
        self._last_flush = time.monotonic()
        self.samples = 0
        base = {"fleet": fleet, "robot": robot, "episode": self.episode, "opened_at": repr(self.opened_at)}
        self._w.add_metadata("socnav.episode", {**base, **(meta or {})})
        self._w.add_metadata("foxglove", {"deviceId": f"{fleet}/{robot}", "deviceName": robot})
        self.flush()

    def _channel(self, stream: str) -> int:
        cid = self._channels.get(stream)
        if cid is None:
            if stream == REJECTED:
                schema, name = _REJECTED_SCHEMA, "socnav.Rejected"
            else:
                model = STREAM_MODELS[stream]
                schema, name = model.model_json_schema(), f"socnav.{model.__name__}"
            sid = self._w.register_schema(name, SchemaEncoding.JSONSchema, json.dumps(schema).encode())
            cid = self._w.register_channel(f"/{stream}", MessageEncoding.JSON, sid)
            self._channels[stream] = cid
        return cid

    def add(self, stream: str, payload: bytes, receive_ns: int, publish_ns: int | None = None) -> None:
        self._w.add_message(self._channel(stream), receive_ns, payload, publish_ns if publish_ns is not None
                            else receive_ns, self.samples)
        self.samples += 1
        self.maybe_flush()

    def add_rejected(self, key: str, payload: bytes, reason: str, fld: str, kind: str, receive_ns: int) -> None:
        body = {"key": key, "reason": reason, "field": fld, "kind": kind, "raw": payload.decode("latin-1")}
        self.add(REJECTED, json.dumps(body).encode(), receive_ns)

    def maybe_flush(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        if now - self._last_flush >= self.flush_interval:
            self.flush(now)

    def flush(self, now: float | None = None) -> None:
        self._fh.flush()
        self._last_flush = time.monotonic() if now is None else now

    def close(self, trajectory: dict[str, Any] | bytes, meta: dict[str, str]) -> tuple[Path, Path]:
        """Attach the trajectory (a dict, or its JSON bytes), finish, fsync, rename; write the JSON.
        Returns (mcap, json) paths."""
        data = trajectory if isinstance(trajectory, bytes) else json.dumps(trajectory, allow_nan=False).encode()
        now = time.time_ns()
        self._w.add_attachment(now, now, TRAJECTORY_ATTACHMENT, "application/json", data)
        self._w.add_metadata("socnav.close", meta)
        self._w.finish()
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        write_atomic(self.json_path, data)
        os.replace(self.active, self.final)
        return self.final, self.json_path

    def discard(self) -> None:
        """Drop an episode that never held a robot sample (its id is being replaced)."""
        self.abandon()
        with contextlib.suppress(OSError):
            self.active.unlink()

    def abandon(self) -> None:
        """Stop writing (process shutdown): the .active file stays for recovery on the next start."""
        try:
            self._fh.flush()
            self._fh.close()
        except OSError:
            pass


def write_atomic(path: Path, data: bytes) -> None:
    """Write-then-rename with a unique temp name, so concurrent writers (worker and aggregator recording
    the same score) never move each other's temp file."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


@dataclass
class ReadEpisode:
    """What an MCAP episode file (complete or truncated) holds."""

    path: Path
    meta: dict[str, dict[str, str]] = field(default_factory=dict)
    samples: list[ArchivedSample] = field(default_factory=list)
    trajectory: dict[str, Any] | None = None
    truncated: bool = False
    error: str = ""


def read_episode(path: str | os.PathLike[str]) -> ReadEpisode:
    """Read records in file order; a truncated or corrupt tail ends the read and sets `truncated`."""
    out = ReadEpisode(Path(path))
    channels: dict[int, str] = {}
    with open(path, "rb") as fh:
        try:
            for record in StreamReader(fh, skip_magic=False, emit_chunks=False).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic.lstrip("/")
                elif isinstance(record, Message):
                    out.samples.append(ArchivedSample(channels.get(record.channel_id, "?"), bytes(record.data),
                                                      record.log_time, record.publish_time))
                elif isinstance(record, Metadata):
                    out.meta[record.name] = dict(record.metadata)
                elif isinstance(record, Attachment) and record.name == TRAJECTORY_ATTACHMENT:
                    out.trajectory = json.loads(record.data)
                elif isinstance(record, Schema):
                    pass
        except (McapError, EOFError, ValueError, OSError, KeyError, IndexError, AssertionError) as exc:
            out.truncated, out.error = True, f"{type(exc).__name__}: {exc}"
        except Exception as exc:  # struct.error and friends from a cut record
            out.truncated, out.error = True, f"{type(exc).__name__}: {exc}"
    return out


def iter_active(root: str | os.PathLike[str]) -> Iterator[Path]:
    yield from sorted(Path(root).rglob(f"*{ACTIVE_SUFFIX}"))


def iter_episodes(root: str | os.PathLike[str]) -> Iterator[Path]:
    """Closed episodes' trajectory JSON files under the archive root."""
    for p in sorted(Path(root).rglob("*.json")):
        if p.name.endswith((".score.json",)) or ".score." in p.name or p.name.endswith(".tmp"):
            continue
        if p.with_suffix(".mcap").exists():
            yield p


def score_path(json_path: Path, model_id: str) -> Path:
    return json_path.with_name(f"{json_path.stem}.score.{model_id}.json")


def record_score(json_path: Path, result: dict[str, Any], *, mcap: bool = True) -> bool:
    """Record a score beside the episode (idempotent per model) and, with `mcap`, as MCAP metadata.
    True if the record was new. The MCAP part rewrites the file (tens of ms): callers on a hot path
    write the sidecar here and hand `score_into_mcap` to a background thread."""
    target = score_path(json_path, str(result["model_id"]))
    data = json.dumps(result, sort_keys=True).encode()
    if target.exists() and target.read_bytes() == data:
        return False
    write_atomic(target, data)
    if mcap:
        score_into_mcap(json_path, result)
    return True


def score_into_mcap(json_path: Path, result: dict[str, Any]) -> None:
    """Add (or replace) the `socnav.score.<model id>` metadata record of the episode's MCAP."""
    mcap_path = json_path.with_suffix(".mcap")
    if mcap_path.exists():
        with open(mcap_path.with_name(mcap_path.name + ".lock"), "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # one rewrite at a time, so no score metadata is lost
            _rewrite_with_metadata(mcap_path, f"socnav.score.{result['model_id']}",
                                   {k: json.dumps(v) if not isinstance(v, str) else v for k, v in result.items()})


def _rewrite_with_metadata(path: Path, name: str, meta: dict[str, str]) -> None:
    """Copy an MCAP record by record into a new file with one more (or a replaced) metadata record."""
    src = read_episode(path)
    if src.truncated:
        return
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    with os.fdopen(fd, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start(profile=PROFILE, library="socnav-stream")
        ids: dict[str, int] = {}
        for s in src.samples:
            if s.stream not in ids:
                if s.stream == REJECTED:
                    schema, sname = _REJECTED_SCHEMA, "socnav.Rejected"
                elif s.stream in STREAMS:
                    model = STREAM_MODELS[s.stream]
                    schema, sname = model.model_json_schema(), f"socnav.{model.__name__}"
                else:
                    schema, sname = {}, "unknown"
                sid = w.register_schema(sname, SchemaEncoding.JSONSchema, json.dumps(schema).encode())
                ids[s.stream] = w.register_channel(f"/{s.stream}", MessageEncoding.JSON, sid)
            w.add_message(ids[s.stream], s.receive_ns, s.payload, s.publish_ns)
        for mname, mdata in src.meta.items():
            if mname != name:
                w.add_metadata(mname, mdata)
        w.add_metadata(name, meta)
        if src.trajectory is not None:
            now = time.time_ns()
            w.add_attachment(now, now, TRAJECTORY_ATTACHMENT, "application/json", json.dumps(src.trajectory).encode())
        w.finish()
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
