"""The scoring worker: closed-episode announcements in, SN26 score results out.

* Sharding: worker K of N takes the episodes whose crc32("fleet/robot/episode") % N == K, so several
  workers split the load with no coordination and no overlap.
* Batching: whatever is waiting (up to `max_batch`) is scored in one `score_many` call.
* Idempotency: a result is identified by (fleet, robot, episode, model id); the worker scores each
  identity once per process, and on start it catches up on archived episodes of its shard that have
  no score file for its model yet. Re-scoring the same episode with the same model gives the same
  record, so a duplicate announcement never produces a different or a second result.
* Results are recorded in the archive by the aggregator that owns it (from the published result); the
  worker records them itself only for episodes it catches up on, when no aggregator may be listening.
* The trajectory comes inline in the announcement, from the archive path when it is readable here, or
  by querying the aggregator's `.../episodes/<episode>/trajectory` queryable.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
import zlib
from pathlib import Path
from typing import Any

from socnav_stream.archive import iter_episodes, record_score, score_path
from socnav_stream.bus.session import undeclare_all
from socnav_stream.errors import SocnavError
from socnav_stream.sn26.scorer import Scorer
from socnav_stream.spec.reading import parse_trajectory, read_trajectory
from socnav_stream.wire import keys
from socnav_stream.wire.codec import Rejection, decode, encode
from socnav_stream.wire.messages import ArchivePaths, EpisodeClosed, ErrorRecord, ScoreResult, ServiceStatus

log = logging.getLogger("socnav.worker")


def in_shard(fleet: str, robot: str, episode: str, shard: tuple[int, int]) -> bool:
    k, n = shard
    return n <= 1 or zlib.crc32(f"{fleet}/{robot}/{episode}".encode()) % n == k


def parse_shard(text: str) -> tuple[int, int]:
    try:
        k, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise SocnavError(f"shard {text!r} must look like K/N, e.g. 0/2") from None
    if n < 1 or not 0 <= k < n:
        raise SocnavError(f"shard {text!r}: need 0 <= K < N")
    return k, n


class WorkerService:
    def __init__(self, session: Any, scorer: Scorer, *, key_exprs: tuple[str, ...] = ("socnav/**",),
                 shard: tuple[int, int] = (0, 1), archive: str | os.PathLike[str] | None = None,
                 ident: str | None = None, max_batch: int = 32, queue_size: int = 10000) -> None:
        self.session = session
        self.scorer = scorer
        self.key_exprs = key_exprs
        self.shard = shard
        self.archive = Path(archive) if archive else None
        self.ident = keys.check_id(ident or f"worker-{os.getpid()}", "worker id")
        self.max_batch = max_batch
        self.queue: queue.Queue[EpisodeClosed] = queue.Queue(maxsize=queue_size)
        self.done: set[tuple[str, str, str, str]] = set()
        self.counters = {"scored": 0, "failed": 0, "duplicates": 0, "other_shard": 0, "caught_up": 0,
                         "queue_dropped": 0}
        self.last_lag: float | None = None
        self._stop = threading.Event()
        self._decls: list[Any] = []
        self._thread: threading.Thread | None = None

    def _closed_pattern(self, kx: str) -> str:
        parts = kx.split("/")
        fleet = parts[1] if len(parts) > 2 and parts[1] != "**" else "*"
        return keys.closed(fleet, "*", "*")

    def _on_closed(self, sample: Any) -> None:
        try:
            msg = decode(EpisodeClosed, sample.payload.to_bytes(), 64 << 20)
        except Rejection as rej:
            log.warning("ignored malformed announcement on %s: %s", sample.key_expr, rej)
            return
        try:
            self.queue.put_nowait(msg)
        except queue.Full:
            self.counters["queue_dropped"] += 1

    def start(self) -> WorkerService:
        for kx in self.key_exprs:
            self._decls.append(self.session.declare_subscriber(self._closed_pattern(kx), self._on_closed))
        self._decls.append(self.session.liveliness().declare_token(keys.alive("worker", self.ident)))
        self._thread = threading.Thread(target=self._run, name=f"socnav-{self.ident}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        undeclare_all(self._decls)
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=60)

    def __enter__(self) -> WorkerService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ catch-up

    def catch_up(self) -> int:
        """Score archived episodes of this shard that have no result for this model. Returns how many."""
        if self.archive is None or not self.archive.is_dir():
            return 0
        mid = self.scorer.info.model_id
        pending = []
        for path in iter_episodes(self.archive):
            fleet, robot = path.parent.parent.parent.name, path.parent.parent.name
            episode = path.stem
            if not in_shard(fleet, robot, episode, self.shard) or score_path(path, mid).exists():
                continue
            paths = ArchivePaths(mcap=str(path.with_suffix(".mcap")), trajectory=str(path))
            pending.append(EpisodeClosed(fleet=fleet, robot=robot, episode=episode, reason="catch-up", t_start=0.0,
                                         t_end=0.0, frames=0, samples={}, archive=paths))
        for i in range(0, len(pending), self.max_batch):
            self._score_batch(pending[i:i + self.max_batch], catch_up=True)
        self.counters["caught_up"] += len(pending)
        return len(pending)

    # ------------------------------------------------------------------ processing

    def _run(self) -> None:
        try:
            self.catch_up()
        except Exception:
            log.exception("catch-up failed")
        last_status = 0.0
        while not self._stop.is_set():
            batch: list[EpisodeClosed] = []
            try:
                batch.append(self.queue.get(timeout=0.05))
                while len(batch) < self.max_batch:
                    batch.append(self.queue.get_nowait())
            except queue.Empty:
                pass
            if batch:
                try:
                    self._score_batch(batch)
                except Exception:
                    log.exception("scoring batch failed")
            now = time.monotonic()
            if now - last_status >= 1.0:
                self._publish(keys.status("worker", self.ident), encode(self.status()))
                last_status = now
        # drain what arrived before stop, so nothing announced is left unscored
        rest: list[EpisodeClosed] = []
        while True:
            try:
                rest.append(self.queue.get_nowait())
            except queue.Empty:
                break
        for i in range(0, len(rest), self.max_batch):
            self._score_batch(rest[i:i + self.max_batch])

    def _trajectory(self, msg: EpisodeClosed) -> Any:
        if msg.trajectory is not None:
            traj, issues = parse_trajectory(msg.trajectory, copy_input=False)  # the dict is ours: no copy
            if traj is None:
                errors = "; ".join(i.format() for i in issues if i.severity == "error")[:500]
                raise SocnavError(f"announced trajectory is invalid: {errors}")
            return traj
        if msg.archive is not None and Path(msg.archive.trajectory).is_file():
            return read_trajectory(msg.archive.trajectory)
        for reply in self.session.get(keys.trajectory(msg.fleet, msg.robot, msg.episode), timeout=5.0):
            if reply.ok is not None:
                return read_trajectory(json.loads(reply.ok.payload.to_bytes()))
        raise SocnavError(f"trajectory of {msg.fleet}/{msg.robot}/{msg.episode} is not available")

    def _score_batch(self, batch: list[EpisodeClosed], catch_up: bool = False) -> None:
        mid = self.scorer.info.model_id
        todo, trajs, ctxs = [], [], []
        t0 = time.perf_counter()
        for msg in batch:
            ident = (msg.fleet, msg.robot, msg.episode, mid)
            if not in_shard(msg.fleet, msg.robot, msg.episode, self.shard):
                self.counters["other_shard"] += 1
                continue
            if ident in self.done:
                self.counters["duplicates"] += 1
                continue
            try:
                traj = self._trajectory(msg)
            except SocnavError as exc:
                self._fail(msg, str(exc))
                continue
            values = getattr(traj, "context_values", None) or msg.context_values
            todo.append(msg)
            trajs.append(traj)
            ctxs.append([float(v) for v in values] if values else None)
        if not todo:
            return
        t1 = time.perf_counter()
        results = self.scorer.score_many(list(zip(trajs, ctxs, strict=True)), names=[m.episode for m in todo])
        t2 = time.perf_counter()
        for msg, res in zip(todo, results, strict=True):
            now = time.time()
            out = ScoreResult(
                fleet=msg.fleet, robot=msg.robot, episode=msg.episode, model_id=res.model_id, flavour=res.flavour,
                training_data=res.training_data, feature_mode=res.feature_mode, score=res.value, error=res.error,
                steps=res.steps, context=res.context.as_dict() if res.context else None,
                metrics={k: (v if v == v and abs(v) != float("inf") else None) for k, v in res.metrics.items()},
                reason=msg.reason, closed_at=msg.closed_at, scored_at=now, worker=self.ident,
                timings_ms={"prepare": (t1 - t0) * 1e3 / len(todo), "score_batch": (t2 - t1) * 1e3,
                            "batch": float(len(todo))})
            self.done.add((msg.fleet, msg.robot, msg.episode, res.model_id))
            if res.error:
                self.counters["failed"] += 1
                self._error(msg, res.error)
            else:
                self.counters["scored"] += 1
            if msg.closed_at:
                self.last_lag = now - msg.closed_at
            payload = encode(out)
            self._publish(keys.score(msg.fleet, msg.robot, msg.episode), payload)
            if catch_up and msg.archive is not None:
                try:
                    record_score(Path(msg.archive.trajectory), out.model_dump(mode="json"))
                except OSError as exc:
                    log.warning("could not record the score of %s in the archive: %s", msg.episode, exc)

    def _fail(self, msg: EpisodeClosed, reason: str) -> None:
        self.counters["failed"] += 1
        self._error(msg, reason)

    def _error(self, msg: EpisodeClosed, reason: str) -> None:
        log.warning("episode %s/%s/%s not scored: %s", msg.fleet, msg.robot, msg.episode, reason)
        rec = ErrorRecord(fleet=msg.fleet, robot=msg.robot, key=keys.closed(msg.fleet, msg.robot, msg.episode),
                          kind="scoring", reason=reason, received_at=time.time(), source=self.ident)
        self._publish(keys.errors(msg.fleet, msg.robot), encode(rec))

    def _publish(self, key: str, payload: bytes) -> None:
        try:
            self.session.put(key, payload)
        except Exception as exc:
            log.debug("publish to %s failed: %s", key, exc)

    def status(self) -> ServiceStatus:
        return ServiceStatus(role="worker", id=self.ident, t=time.time(), queue_depth=self.queue.qsize(),
                             queue_capacity=self.queue.maxsize, counters=dict(self.counters), lag_s=self.last_lag,
                             shard=f"{self.shard[0]}/{self.shard[1]}",
                             keys=",".join(self.key_exprs))
