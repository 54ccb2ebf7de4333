"""Writing one episode's MCAP: raw samples while open (the `.active` journal), final file at close.

Crash safety: records are written unchunked and handed to the OS at least every `flush_interval`
seconds (0: after every sample), so a kill -9 loses at most that interval; whatever reached the file is
a readable prefix (`reader.read_episode` stops at a cut record). Every value is checked before a byte of
its record is written, so a bad value raises `ArchiveError` and never leaves half a record. A close has
two phases: `commit` (close metadata appended to the journal and handed to the OS, then the trajectory
JSON by temp file + fsync + rename: the commit point) and `finalize` (scene messages, trajectory
attachment, summary, fsync, `.active` renamed to `.mcap`), which may run later on another thread; a
kill between them leaves a committed journal that recovery finishes. The MCAP is final once and never
opened for writing again.
"""

from __future__ import annotations

import functools
import json
import os
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from mcap.well_known import MessageEncoding, SchemaEncoding

from socnav_stream.archive.layout import EpisodeRef, Layout
from socnav_stream.archive.mcapfile import MAX_CHANNELS, McapFile
from socnav_stream.errors import ArchiveError
from socnav_stream.wire.messages import STREAM_MODELS

PROFILE = "socnav"
LIBRARY = "socnav-stream"
TRAJECTORY_ATTACHMENT = "trajectory.json"
CLOSE_META = "socnav.close"
"""Metadata record of the close (reason, counts, closed_at, task, ...), appended to the journal at commit."""
REJECTED = "rejected"
"""Channel `/rejected`: payloads that failed validation, as the raw bytes received (no schema)."""
REJECTED_INFO = "rejected/info"
"""Channel `/rejected/info`: why each rejected payload was refused (JSON; same MCAP `sequence`)."""
RAW_ENCODING = "application/octet-stream"
REJECTED_BUDGET = 4 << 20
"""Default bytes of rejected payloads stored per episode; beyond it only the reason is stored."""
BUFFER_LIMIT = 256 << 10
"""Bytes buffered in memory before they are handed to the OS regardless of `flush_interval`."""
_U64 = 1 << 64
_REJECTED_INFO_SCHEMA = {
    "title": "socnav rejected sample",
    "type": "object",
    "properties": {
        "key": {"type": "string"}, "reason": {"type": "string"}, "field": {"type": "string"},
        "kind": {"type": "string"}, "size": {"type": "integer", "description": "payload size in bytes"},
        "stored": {"type": "boolean", "description": "false: over the episode's rejected-bytes budget"},
    },
}
ForeignMessage = tuple[str, str, str, bytes, str, int, bytes]
"""(topic, schema_name, schema_encoding, schema_data, message_encoding, log_ns, data): a message of a
channel the archive does not define itself, e.g. a Foxglove scene channel."""


@functools.cache
def _schema(stream: str) -> tuple[str, bytes]:
    """(schema name, JSON Schema bytes) of a wire stream; computed once (pydantic takes ~5 ms for it)."""
    model = STREAM_MODELS[stream]
    return f"socnav.{model.__name__}", json.dumps(model.model_json_schema()).encode()


def _check_ns(value: Any, name: str) -> int:
    if type(value) is not int:
        raise ArchiveError(f"{name} must be an integer number of nanoseconds, not {type(value).__name__}", name)
    if not 0 <= value < _U64:
        raise ArchiveError(f"{name} {value} is outside what MCAP can hold (0 to 2^64-1 ns, i.e. up to "
                           "about 1.8e10 s since the epoch)", name)
    return value


def _check_bytes(value: Any, name: str) -> bytes:
    if not isinstance(value, (bytes, bytearray, memoryview)):
        raise ArchiveError(f"{name} must be bytes, not {type(value).__name__}", name)
    return bytes(value)


def _check_str(value: Any, name: str) -> str:
    if not isinstance(value, str):
        raise ArchiveError(f"{name} must be a string, not {type(value).__name__}", name)
    try:
        value.encode()
    except UnicodeEncodeError:
        raise ArchiveError(f"{name} is not encodable as UTF-8", name) from None
    return value


def _check_meta(meta: Mapping[str, Any], name: str) -> dict[str, str]:
    return {_check_str(k, f"{name} key"): _check_str(v, f"{name}[{k!r}]") for k, v in meta.items()}


