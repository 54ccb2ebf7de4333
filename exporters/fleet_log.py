"""Fleet log exporter: one JSON line per scored episode, in daily files, for spreadsheets and notebooks.

    socnav export fleet-log --out DIR [--format jsonl|parquet] [--keys socnav/fleetA/**] [Zenoh args]

Records go to `DIR/fleet-log-YYYY-MM-DD.jsonl` (UTC date of `scored_at`). Each record is written when the
ScoreResult arrives, joined with the EpisodeClosed announcement of the same (fleet, robot, episode) from a
bounded LRU cache of announcements (kept without their inline trajectories); `announced` says whether it
was found. Announcement and score come from different publishers and reach the exporter through different
subscribers, so a score can overtake its announcement: a score whose announcement is not (yet) cached is
held for at most `join_wait` seconds (default 2; 0 disables) and written as soon as the announcement
arrives, or unjoined when the wait ends or the exporter stops. One record per (fleet, robot, episode,
model_id): an episode scored by two models has two.

Durability and restarts:
- every line is written (once no longer held for its announcement) with one `write` on an O_APPEND
  descriptor, then fsync'd (new files also fsync the directory), so a written record survives a crash;
- on start the existing daily files are read and their (fleet, robot, episode, model_id) keys skip
  results that are re-sent (a restarted worker, a replayed history), so appends never duplicate;
- a last line without its newline (a crash mid-write) is repaired: kept if it is a complete record,
  else moved to `<file>.torn` and cut off, so the next append starts on a clean line; other undecodable
  lines are skipped and logged;
- a lock file (`DIR/.fleet-log.lock`, flock) keeps a second exporter from writing the same directory.

Parquet: the JSONL files stay the source of truth (append-only, crash-safe, deduplicated);
`--format parquet` additionally rewrites `fleet-log-YYYY-MM-DD.parquet` from the day's JSONL whenever the
day rotates, every `parquet_interval` seconds for days that changed, at stop, and at start for any day
whose parquet is missing or older than its JSONL. Each rewrite is atomic (temporary file + rename), so the
Parquet files have exactly the JSONL's records and dedupe semantics. Metrics become `metric_<name>`
columns; nested values (task, context values, samples, archive) are JSON strings. It needs pyarrow.

Catalogue (`--catalogue URL`): every score result written to the log is also recorded in the catalogue's
`scores` table (keyed by episode and model id; idempotent), off the exporter thread
(`catalogue.sink.CatalogueSink`); a catalogue failure is logged and counted, the log files are unaffected.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import re
import time
from collections import OrderedDict
from collections.abc import Sequence
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from exporters._base import CLOSED_MAX_BYTES, BaseExporter, ExporterError, check_same_ids, parsed_ids
from socnav_stream.catalogue.sink import CatalogueSink
from socnav_stream.wire.codec import decode
from socnav_stream.wire.messages import EpisodeClosed, ScoreResult

log = logging.getLogger("socnav.exporters.fleet_log")

RECORD_VERSION = 1
FILE_RE = re.compile(r"^fleet-log-(\d{4}-\d{2}-\d{2})\.jsonl$")
Identity = tuple[str, str, str, str]
PYARROW_MISSING = "--format parquet needs the pyarrow package, which is not installed: pip install pyarrow"


def day_of(ts: float) -> str:
    return datetime.fromtimestamp(ts, UTC).strftime("%Y-%m-%d")


def _identity(rec: Any) -> Identity | None:
    if not isinstance(rec, dict):
        return None
    ident = tuple(rec.get(k) for k in ("fleet", "robot", "episode", "model_id"))
    return ident if all(isinstance(v, str) for v in ident) else None  # type: ignore[return-value]


def _finite(value: Any) -> Any:
    """JSON has no NaN/inf; a stray one in a free-form field (task) becomes null instead of a broken line."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def dumps(record: dict[str, Any]) -> bytes:
    try:
        text = json.dumps(record, ensure_ascii=False, separators=(",", ":"), allow_nan=False)
    except ValueError:
        text = json.dumps(_finite(record), ensure_ascii=False, separators=(",", ":"), allow_nan=False)
    return (text + "\n").encode()


