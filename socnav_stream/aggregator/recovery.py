"""Recovery on start: resume the episodes a previous run left open, find closed episodes still unscored.

Resuming (issue 9): every `.active` journal is read back and its builder state rebuilt from the file —
frames, latched task and environment, per-stream last sequence numbers, the producer's episode id (it is
the archive id) and whether it was started — then copied into a fresh journal of the same episode
(`.active` → `.active.recovering` while copying; a crash then leaves the original, which the next start
uses again). The robot's next samples continue the same episode, which later closes with its real
outcome; samples lost while the aggregator was down show up as sequence gaps. A journal whose last
control message is an `end`/`abort` (a crash between the end and the close) is closed at once. A journal
whose trajectory JSON exists is a committed close (a kill between phase A and phase B of the close): its
MCAP is finished (`finish_committed`), never resumed, and the episode is re-announced if unscored.
"""

from __future__ import annotations

import itertools
import json
import logging
import os
import time
from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from socnav_stream import scene
from socnav_stream.aggregator.accounting import LOST_SCHEMA, LOST_SCHEMA_NAME, LOST_TOPIC, parse_lost
from socnav_stream.aggregator.assembly import EpisodeBuilder, Rules
from socnav_stream.aggregator.episodes import cost
from socnav_stream.archive import (
    REJECTED,
    ArchiveError,
    EpisodeRef,
    EpisodeWriter,
    Layout,
    ReadEpisode,
    ScoreStore,
    decoded_samples,
    read_episode,
)
from socnav_stream.archive.writer import CLOSE_META
from socnav_stream.wire.codec import Rejection, decode
from socnav_stream.wire.messages import STREAM_MODELS, ArchivePaths, EpisodeClosed, Task

log = logging.getLogger("socnav.aggregator")
_BASE_META = ("fleet", "robot", "episode", "day", "opened_at")
_EMPTY_JOURNAL = 16  # bytes: shorter than an MCAP magic and header, so no record was ever written


@dataclass
class Rebuilt:
    """An open episode rebuilt from its journal, writing again (to the same `.active` path)."""

    ref: EpisodeRef
    builder: EpisodeBuilder
    writer: EpisodeWriter
    env: tuple[Any, bytes, int] | None = None
    task: tuple[Task, bytes, int] | None = None
    last_seq: dict[str, int] = field(default_factory=dict)
    last_t: dict[str, float] = field(default_factory=dict)
    started: bool = False
    ended: str | None = None  # close reason, if the journal ends with an end/abort
    clock: tuple[float, float] | None = None
    memory: int = 0
    samples: int = 0
    truncated: bool = False
    lost_streams: dict[str, int] = field(default_factory=dict)  # loss reports journalled so far
    holes: dict[str, list[tuple[int, int]]] = field(default_factory=dict)  # unreported seq gaps (first, last)
    instance: str | None = None  # the producer instance (hex) that sent the episode, if the journal names it


def resume_all(layout: Layout, rules: Rules, source: str, report: Callable[[str, str], None] | None = None,
               fleets: Collection[str] | None = None) -> Iterator[Rebuilt]:
    """Rebuild every leftover journal of `layout` (of `fleets` only, unless None); one bad file is reported
    (`report(path, reason)`) and left in place, never stopping the others."""
    for leftover in list(layout.iter_recovering()):
        ref = layout.parse(leftover)
        # a crash during an earlier resume: the original is the source of truth
        if ref is not None and (fleets is None or ref.fleet in fleets):
            os.replace(leftover, layout.active_path(ref))
    for active in list(layout.iter_active()):
        ref = layout.parse(active)
        if ref is None or (fleets is not None and ref.fleet not in fleets):
            continue
        try:
            if active.stat().st_size < _EMPTY_JOURNAL:  # claimed, then killed before its header was written
                active.unlink()  # holds nothing; left in place it would make the episode's id `<id>-2`
                log.warning("removed %s: an empty journal (the aggregator was killed as it opened it)", active)
                continue
            if layout.trajectory_path(ref).is_file():  # a committed close (phase A done): finish, never resume
                finish_committed(layout, active, rules)
                continue
            rebuilt = resume_one(layout, active, rules, source)
        except Exception as exc:  # a corrupt journal, a full disk: report it, go on with the next
            log.error("cannot resume %s: %s; left in place", active, exc)
            if report is not None:
                report(str(active), f"cannot resume {active.name}: {exc}")
            continue
        if rebuilt is not None:
            yield rebuilt