class _Sink:
    """The writer's output stream: an in-memory buffer handed to a file descriptor that can be closed
    (`suspend`) and reopened for append, so open episodes need not hold a descriptor each."""

    def __init__(self, path: Path, layout: Layout) -> None:
        self.path = path
        self.layout = layout
        self.buf = bytearray()  # filled by the McapFile, emptied by flush
        self.fd = -1
        self.checked = False

    def _open(self) -> int:
        if self.fd < 0:
            try:
                self.fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, self.layout.file_mode)
            except OSError as exc:
                raise ArchiveError(f"cannot open {self.path}: {exc.strerror or exc}") from None
            if not self.checked:  # first open: the claimed journal must be empty, never someone else's data
                if os.fstat(self.fd).st_size != 0:
                    os.close(self.fd)
                    self.fd = -1
                    raise ArchiveError(f"{self.path} already holds data; not overwritten")
                os.fchmod(self.fd, self.layout.file_mode)
                self.checked = True
            else:
                self.layout.fds.reopened += 1
        self.layout.fds.touch(self)
        return self.fd

    def _write_out(self, fd: int) -> None:
        view = memoryview(self.buf)
        try:
            while view:
                view = view[os.write(fd, view):]
        finally:
            del view
        self.buf.clear()

    def flush(self) -> None:
        if not self.buf and self.checked:
            return
        self._write_out(self._open())

    def fsync(self) -> None:
        self.flush()
        os.fsync(self._open())

    def suspend(self) -> None:
        """Hand buffered bytes to the OS and close the descriptor (reopened on the next flush)."""
        if self.fd >= 0:
            try:
                self._write_out(self.fd)
            finally:
                os.close(self.fd)
                self.fd = -1
                self.layout.fds.release(self)

    def close(self) -> None:
        self.suspend()

    def write_final(self) -> None:
        """Append what is buffered through a private descriptor (not the pool's: this may run on another
        thread than the open writers'), fsync, close."""
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
        try:
            self._write_out(fd)
            os.fsync(fd)
        finally:
            os.close(fd)