class FleetLogFiles:
    """The daily JSONL files of one directory: dedupe index, crash repair and durable appends."""

    def __init__(self, out_dir: str | os.PathLike[str], *, dedupe_days: int | None = None) -> None:
        self.dir = Path(out_dir)
        self.dedupe_days = dedupe_days
        self.written: set[Identity] = set()
        self.repaired: list[Path] = []
        self.corrupt_lines = 0
        self._lock_fd: int | None = None
        self._fd: int | None = None
        self._fd_day: str | None = None

    def path(self, day: str) -> Path:
        return self.dir / f"fleet-log-{day}.jsonl"

    def days(self) -> list[str]:
        return sorted(m.group(1) for p in self.dir.iterdir() if (m := FILE_RE.match(p.name)))

    def open(self) -> None:
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ExporterError(f"cannot create {self.dir}: {exc.strerror or exc}") from None
        self._lock()
        oldest = None
        if self.dedupe_days:
            oldest = (datetime.now(UTC) - timedelta(days=self.dedupe_days)).strftime("%Y-%m-%d")
        try:
            for day in self.days():
                path = self.path(day)
                self._repair(path)
                if oldest is None or day >= oldest:
                    self._index(path)
        except OSError as exc:
            self.close()
            raise ExporterError(f"cannot read the fleet log in {self.dir}: {exc}") from None

    def _lock(self) -> None:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX: no protection against a second writer
            return
        fd = os.open(self.dir / ".fleet-log.lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise ExporterError(f"another fleet-log exporter is writing to {self.dir}") from None
        self._lock_fd = fd

    def _repair(self, path: Path) -> None:
        """Make the file end on a newline: a torn last line is finished if complete, else cut off and kept aside."""
        with open(path, "rb+") as f:
            size = f.seek(0, os.SEEK_END)
            if size == 0:
                return
            f.seek(size - 1)
            if f.read(1) == b"\n":
                return
            start = max(0, size - (1 << 20))
            while True:  # find the last newline, reading backwards in blocks
                f.seek(start)
                block = f.read(size - start)
                nl = block.rfind(b"\n")
                if nl >= 0 or start == 0:
                    cut = start + nl + 1 if nl >= 0 else 0
                    break
                start = max(0, start - (1 << 20))
            f.seek(cut)
            tail = f.read()
            try:
                complete = _identity(json.loads(tail)) is not None
            except ValueError:
                complete = False
            if complete:
                f.seek(size)
                f.write(b"\n")
                log.warning("%s: the last record lacked its newline; completed it", path)
            else:
                with open(path.with_name(path.name + ".torn"), "ab") as torn:
                    torn.write(tail + b"\n")
                f.truncate(cut)
                log.warning("%s: cut off a torn last line of %d bytes (kept in %s.torn)", path, len(tail), path.name)
            f.flush()
            os.fsync(f.fileno())
        self.repaired.append(path)

    def _index(self, path: Path) -> None:
        with open(path, "rb") as f:
            for n, line in enumerate(f, 1):
                try:
                    ident = _identity(json.loads(line))
                except ValueError:
                    ident = None
                if ident is None:
                    if line.strip():
                        self.corrupt_lines += 1
                        log.warning("%s:%d: not a fleet-log record; skipped", path, n)
                    continue
                self.written.add(ident)

    def append(self, record: dict[str, Any], day: str) -> bool:
        """Write `record` durably unless its identity is already in the log; True if written."""
        ident = _identity(record)
        if ident is None:
            raise ValueError("a fleet-log record needs string fleet, robot, episode and model_id")
        if ident in self.written:
            return False
        fd = self._day_fd(day)
        data = dumps(record)
        start = os.fstat(fd).st_size
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            os.fsync(fd)
        except OSError:
            with contextlib.suppress(OSError):  # leave no torn line for the next append to glue onto
                os.ftruncate(fd, start)
            raise
        self.written.add(ident)
        return True

    def _day_fd(self, day: str) -> int:
        if self._fd is not None and self._fd_day == day:
            return self._fd
        self._close_fd()
        path = self.path(day)
        created = not path.exists()
        self._fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        self._fd_day = day
        if created:  # the new directory entry must survive a crash too
            dfd = os.open(self.dir, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        return self._fd

    def _close_fd(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = self._fd_day = None

    def close(self) -> None:
        self._close_fd()
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None


def require_pyarrow() -> None:
    try:
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        raise ExporterError(PYARROW_MISSING) from None


def flatten(record: dict[str, Any]) -> dict[str, Any]:
    """A record as flat Parquet columns: metrics → metric_<name>, nested values → JSON text."""
    row: dict[str, Any] = {}
    for k, v in record.items():
        if k == "metrics" and isinstance(v, dict):
            row.update({f"metric_{m}": (float(x) if isinstance(x, int | float) else None) for m, x in v.items()})
        elif isinstance(v, dict | list):
            row[k] = json.dumps(v, ensure_ascii=False, separators=(",", ":"))
        else:
            row[k] = v
    return row


def write_parquet(jsonl: Path, out: Path) -> int:
    """Rewrite `out` from `jsonl` atomically; returns the number of records."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = []
    with open(jsonl, "rb") as f:
        for line in f:
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if _identity(rec) is not None:
                rows.append(flatten(rec))
    columns = list(dict.fromkeys(k for r in rows for k in r))  # record order; metrics of all rows
    data = {}
    for c in columns:
        values = [r.get(c) for r in rows]
        if any(isinstance(v, float) for v in values):  # ints and floats in one column: all float
            values = [float(v) if isinstance(v, int | float) and not isinstance(v, bool) else v for v in values]
        data[c] = values
    tmp = out.with_name(out.name + ".tmp")
    pq.write_table(pa.table(data), tmp)
    os.replace(tmp, out)
    return len(rows)


class FleetLogExporter(BaseExporter):
    """Writes one record per scored episode into daily JSONL files (and optionally Parquet copies)."""

    name = "fleet-log"
    leaves = ("closed", "score")

    def __init__(self, session: Any, out_dir: str | os.PathLike[str], *, fmt: str = "jsonl",
                 key_exprs: Sequence[str] | None = None, ident: str | None = None, cache_size: int = 10000,
                 dedupe_days: int | None = None, join_wait: float = 2.0, parquet_interval: float = 600.0,
                 queue_size: int = 10000, publish_status: bool = True, catalogue: str | None = None) -> None:
        if fmt not in ("jsonl", "parquet"):
            raise ExporterError(f"unknown fleet-log format {fmt!r} (jsonl or parquet)")
        if fmt == "parquet":
            require_pyarrow()
        super().__init__(session, key_exprs=key_exprs, ident=ident, queue_size=queue_size,
                         publish_status=publish_status)
        self.fmt = fmt
        self.files = FleetLogFiles(out_dir, dedupe_days=dedupe_days)
        self.cache_size = cache_size
        self.parquet_interval = parquet_interval
        self.join_wait = join_wait
        self.announcements: OrderedDict[tuple[str, str, str], dict[str, Any]] = OrderedDict()
        # scores waiting for their announcement, in arrival (= deadline) order
        self.pending: OrderedDict[Identity, tuple[float, ScoreResult]] = OrderedDict()
        self.counters.update({"written": 0, "duplicates": 0, "joined": 0, "write_errors": 0, "parquet_files": 0})
        self._dirty: set[str] = set()
        self._last_day: str | None = None
        self._last_parquet = time.monotonic()
        self.catalogue = CatalogueSink(catalogue, counters=self.counters, name=self.ident) if catalogue else None

    # ------------------------------------------------------------------ lifecycle

    def open(self) -> None:
        self.files.open()
        if self.catalogue is not None:
            self.catalogue.start()
        if self.fmt == "parquet":
            for day in self.files.days():
                pq, js = self._parquet_path(day), self.files.path(day)
                if not pq.exists() or pq.stat().st_mtime < js.stat().st_mtime:
                    self._dirty.add(day)
            self._export_parquet()

    def close(self) -> None:
        try:
            while self.pending:  # stopping: nothing more will arrive to join with
                self._write(self.pending.popitem(last=False)[1][1])
            if self.fmt == "parquet":
                self._export_parquet()
        finally:
            self.files.close()
            if self.catalogue is not None:
                self.catalogue.stop()

    def housekeeping(self) -> None:
        if self.fmt == "parquet" and self._dirty and time.monotonic() - self._last_parquet >= self.parquet_interval:
            self._export_parquet()

    def poll(self) -> None:
        now = time.monotonic()
        while self.pending and next(iter(self.pending.values()))[0] <= now:
            self._write(self.pending.popitem(last=False)[1][1])

    # ------------------------------------------------------------------ exporter thread

    def process(self, leaf: str, key: str, payload: bytes) -> None:
        parsed = parsed_ids(key, leaf)
        if leaf == "closed":
            ann = decode(EpisodeClosed, payload, CLOSED_MAX_BYTES)
            check_same_ids(parsed, ann)
            self._remember(ann)
            episode = (ann.fleet, ann.robot, ann.episode)
            for ident in [i for i in self.pending if i[:3] == episode]:  # pending is small: scores overtaking
                self._write(self.pending.pop(ident)[1])
            return
        res = decode(ScoreResult, payload)
        check_same_ids(parsed, res)
        ident = res.identity()
        if ident in self.files.written or ident in self.pending:
            self.counters["duplicates"] += 1
            return
        if self.join_wait > 0 and (res.fleet, res.robot, res.episode) not in self.announcements:
            self.pending[ident] = (time.monotonic() + self.join_wait, res)
            while len(self.pending) > self.cache_size:
                self._write(self.pending.popitem(last=False)[1][1])
            return
        self._write(res)

    def _write(self, res: ScoreResult) -> None:
        ann_d = self.announcements.get((res.fleet, res.robot, res.episode))
        record = build_record(res, ann_d)
        day = day_of(res.scored_at if res.scored_at > 0 else time.time())
        if self.catalogue is not None:
            self.catalogue.score(res)
        try:
            self.files.append(record, day)
        except OSError as exc:
            self.counters["write_errors"] += 1
            log.error("cannot write the fleet-log record of %s/%s/%s: %s", res.fleet, res.robot, res.episode, exc)
            return
        self.counters["written"] += 1
        self.counters["joined"] += ann_d is not None
        if self.fmt == "parquet":
            if self._last_day is not None and day != self._last_day:
                self._export_parquet()  # rotation: the previous day is complete (as far as we know)
            self._dirty.add(day)
        self._last_day = day

    def _remember(self, ann: EpisodeClosed) -> None:
        k = (ann.fleet, ann.robot, ann.episode)
        self.announcements[k] = {
            "reason": ann.reason, "t_start": ann.t_start, "t_end": ann.t_end, "frames": ann.frames,
            "samples": dict(ann.samples), "late_samples": ann.late_samples, "rejected_samples": ann.rejected_samples,
            "lost_samples": ann.lost_samples, "task": ann.task, "context": ann.context,
            "context_values": ann.context_values, "aggregator": ann.aggregator, "closed_at": ann.closed_at,
            "archive": ann.archive.model_dump(mode="json") if ann.archive else None,
        }  # the inline trajectory is deliberately not kept: it can be megabytes
        self.announcements.move_to_end(k)
        while len(self.announcements) > self.cache_size:
            self.announcements.popitem(last=False)

    def _parquet_path(self, day: str) -> Path:
        return self.files.dir / f"fleet-log-{day}.parquet"

    def _export_parquet(self) -> None:
        self._last_parquet = time.monotonic()
        for day in sorted(self._dirty):
            try:
                n = write_parquet(self.files.path(day), self._parquet_path(day))
            except Exception as exc:  # the JSONL is intact; retry on the next occasion
                log.error("cannot write %s: %s", self._parquet_path(day), exc)
                continue
            self._dirty.discard(day)
            self.counters["parquet_files"] += 1
            log.info("wrote %s (%d records)", self._parquet_path(day), n)


def build_record(res: ScoreResult, ann: dict[str, Any] | None) -> dict[str, Any]:
    """The fleet-log record of one score result, with the announcement's fields when it was seen."""
    a = ann or {}
    ctx = res.context or {}
    closed_at = res.closed_at or a.get("closed_at") or None
    scored_at = res.scored_at or None
    return {
        "v": RECORD_VERSION,
        "fleet": res.fleet,
        "robot": res.robot,
        "episode": res.episode,
        "model_id": res.model_id,
        "flavour": res.flavour,
        "training_data": res.training_data,
        "feature_mode": res.feature_mode,
        "score": res.score,
        "error": res.error,
        "steps": res.steps,
        "closed_at": closed_at,
        "scored_at": scored_at,
        "scored_at_utc": datetime.fromtimestamp(scored_at, UTC).isoformat() if scored_at else None,
        "reason": res.reason or a.get("reason") or None,
        "task": a.get("task"),
        "context": ctx.get("text") or a.get("context"),
        "context_values": ctx.get("values") or a.get("context_values"),
        "context_source": ctx.get("source"),
        "t_start": a.get("t_start"),
        "t_end": a.get("t_end"),
        "frames": a.get("frames"),
        "samples": a.get("samples"),
        "late_samples": a.get("late_samples"),
        "rejected_samples": a.get("rejected_samples"),
        "lost_samples": a.get("lost_samples"),
        "metrics": dict(res.metrics),
        "archive": a.get("archive"),
        "aggregator": a.get("aggregator") or None,
        "worker": res.worker or None,
        "announced": ann is not None,
    }