def resume_one(layout: Layout, active: Path, rules: Rules, source: str) -> Rebuilt | None:
    """Rebuild the open episode of journal `active` and reopen it for writing (None if not ours)."""
    ref = layout.parse(active)
    if ref is None:
        return None
    read = read_episode(active)
    info = read.episode
    if not info:  # not a journal this archive wrote (or its header is gone): leave it for a human
        raise ArchiveError(f"no socnav.episode metadata ({read.error or 'not an episode journal'})")
    try:
        opened_at = float(info.get("opened_at") or 0.0) or time.time()
    except ValueError:
        opened_at = time.time()
    meta = {k: v for k, v in info.items() if k not in _BASE_META}
    meta["resumed"] = str(int(meta.get("resumed", "0") or 0) + 1)
    meta["resumed_by"] = source
    recovering = layout.recovering_path(ref)
    os.replace(active, recovering)
    writer = EpisodeWriter(layout, ref, meta=meta, flush_interval=rules.flush_interval, opened_at=opened_at,
                           rejected_budget=rules.max_rejected_bytes)
    out = Rebuilt(ref, EpisodeBuilder(ref.fleet, ref.robot, ref.episode, rules), writer, truncated=read.truncated,
                  instance=str(info.get("producer_instance") or "") or None)
    b = out.builder
    seqs: dict[str, set[int]] = {}
    for s in read.samples:
        if s.stream == REJECTED:
            i = s.info or {}
            writer.add_rejected(str(i.get("key", "")), s.payload, str(i.get("reason", "")), str(i.get("field", "")),
                                str(i.get("kind", "")), s.receive_ns)
            b.rejected += 1
            continue
        model = STREAM_MODELS.get(s.stream)
        if model is None:
            continue
        try:
            msg: Any = decode(model, s.payload, 1 << 30)
        except Rejection:
            continue
        writer.add(s.stream, s.payload, s.receive_ns, s.publish_ns)
        out.samples += 1
        seq = getattr(msg, "seq", None)
        if seq is not None:
            seqs.setdefault(s.stream, set()).add(seq)
            out.last_seq[s.stream] = max(seq, out.last_seq.get(s.stream, seq))
            out.last_t[s.stream] = max(msg.t, out.last_t.get(s.stream, msg.t))
        if s.stream == "episode":
            if msg.action == "start":
                out.started, out.ended = True, None
            else:
                out.ended = (msg.reason or "end") if msg.action == "end" else "aborted"
            continue
        if b.add(s.stream, msg):
            out.memory += cost(s.stream, msg, s.payload)
        if s.stream == "env":
            out.env = (msg, s.payload, s.receive_ns)
        elif s.stream == "task":
            out.task = (msg, s.payload, s.receive_ns)
        elif s.stream == "robot":
            out.clock = (msg.t, s.receive_ns / 1e9)
    for topic, log_ns, data in read.foreign:  # loss reports: the resumed episode keeps its lost counts
        lost = parse_lost(data) if topic == LOST_TOPIC.lstrip("/") else None
        if lost is None:
            continue
        writer.add_foreign(LOST_TOPIC, LOST_SCHEMA_NAME, "jsonschema", LOST_SCHEMA, "json", log_ns, data)
        b.lost += lost[1]
        out.lost_streams[lost[0]] = out.lost_streams.get(lost[0], 0) + lost[1]
    out.holes = unreported_holes(seqs, out.lost_streams)
    writer.flush()
    os.unlink(recovering)
    log.info("resumed %s (%d samples, %d frames so far%s)", ref.name, out.samples, len(b.robot_samples),
             ", truncated tail" if read.truncated else "")
    return out


def unreported_holes(seqs: dict[str, set[int]], reported: dict[str, int]) -> dict[str, list[tuple[int, int]]]:
    """Per stream, the gaps (first, last) among the journalled sequence numbers `seqs` beyond the losses
    the journal already reports (`reported`, counts per stream; the earliest holes are taken as the
    reported ones): a run killed between seeing a gap and reporting it left these, and the resumed episode
    waits for them again (recovery may still fill them) and otherwise reports them lost."""
    out: dict[str, list[tuple[int, int]]] = {}
    for stream, numbers in seqs.items():
        ordered = sorted(numbers)
        holes = [(a + 1, b - 1) for a, b in itertools.pairwise(ordered) if b > a + 1]
        skip = reported.get(stream, 0)
        keep: list[tuple[int, int]] = []
        for first, last in holes:
            size = last - first + 1
            if skip >= size:
                skip -= size
                continue
            keep.append((first + skip, last))
            skip = 0
        if keep:
            out[stream] = keep
    return out


