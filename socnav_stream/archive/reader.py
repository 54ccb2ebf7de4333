"""Reading episodes back: samples, metadata and the trajectory of a complete or truncated MCAP.

`read_episode` reads records in file order and stops at the first cut or corrupt record (`truncated`),
so a journal left by a crash gives everything that reached the disk. `trajectory_from_mcap` returns the
trajectory attachment, or rebuilds the trajectory from the raw channels with a caller-supplied builder
(the aggregator's `EpisodeBuilder`) when the attachment is missing.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from mcap.records import Attachment, Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from pydantic import BaseModel

from socnav_stream.archive.writer import REJECTED, REJECTED_INFO, TRAJECTORY_ATTACHMENT
from socnav_stream.errors import ArchiveError
from socnav_stream.wire.codec import Rejection, decode
from socnav_stream.wire.messages import STREAM_MODELS


@dataclass
class ArchivedSample:
    """One archived message: stream (channel topic without "/"), payload bytes as received, receive
    and publish times in ns; `info` for a rejected payload: key, reason, field, kind, size, stored."""

    stream: str
    payload: bytes
    receive_ns: int
    publish_ns: int
    info: dict[str, Any] | None = None


@dataclass
class ReadEpisode:
    """What an MCAP episode file (complete or truncated) holds.

    meta: metadata records by name; samples: messages in file order (rejected payloads merged with their
    `/rejected/info` record; a rejected payload over budget has empty bytes and info["stored"] False);
    foreign: messages of other channels (topic, log ns, bytes); trajectory: the attachment, if any."""

    path: Path
    meta: dict[str, dict[str, str]] = field(default_factory=dict)
    samples: list[ArchivedSample] = field(default_factory=list)
    trajectory: dict[str, Any] | None = None
    truncated: bool = False
    error: str = ""
    foreign: list[tuple[str, int, bytes]] = field(default_factory=list)

    @property
    def episode(self) -> dict[str, str]:
        """The `socnav.episode` metadata (fleet, robot, episode, day, opened_at, ...) or {}."""
        return self.meta.get("socnav.episode", {})


def read_episode(path: str | os.PathLike[str]) -> ReadEpisode:
    """Read an episode MCAP (final or `.active`); a truncated or corrupt tail ends the read and sets
    `truncated` and `error`. path: the file. Raises ArchiveError only if it cannot be opened."""
    out = ReadEpisode(Path(path))
    channels: dict[int, str] = {}
    raw: dict[int, ArchivedSample] = {}  # rejected payloads by sequence, waiting for their info record
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise ArchiveError(f"cannot read {path}: {exc.strerror or exc}") from None
    with fh:
        try:
            for record in StreamReader(fh, skip_magic=False, emit_chunks=False).records:
                if isinstance(record, Message):
                    topic = channels.get(record.channel_id, "?")
                    if topic == REJECTED_INFO:
                        info = json.loads(record.data)
                        sample = raw.pop(record.sequence, None)
                        if sample is None:
                            sample = ArchivedSample(REJECTED, b"", record.log_time, record.publish_time)
                        sample.info = info
                        out.samples.append(sample)
                    elif topic == REJECTED:
                        raw[record.sequence] = ArchivedSample(REJECTED, bytes(record.data), record.log_time,
                                                              record.publish_time)
                    elif topic in STREAM_MODELS:
                        out.samples.append(ArchivedSample(topic, bytes(record.data), record.log_time,
                                                          record.publish_time))
                    else:
                        out.foreign.append((topic, record.log_time, bytes(record.data)))
                elif isinstance(record, Channel):
                    channels[record.id] = record.topic.lstrip("/")
                    if record.topic == f"/{REJECTED}" and record.message_encoding == "json":
                        channels[record.id] = "rejected/legacy"
                elif isinstance(record, Metadata):
                    out.meta[record.name] = dict(record.metadata)
                elif isinstance(record, Attachment) and record.name == TRAJECTORY_ATTACHMENT:
                    out.trajectory = json.loads(record.data)
        except Exception as exc:  # McapError, struct.error, EOFError, ... from a cut or corrupt record
            out.truncated, out.error = True, f"{type(exc).__name__}: {exc}"
    for sample in raw.values():  # payloads whose info record was cut off
        sample.info = {"key": "", "reason": "", "field": "", "kind": "", "size": len(sample.payload),
                       "stored": True}
        out.samples.append(sample)
    _legacy_rejected(out)
    return out


def _legacy_rejected(out: ReadEpisode) -> None:
    """Files of the first archive version kept rejected payloads as latin-1 text in JSON on `/rejected`."""
    for i, (topic, ns, data) in enumerate(list(out.foreign)):
        if topic != "rejected/legacy":
            continue
        try:
            body = json.loads(data)
            payload = str(body.pop("raw", "")).encode("latin-1")
        except (ValueError, UnicodeEncodeError, AttributeError):
            continue
        body.update(size=len(payload), stored=True)
        out.samples.append(ArchivedSample(REJECTED, payload, ns, ns, body))
        out.foreign[i] = ("", 0, b"")
    out.foreign = [f for f in out.foreign if f[0]]


def decoded_samples(read: ReadEpisode, max_bytes: int = 1 << 30) -> Iterator[tuple[ArchivedSample, BaseModel]]:
    """The archived samples that decode as their stream's wire message, with the message (rejected
    payloads and undecodable ones are skipped). read: from `read_episode`; max_bytes: size limit."""
    for s in read.samples:
        model = STREAM_MODELS.get(s.stream)
        if model is None:
            continue
        try:
            yield s, decode(model, s.payload, max_bytes)
        except Rejection:
            continue


class TrajectoryBuilder(Protocol):
    """What `rebuild_trajectory` needs of a builder (the aggregator's EpisodeBuilder has it)."""

    def add(self, stream: str, msg: Any) -> Any: ...

    def trajectory(self, reason: str, aggregator: str) -> dict[str, Any]: ...


BuilderFactory = Callable[[str, str, str], TrajectoryBuilder]
"""(fleet, robot, episode) -> a fresh builder."""


def rebuild_trajectory(read: ReadEpisode, builder: BuilderFactory, reason: str = "") -> dict[str, Any]:
    """The trajectory rebuilt from an episode's raw channels.

    read: from `read_episode`; builder: makes the trajectory builder; reason: the end reason to record
    (default: the `socnav.close` reason, else "recovered")."""
    info = read.episode
    b = builder(info.get("fleet", ""), info.get("robot", ""), info.get("episode", read.path.name.split(".")[0]))
    for s, msg in decoded_samples(read):
        if s.stream != "episode":
            b.add(s.stream, msg)
    close = read.meta.get("socnav.close", {})
    return b.trajectory(reason or close.get("reason") or "recovered", info.get("aggregator", ""))


def trajectory_from_mcap(path: str | os.PathLike[str], builder: BuilderFactory | None = None) -> dict[str, Any]:
    """The trajectory of an episode MCAP: its attachment, else (with `builder`) rebuilt from the raw
    channels. path: the MCAP; builder: see `rebuild_trajectory`. Raises ArchiveError if neither works."""
    read = read_episode(path)
    if read.trajectory is not None:
        return read.trajectory
    if builder is None:
        raise ArchiveError(f"{path} has no trajectory attachment"
                           + (f" (truncated: {read.error})" if read.truncated else ""))
    if not read.samples:
        raise ArchiveError(f"{path} holds no samples to rebuild a trajectory from"
                           + (f" (truncated: {read.error})" if read.truncated else ""))
    return rebuild_trajectory(read, builder)