class EpisodeWriter:
    """The MCAP of one open episode, written to its `.active` journal and made final by `close`.

    layout: the archive; ref: the episode (from `layout.claim`); meta: extra `socnav.episode` metadata
    (strings); flush_interval: seconds between hand-offs to the OS (0: every sample); opened_at: wall
    clock of the opening (default: now); rejected_budget: bytes of rejected payloads stored (beyond it,
    only the reason). Not thread-safe: the writers of one Layout belong to one thread."""

    def __init__(self, layout: Layout, ref: EpisodeRef, meta: Mapping[str, str] | None = None, *,
                 flush_interval: float = 1.0, opened_at: float | None = None,
                 rejected_budget: int = REJECTED_BUDGET) -> None:
        self.layout = layout
        self.ref = ref
        self.flush_interval = flush_interval
        if opened_at is None and meta and "opened_at" in meta:
            try:
                opened_at = float(meta["opened_at"])
            except (TypeError, ValueError):
                opened_at = None
        self.opened_at = time.time() if opened_at is None else opened_at
        self.rejected_budget = rejected_budget
        self.path = layout.active_path(ref)
        self.samples = 0
        self.rejected = 0
        self.rejected_bytes = 0
        self.rejected_dropped = 0
        self.rejected_dropped_bytes = 0
        self.closed = False
        self.committed = False
        self.finalized = False
        self._attachment: bytes | None = None
        base = {"fleet": ref.fleet, "robot": ref.robot, "episode": ref.episode, "day": ref.day,
                "opened_at": repr(self.opened_at)}
        extra = _check_meta(meta or {}, "meta")
        layout.make_dirs(self.path.parent)
        self._sink = _Sink(self.path, layout)
        self._w = McapFile(self._sink.buf, PROFILE, LIBRARY)
        self._channels: dict[str, int] = {}
        self._foreign: dict[str, tuple[str, str, int]] = {}
        self._seq = 0
        self._w.add_metadata("socnav.episode", {**extra, **base})
        self._w.add_metadata("foxglove", {"deviceId": f"{ref.fleet}/{ref.robot}", "deviceName": ref.robot})
        self._last_flush = time.monotonic()
        self.flush()

    # ------------------------------------------------------------------ channels

    def _register(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                  message_encoding: str) -> int:
        """The one place schemas and channels are registered (schema id 0: no schema)."""
        sid = self._w.register_schema(schema_name, schema_encoding, schema_data) if schema_encoding else 0
        return self._w.register_channel(topic, message_encoding, sid)

    def _channel(self, stream: str) -> int:
        cid = self._channels.get(stream)
        if cid is None:
            if stream == REJECTED:
                cid = self._register(f"/{REJECTED}", "", "", b"", RAW_ENCODING)
            elif stream == REJECTED_INFO:
                cid = self._register(f"/{REJECTED_INFO}", "socnav.RejectedInfo", SchemaEncoding.JSONSchema,
                                     json.dumps(_REJECTED_INFO_SCHEMA).encode(), MessageEncoding.JSON)
            else:
                if stream not in STREAM_MODELS:
                    raise ArchiveError(f"unknown stream {stream!r}", "stream")
                name, schema = _schema(stream)
                cid = self._register(f"/{stream}", name, SchemaEncoding.JSONSchema, schema, MessageEncoding.JSON)
            self._channels[stream] = cid
        return cid

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) % (1 << 32)
        return self._seq

    # ------------------------------------------------------------------ writing

    def _live(self) -> None:
        if self.closed:
            raise ArchiveError(f"episode {self.ref.name} is already closed")

    def add(self, stream: str, payload: bytes, receive_ns: int, publish_ns: int | None = None) -> None:
        """Archive one valid sample as received.

        stream: one of wire.keys.STREAMS; payload: the bytes received; receive_ns: aggregator wall clock
        (MCAP log time); publish_ns: the sample's own time `t` in ns (default: receive_ns)."""
        if self.closed:
            self._live()
        # the hot path: every check inline, before a byte is written (the slow helpers only raise)
        if type(receive_ns) is not int or not 0 <= receive_ns < _U64:
            _check_ns(receive_ns, "receive_ns")
        if publish_ns is None:
            publish_ns = receive_ns
        elif type(publish_ns) is not int or not 0 <= publish_ns < _U64:
            _check_ns(publish_ns, "publish_ns")
        if type(payload) is not bytes:
            payload = _check_bytes(payload, "payload")
        cid = self._channels.get(stream) or self._channel(stream)
        self._seq = seq = (self._seq + 1) & 0xFFFFFFFF
        self._w.add_message(cid, receive_ns, payload, publish_ns, seq)
        self.samples += 1
        if self.flush_interval <= 0 or len(self._sink.buf) >= BUFFER_LIMIT or \
                time.monotonic() - self._last_flush >= self.flush_interval:
            self.flush()

    def add_rejected(self, key: str, raw_payload: bytes, reason: str, field: str, kind: str,
                     receive_ns: int) -> bool:
        """Archive a payload that failed validation: its raw bytes on `/rejected` (while the episode's
        budget lasts) and why on `/rejected/info`. Returns True if the bytes were stored.

        key: the key it arrived on; raw_payload: the bytes; reason, field, kind: as in the error record;
        receive_ns: aggregator wall clock."""
        self._live()
        log_ns = _check_ns(receive_ns, "receive_ns")
        data = _check_bytes(raw_payload, "raw_payload")
        info = {"key": _check_str(key, "key"), "reason": _check_str(reason, "reason"),
                "field": _check_str(field, "field"), "kind": _check_str(kind, "kind"), "size": len(data)}
        stored = self.rejected_bytes + len(data) <= self.rejected_budget
        info["stored"] = stored
        body = json.dumps(info).encode()
        seq = self._next_seq()
        if stored:
            self._w.add_message(self._channel(REJECTED), log_ns, data, log_ns, seq)
            self.rejected_bytes += len(data)
        else:
            self.rejected_dropped += 1
            self.rejected_dropped_bytes += len(data)
        self._w.add_message(self._channel(REJECTED_INFO), log_ns, body, log_ns, seq)
        self.rejected += 1
        self._after_write()
        return stored

    def copy(self, sample: Any) -> None:
        """Re-archive an `ArchivedSample` read back from a journal (resuming or recovering an episode):
        a stream sample as it was, a rejected one with its reason (still counted against the budget; one
        that was over budget before stays a reason only, with its original size)."""
        if sample.stream != REJECTED:
            self.add(sample.stream, sample.payload, sample.receive_ns, sample.publish_ns)
            return
        i = sample.info or {}
        if i.get("stored", True):
            self.add_rejected(str(i.get("key", "")), sample.payload, str(i.get("reason", "")),
                              str(i.get("field", "")), str(i.get("kind", "")), sample.receive_ns)
            return
        self._live()
        log_ns = _check_ns(sample.receive_ns, "receive_ns")
        size = i.get("size", 0)
        info = {"key": str(i.get("key", "")), "reason": str(i.get("reason", "")), "field": str(i.get("field", "")),
                "kind": str(i.get("kind", "")), "size": size if type(size) is int else 0, "stored": False}
        body = json.dumps(info).encode()
        self._w.add_message(self._channel(REJECTED_INFO), log_ns, body, log_ns, self._next_seq())
        self.rejected += 1
        self.rejected_dropped += 1
        self.rejected_dropped_bytes += info["size"]
        self._after_write()

    def add_foreign(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                    message_encoding: str, log_ns: int, data: bytes) -> None:
        """Archive a message of a channel defined by the caller (e.g. a Foxglove scene channel).

        topic: channel topic (not one of the archive's own); schema_*: its schema (encoding "" for none);
        message_encoding: e.g. "json"; log_ns: log and publish time; data: the message bytes."""
        self._live()
        self._write_foreign(self._check_foreign((topic, schema_name, schema_encoding, schema_data,
                                                 message_encoding, log_ns, data), {}))
        self._after_write()

    def _check_foreign(self, m: Any, pending: dict[str, tuple[str, str]]) -> ForeignMessage:
        """Check one foreign message completely (before any byte of it is written)."""
        if not isinstance(m, tuple) or len(m) != 7:
            raise ArchiveError("a foreign message is a 7-tuple (topic, schema_name, schema_encoding, "
                               "schema_data, message_encoding, log_ns, data)", "extra_messages")
        topic, schema_name, schema_encoding, schema_data, message_encoding, log_ns, data = m
        _check_str(topic, "topic"), _check_str(schema_name, "schema_name")
        _check_str(schema_encoding, "schema_encoding"), _check_str(message_encoding, "message_encoding")
        own = topic.lstrip("/")
        if own in STREAM_MODELS or own in (REJECTED, REJECTED_INFO):
            raise ArchiveError(f"topic {topic!r} belongs to the archive's own channels", "topic")
        known = self._foreign.get(topic)
        if known is None and len(self._foreign) + len(pending) >= MAX_CHANNELS - 16:
            raise ArchiveError(f"too many foreign channels (topic {topic!r})", "topic")
        kind = (schema_name, message_encoding)
        if (known is not None and known[:2] != kind) or pending.setdefault(topic, kind) != kind:
            raise ArchiveError(f"topic {topic!r} is already registered with another schema or encoding", "topic")
        return (topic, schema_name, schema_encoding, _check_bytes(schema_data, "schema_data"), message_encoding,
                _check_ns(log_ns, "log_ns"), _check_bytes(data, "data"))

    def _write_foreign(self, m: ForeignMessage) -> None:
        topic, schema_name, schema_encoding, schema_data, message_encoding, ns, body = m
        known = self._foreign.get(topic)
        if known is None:
            cid = self._register(topic, schema_name, schema_encoding, schema_data, message_encoding)
            self._foreign[topic] = known = (schema_name, message_encoding, cid)
        self._w.add_message(known[2], ns, body, ns, self._next_seq())

    def _after_write(self) -> None:
        if self.flush_interval <= 0 or len(self._sink.buf) >= BUFFER_LIMIT:
            self.flush()
        else:
            self.maybe_flush()

    def maybe_flush(self, now: float | None = None) -> None:
        """Flush if `flush_interval` has passed since the last flush (now: monotonic seconds)."""
        now = time.monotonic() if now is None else now
        if now - self._last_flush >= self.flush_interval:
            self.flush(now)

    def flush(self, now: float | None = None) -> None:
        """Hand everything written so far to the OS (not an fsync)."""
        self._sink.flush()
        self._last_flush = time.monotonic() if now is None else now

    def suspend(self) -> None:
        """Flush and close the file descriptor; the next write reopens the journal for append."""
        self._sink.suspend()

    @property
    def size(self) -> int:
        """Bytes written so far (buffered included)."""
        return self._w.pos

    # ------------------------------------------------------------------ ending

    def close(self, trajectory: bytes | dict[str, Any] | None, meta: Mapping[str, str],
              extra_messages: Iterable[ForeignMessage] = ()) -> tuple[Path, Path | None]:
        """Finish the episode in one go: `commit` then `finalize` (see both).

        trajectory: its JSON bytes (or a dict), None for an episode archived without one; meta: close
        metadata (strings); extra_messages: ForeignMessage tuples. Returns (mcap path, json path or None)."""
        self._live()
        messages = list(extra_messages)
        pending: dict[str, tuple[str, str]] = {}
        for m in messages:  # every check before a byte is written
            self._check_foreign(m, pending)
        json_path = self.commit(trajectory, meta)
        return self.finalize(messages), json_path

    def commit(self, trajectory: bytes | dict[str, Any] | None, meta: Mapping[str, str], *,
               write_json: bool = True) -> Path | None:
        """Phase A of a close, the commit point: the `socnav.close` metadata is appended to the journal and
        handed to the OS, the descriptor is released, then the trajectory JSON is written (temp file, fsync,
        rename). From then on the episode is closed (`Layout.committed`), though its MCAP is still the
        `.active` journal until `finalize`; a kill before `finalize` leaves a journal that recovery finishes.

        trajectory: its JSON bytes (or a dict), None for an episode archived without one (then nothing
        marks the commit: recovery would resume the journal); meta: close metadata (strings); write_json:
        False when the JSON already exists (recovery finishing a committed close: its bytes stay as they
        are and become the attachment). Returns the JSON path (None without a trajectory)."""
        self._live()
        data = None if trajectory is None else (
            trajectory if isinstance(trajectory, bytes) else json.dumps(trajectory, allow_nan=False).encode())
        close_meta = _check_meta(meta, "meta")
        close_meta.setdefault("rejected_bytes", str(self.rejected_bytes))
        close_meta.setdefault("rejected_bytes_dropped", str(self.rejected_dropped_bytes))
        self.closed = True  # from here on, a failure leaves the journal for recovery, never a second summary
        try:
            self._w.add_metadata(CLOSE_META, close_meta)
            self._sink.flush()  # before the JSON exists (a kill -9 keeps what the OS holds)
        finally:
            try:
                self._sink.close()  # out of the descriptor pool: `finalize` may run on another thread
            except OSError:
                pass
        self._attachment = data
        json_path = None
        if data is not None:
            json_path = self.layout.trajectory_path(self.ref)
            if write_json:
                self.layout.write_atomic(json_path, data)
        self.committed = True
        return json_path

    def finalize(self, extra_messages: Iterable[ForeignMessage] = ()) -> Path:
        """Phase B of a close (after `commit`; may run on another thread, the writer's own thread no longer
        touches it): `extra_messages`, the trajectory attachment, the summary, fsync, then `.active` →
        `.mcap`. The MCAP is final and never opened for writing again. Returns its path.

        extra_messages: ForeignMessage tuples (e.g. the Foxglove scene channels); one that fails its checks
        raises ArchiveError before any of them is written (the committed journal stays for recovery)."""
        if not self.committed or self.finalized:
            raise ArchiveError(f"episode {self.ref.name}: finalize needs a commit first, and runs once")
        self.finalized = True
        pending: dict[str, tuple[str, str]] = {}
        checked = [self._check_foreign(m, pending) for m in extra_messages]
        for m in checked:
            self._write_foreign(m)
        if self._attachment is not None:
            now = time.time_ns()
            self._w.add_attachment(now, now, TRAJECTORY_ATTACHMENT, "application/json", self._attachment)
        self._w.finish()
        self._sink.write_final()
        final = self.layout.mcap_path(self.ref)
        os.replace(self.path, final)
        return final

    def reject(self, why: str, meta: Mapping[str, str] | None = None) -> Path:
        """End an episode that is not archived (e.g. fewer than 2 frames): the journal is removed and a
        small record stays at `layout.rejected_path(ref)` (so the id is never reused). Returns its path.

        why: one line saying why; meta: extra strings for the record."""
        self._live()
        record = {**_check_meta(meta or {}, "meta"), "fleet": self.ref.fleet, "robot": self.ref.robot,
                  "episode": self.ref.episode, "day": self.ref.day, "why": _check_str(why, "why"),
                  "opened_at": self.opened_at, "rejected_at": time.time(), "samples": self.samples,
                  "rejected_samples": self.rejected}
        path = self.layout.rejected_path(self.ref)
        self.layout.write_atomic(path, json.dumps(record, sort_keys=True).encode())
        self.discard()
        return path

    def discard(self) -> None:
        """Drop the episode and its journal (e.g. it never held a robot sample and its id is replaced)."""
        self.abandon()
        try:
            os.unlink(self.path)
        except OSError:
            pass

    def abandon(self) -> None:
        """Stop writing (process shutdown): what was written is flushed and the `.active` journal stays
        for recovery on the next start."""
        if self.closed:
            return
        self.closed = True
        try:
            self._sink.close()
        except (OSError, ArchiveError):
            pass