def finish_committed(layout: Layout, active: Path, rules: Rules) -> EpisodeRef | None:
    """Finish the MCAP of a committed close: journal `active` whose trajectory JSON exists (a kill between
    phase A and phase B of `Aggregator.finish`). The episode is closed, not resumed: its final `.mcap` gets
    the journal's samples (and loss reports), the JSON's exact bytes as the attachment, the scene messages
    and the close metadata — the journal's own `socnav.close` record (written before the JSON), else one
    rebuilt from the JSON and the journal (`close_meta_from_json`). A journal that is already a complete
    MCAP (kill after its summary, before the rename) is only renamed. The JSON is never rewritten.
    Returns the episode (None if the path is not an archive journal); its announcement is left to the
    unscored-episode logic of the caller."""
    ref = layout.parse(active)
    if ref is None:
        return None
    json_path = layout.trajectory_path(ref)
    data = json_path.read_bytes()
    read = read_episode(active)
    if not read.truncated and read.trajectory is not None and read.meta.get(CLOSE_META):
        os.replace(active, layout.mcap_path(ref))  # phase B wrote everything; only the rename was missing
        log.info("finished %s (complete journal renamed)", ref.name)
        return ref
    info = read.episode
    if not info:
        raise ArchiveError(f"no socnav.episode metadata ({read.error or 'not an episode journal'})")
    traj = json.loads(data)
    close = dict(read.meta.get(CLOSE_META) or {}) or close_meta_from_json(read, traj, json_path)
    try:
        opened_at = float(info.get("opened_at") or 0.0) or time.time()
    except ValueError:
        opened_at = time.time()
    recovering = layout.recovering_path(ref)
    os.replace(active, recovering)
    writer = EpisodeWriter(layout, ref, meta={k: v for k, v in info.items() if k not in _BASE_META},
                           flush_interval=3600.0, opened_at=opened_at, rejected_budget=rules.max_rejected_bytes)
    for s in read.samples:
        writer.copy(s)
    for topic, log_ns, body in read.foreign:  # loss reports only: scene messages are made again below
        if topic == LOST_TOPIC.lstrip("/") and parse_lost(body) is not None:
            writer.add_foreign(LOST_TOPIC, LOST_SCHEMA_NAME, "jsonschema", LOST_SCHEMA, "json", log_ns, body)

    def num(name: str) -> int:
        return _int_meta(close, name)

    try:
        closed_at = float(close.get("closed_at") or 0.0) or json_path.stat().st_mtime
    except ValueError:
        closed_at = json_path.stat().st_mtime
    counts = {"late": num("late_samples"), "lost": num("lost_samples"), "rejected": num("rejected_samples")}
    extra = scene.foxglove.messages(scene.describe(traj), reason=close.get("reason") or None, counts=counts,
                                    closed_ns=round(closed_at * 1e9), relative_start_ns=round(opened_at * 1e9))
    writer.commit(data, close, write_json=False)
    writer.finalize(extra)
    os.unlink(recovering)
    log.info("finished %s (closed before the previous run stopped; %d samples)", ref.name, len(read.samples))
    return ref


def close_meta_from_json(read: ReadEpisode, traj: dict[str, Any], json_path: Path) -> dict[str, str]:
    """The `socnav.close` metadata of a committed close whose journal lost it (it is handed to the OS, not
    fsynced, before the JSON is written: only a power loss can drop it): reason from the trajectory's
    metadata, frames from its sequence, closed_at = the JSON's mtime, task = the journal's last `task`,
    rejected samples counted in the journal, lost ones from its loss reports; late samples are unknown (0).
    `flags` says "close-meta-rebuilt"."""
    try:
        md = json.loads(traj.get("metadata") or "{}")
    except (TypeError, ValueError):
        md = {}
    md = md if isinstance(md, dict) else {}
    task: Task | None = None
    for s, msg in decoded_samples(read):
        if s.stream == "task":
            task = msg  # type: ignore[assignment]
    lost = sum(x[1] for x in (parse_lost(body) for topic, _ns, body in read.foreign
                              if topic == LOST_TOPIC.lstrip("/")) if x is not None)
    return {"reason": str(md.get("close_reason") or "recovered"), "frames": str(len(traj.get("sequence") or [])),
            "late_samples": "0", "lost_samples": str(lost),
            "rejected_samples": str(sum(1 for s in read.samples if s.stream == REJECTED)),
            "closed_at": repr(json_path.stat().st_mtime), "task": task.model_dump_json() if task else "",
            "context": (task.context or "") if task else "", "flags": "close-meta-rebuilt"}


