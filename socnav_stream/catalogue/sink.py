"""`CatalogueSink`: a service's writes into the catalogue, off its processing thread, never fatal.

The aggregator (closed episodes, announcements, scores) and the worker (its own score records) call
`closed`, `announced` and `score`; these only append to a bounded FIFO that one writer thread applies in
order. The catalogue is an index that `Catalogue.rebuild/sync` can recreate from the files, so a failure
(database gone, disk full, queue full) is logged (rate-limited) and counted (`catalogue_errors`,
`catalogue_dropped`), never raised to the caller, and ingest or scoring go on.

* The writer opens the catalogue itself (retrying with backoff while it cannot), so a PostgreSQL server
  that is down at start does not stop the service.
* Closed episodes are written without file hashes first (cheap); the sha256 of the files is filled in
  afterwards by a low-priority job when the writer is idle (skipped at stop: `sync` fills them later).
* `sync_layout`: an archive whose new or changed files are synced into the catalogue first, at start
  (episodes closed while the catalogue was unreachable or the service was down).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from collections.abc import Mapping
from typing import Any

from socnav_stream.catalogue.core import Catalogue, EpisodeRow
from socnav_stream.errors import CatalogueError

log = logging.getLogger("socnav.catalogue")
DISABLED = ("none", "off", "")
"""`--catalogue` values that turn the catalogue off."""


def catalogue_target(value: str | os.PathLike[str] | None, archive: str | os.PathLike[str] | None) -> str | None:
    """The catalogue a service uses: `value` (URL, .sqlite file or directory) or, when None, the SQLite file
    in the archive root; None when disabled (``none``/``off``) or when there is neither."""
    if value is None:
        return os.fspath(archive) if archive is not None else None
    text = os.fspath(value)
    return None if text.strip().lower() in DISABLED else text


class CatalogueSink:
    """Applies catalogue writes on its own thread (see the module docstring).

    target: catalogue URL, `.sqlite` file or archive directory (`Catalogue.open`).
    archive_root: the archive the rows describe (paths stored relative to it).
    counters: a dict updated with `catalogue_written`, `catalogue_errors`, `catalogue_dropped` (e.g. the
        service's counters, so they reach its status).
    queue_size: most writes waiting; more are dropped and counted.
    hash_files: fill in the files' sha256 after each closed episode (when idle).
    sync_layout: an `archive.Layout` synced into the catalogue at start (None: no sync).
    name: the owner, for log lines.
    """

    def __init__(self, target: str | os.PathLike[str], *, archive_root: str | os.PathLike[str] | None = None,
                 counters: dict[str, int] | None = None, queue_size: int = 20000, hash_files: bool = True,
                 sync_layout: Any = None, name: str = "catalogue") -> None:
        self.target = os.fspath(target)
        self.archive_root = archive_root
        self.counters = counters if counters is not None else {}
        for k in ("catalogue_written", "catalogue_errors", "catalogue_dropped"):
            self.counters.setdefault(k, 0)
        self.queue_size = queue_size
        self.hash_files = hash_files
        self.sync_layout = sync_layout
        self.name = name
        self.catalogue: Catalogue | None = None
        self._jobs: deque[tuple[str, Any]] = deque()
        self._hashes: deque[dict[str, Any]] = deque(maxlen=1000)
        self._cond = threading.Condition()
        self._stopping = False
        self._busy = False
        self._thread: threading.Thread | None = None
        self._last_log = 0.0
        self._suppressed = 0
        self._retry_at = 0.0
        self._backoff = 1.0

    # ------------------------------------------------------------------ callers (any thread, never block)

    def closed(self, msg: Any) -> None:
        """A closed episode (`EpisodeClosed` or its dict; an inline trajectory is not kept)."""
        info = msg.model_dump(mode="json", exclude={"trajectory"}) if hasattr(msg, "model_dump") else \
            {k: v for k, v in dict(msg).items() if k != "trajectory"}
        self._put("closed", info)

    def announced(self, fleet: str, robot: str, episode: str) -> None:
        """One (re-)announcement of a closed episode."""
        self._put("announced", (fleet, robot, episode, time.time()))

    def score(self, result: Mapping[str, Any] | Any) -> None:
        """A score result (`ScoreResult` or its dict)."""
        self._put("score", result.model_dump(mode="json") if hasattr(result, "model_dump") else dict(result))

    def unscored(self, model_id: str, *, limit: int | None = None) -> list[EpisodeRow] | None:
        """Catalogued episodes without a result by `model_id`, oldest first (read on the caller's thread);
        None when the catalogue is not available (the caller walks the archive instead)."""
        cat = self.catalogue
        if cat is None:
            return None
        try:
            return cat.unscored(model_id, limit=limit)
        except CatalogueError as exc:
            self._failed("unscored", exc)
            return None

    def _put(self, kind: str, item: Any) -> None:
        with self._cond:
            if len(self._jobs) >= self.queue_size or self._stopping:
                self.counters["catalogue_dropped"] += 1
                self._report(f"catalogue queue full ({self.queue_size}): a {kind} write was dropped "
                             "(`socnav catalogue rebuild` restores it from the files)")
                return
            self._jobs.append((kind, item))
            self._cond.notify()

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> CatalogueSink:
        """Start the writer thread (it opens the catalogue)."""
        if self._thread is None:
            if self.sync_layout is not None:
                self._jobs.appendleft(("sync", self.sync_layout))
            self._thread = threading.Thread(target=self._run, name=f"socnav-{self.name}-catalogue", daemon=True)
            self._thread.start()
        return self

    def flush(self, timeout: float = 10.0) -> bool:
        """Wait until every write queued so far is applied (or failed); True if done within `timeout`."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._jobs or self._busy:
                left = deadline - time.monotonic()
                if left <= 0 or self._thread is None or not self._thread.is_alive():
                    return False
                self._cond.wait(min(left, 0.1))
        return True

    def stop(self, timeout: float = 10.0) -> None:
        """Apply what is queued (within `timeout`; file hashes are left to `sync`), then close."""
        self.flush(timeout)
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=max(1.0, timeout))
            self._thread = None
        if self.catalogue is not None:
            self.catalogue.close()
            self.catalogue = None

    # ------------------------------------------------------------------ writer thread

    def _run(self) -> None:
        while True:
            if self.catalogue is None and not self._stopping:
                self._open()  # at start, and again (with backoff) while it cannot be opened
            with self._cond:
                if not self._stopping and not self._jobs and not (self._hashes and self.catalogue):
                    self._cond.wait(1.0)
                    continue
                if self._stopping and (not self._jobs or self.catalogue is None):
                    self._cond.notify_all()
                    return
                if self._jobs:
                    kind, item = self._jobs[0]
                else:
                    kind, item = "hash", self._hashes.popleft()
                self._busy = True
            done = True
            try:
                done = self._apply(kind, item)
            finally:
                with self._cond:
                    self._busy = False
                    if kind != "hash" and self._jobs and done:
                        self._jobs.popleft()
                    self._cond.notify_all()
            if not done and not self._stopping:
                with self._cond:
                    self._cond.wait(min(1.0, max(0.0, self._retry_at - time.monotonic())))

    def _open(self) -> Catalogue | None:
        if self.catalogue is not None:
            return self.catalogue
        if time.monotonic() < self._retry_at:
            return None
        try:
            if "://" not in self.target and not self.target.endswith((".sqlite", ".sqlite3", ".db")):
                os.makedirs(self.target, exist_ok=True)  # an archive root that the first episode would create
            self.catalogue = Catalogue.open(self.target, archive_root=self.archive_root)
            self._backoff = 1.0
            log.info("%s: catalogue %s open", self.name, self.catalogue.url)
        except (CatalogueError, OSError) as exc:
            self._retry_at = time.monotonic() + self._backoff
            self._backoff = min(30.0, self._backoff * 2)
            self._failed("open", exc)
        return self.catalogue

    def _apply(self, kind: str, item: Any) -> bool:
        """Apply one job; False if the catalogue could not be opened (the job waits and is retried)."""
        cat = self._open()
        if cat is None:
            if len(self._jobs) > self.queue_size // 2 or self._stopping:  # a long outage: keep the newest
                self.counters["catalogue_dropped"] += 1
                return True
            return False
        try:
            if kind == "closed":
                cat.record_closed(item, hash_files=False)
                if self.hash_files:
                    self._hashes.append(item)
            elif kind == "hash":
                cat.record_closed(item, hash_files=True)
            elif kind == "announced":
                fleet, robot, episode, at = item
                cat.mark_announced(fleet, robot, episode, at=at)
            elif kind == "score":
                cat.record_score(item)
            elif kind == "sync":
                rep = cat.sync(item, hash_files=False)
                if rep.added or rep.removed or rep.scores:
                    log.info("%s: catalogue synced with the archive: %d added, %d updated, %d removed, %d "
                             "score(s)", self.name, rep.added, rep.updated, rep.removed, rep.scores)
            self.counters["catalogue_written"] += 1
        except (CatalogueError, OSError, ValueError, KeyError, TypeError) as exc:
            self._failed(kind, exc)
            if isinstance(exc, CatalogueError) and self.dialect_lost(exc):
                self._drop_connection()
        return True

    @staticmethod
    def dialect_lost(exc: Exception) -> bool:
        """Whether the failure looks like a lost server (then the engine is re-created on the next job)."""
        text = str(exc).lower()
        return any(w in text for w in ("operationalerror", "connection", "server closed", "terminating"))

    def _drop_connection(self) -> None:
        cat, self.catalogue = self.catalogue, None
        if cat is not None:
            try:
                cat.close()
            except Exception:  # already broken
                pass
        self._retry_at = time.monotonic() + self._backoff
        self._backoff = min(30.0, self._backoff * 2)

    def _failed(self, what: str, exc: Exception) -> None:
        self.counters["catalogue_errors"] += 1
        self._report(f"catalogue {what} failed: {exc}")

    def _report(self, text: str) -> None:
        now = time.monotonic()
        if now - self._last_log >= 10.0:
            more = f" ({self._suppressed} more catalogue problem(s) since the last report)" if self._suppressed else ""
            log.warning("%s: %s%s", self.name, text, more)
            self._last_log, self._suppressed = now, 0
        else:
            self._suppressed += 1