@dataclass
class RecentEnd:
    """What the episodes a robot closed recently tell a restarted aggregator: the producer time of their
    last frame and, per stream, the last sequence number and sample time archived."""

    t_end: float = float("-inf")
    last_seq: dict[str, int] = field(default_factory=dict)
    last_t: dict[str, float] = field(default_factory=dict)


def recent_ends(layout: Layout, max_age: float, now: float | None = None) -> dict[tuple[str, str], RecentEnd]:
    """(fleet, robot) → `RecentEnd` of its newest episode closed within `max_age` s (file time): what a
    restarted aggregator must not archive again when the producers' caches replay their history.

    Only each robot's newest closed episode is read (its numbers and times are the highest: a robot's
    episodes follow one another); reading every recent episode took 108 s of a restart at 50 robots."""
    now = time.time() if now is None else now
    newest: dict[tuple[str, str], tuple[float, EpisodeRef]] = {}
    for ref in layout.iter_closed():
        try:
            mtime = layout.mcap_path(ref).stat().st_mtime
        except OSError:
            continue
        key = (ref.fleet, ref.robot)
        if now - mtime <= max_age and (key not in newest or mtime > newest[key][0]):
            newest[key] = (mtime, ref)
    out: dict[tuple[str, str], RecentEnd] = {}
    for key, (_mtime, ref) in newest.items():
        try:
            read = read_episode(layout.mcap_path(ref))
        except (OSError, ArchiveError):
            continue
        end = out[key] = RecentEnd()
        frames = (read.trajectory or {}).get("sequence") or []
        if frames:
            end.t_end = float(frames[-1]["timestamp"])
        for s, msg in decoded_samples(read):
            seq = getattr(msg, "seq", None)
            if seq is not None and seq >= end.last_seq.get(s.stream, -1):
                end.last_seq[s.stream] = seq
                end.last_t[s.stream] = max(getattr(msg, "t", 0.0), end.last_t.get(s.stream, float("-inf")))
    return out


def _int_meta(meta: dict[str, str], name: str) -> int:
    """An integer metadata value (0 if missing or not a number)."""
    try:
        return int(meta.get(name, "0") or 0)
    except ValueError:
        return 0


def unscored(layout: Layout, scores: ScoreStore) -> Iterator[EpisodeRef]:
    """Closed episodes without any score record (to be announced again)."""
    for ref in layout.iter_closed():
        if not scores.get(ref):
            yield ref


def announcement(layout: Layout, ref: EpisodeRef, source: str) -> EpisodeClosed | None:
    """The `closed` announcement of an archived episode, rebuilt from its MCAP (or, while that is being
    finished, its journal and JSON), without the inline trajectory: workers query it or read the archive.
    None if the file is unreadable."""
    try:
        path = layout.closed_mcap(ref) or layout.mcap_path(ref)
        read = read_episode(path)
        if read.trajectory is None and path != layout.mcap_path(ref):  # still being finished: the JSON
            read.trajectory = json.loads(layout.trajectory_path(ref).read_bytes())
    except Exception as exc:
        log.warning("cannot re-announce %s: %s", ref.name, exc)
        return None
    close = read.meta.get(CLOSE_META, {})
    seq = (read.trajectory or {}).get("sequence") or []
    counts: dict[str, int] = {}
    for s in read.samples:
        if s.stream != REJECTED:
            counts[s.stream] = counts.get(s.stream, 0) + 1
    task: dict[str, Any] | None = None
    try:
        task = Task.model_validate_json(close["task"]).model_dump(exclude_none=True) if close.get("task") else None
    except ValueError:
        task = None

    def num(name: str) -> int:
        return _int_meta(close, name)

    try:
        closed_at = float(close.get("closed_at", "0") or 0)
    except ValueError:
        closed_at = 0.0
    return EpisodeClosed(
        fleet=ref.fleet, robot=ref.robot, episode=ref.episode, reason=close.get("reason", ""),
        t_start=float(seq[0]["timestamp"]) if seq else 0.0, t_end=float(seq[-1]["timestamp"]) if seq else 0.0,
        frames=len(seq), samples=counts, late_samples=num("late_samples"), rejected_samples=num("rejected_samples"),
        lost_samples=num("lost_samples"), task=task, context=(task or {}).get("context"),
        context_values=(task or {}).get("context_values"),
        archive=ArchivePaths(mcap=str(layout.mcap_path(ref)), trajectory=str(layout.trajectory_path(ref))),
        aggregator=source, closed_at=closed_at)
