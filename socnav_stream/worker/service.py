"""The scoring worker on Zenoh: a `BusService` that wires `worker.core.ScoringCore` to the bus.

Subscriptions (all on the priority queue; callbacks only enqueue bytes): closed-episode announcements,
published scores (so nothing another worker scored is scored again), and — for failover by rendezvous
hashing — the other workers' liveliness tokens. Trajectories not carried inline and not in this worker's
own archive are fetched from the aggregator's ``.../episodes/<episode>/trajectory`` queryable with a short
timeout. With an archive, the worker catches up on unscored episodes of its own at start and every
`rescan_interval` seconds while it runs (idempotently: records are checked first).

Static ``shard=(K, N)`` with N > 1 keeps the old fixed split (no failover); otherwise (default) the owner of
each episode is chosen among the live workers of the same *group* (`worker.assign.Rendezvous`): workers with
the same key expressions, each announcing itself with a second token
``socnav/alive/worker-group/<hash of its key expressions>/<id>``. So a worker of fleet A never leaves an
episode to a worker that does not receive fleet A. Workers meant to share the work need the same `--keys`.

Catalogue: with `catalogue`, every result the worker records goes into it too (off the processing thread,
`catalogue.sink.CatalogueSink`), and the periodic catch-up asks it for the episodes without a result by
the active model instead of walking the whole archive.

Model hot swap (`model_dir`): a `worker.models.ModelWatcher` polls the directory (every `model_poll` s)
and loads and validates a new or changed ``.onnx`` off the processing thread; the switch itself happens
on the processing thread between batches (`ScoringCore.switch`). The new model id is announced in the
status heartbeat (`model`), in a log line and on ``socnav/@models/<worker id>`` (JSON: worker, model_id,
sha256, file, switched_at); the new model's backlog is caught up at once (rule on re-announcements: see
`worker.core`). A broken file is reported (an error record of kind ``model`` on ``socnav/@svc/errors`` and
a log line) and the active model keeps scoring.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from socnav_stream.archive import Layout, ScoreStore
from socnav_stream.bus import keyexpr
from socnav_stream.bus.service import BusService, Inbound
from socnav_stream.catalogue.sink import CatalogueSink
from socnav_stream.sn26.scorer import Scorer
from socnav_stream.wire import keys
from socnav_stream.wire.codec import encode
from socnav_stream.wire.messages import ErrorRecord, ServiceStatus
from socnav_stream.worker.assign import Rendezvous, StaticShard, in_shard, parse_shard
from socnav_stream.worker.core import ScoringCore
from socnav_stream.worker.models import ModelWatcher, file_sha256
from socnav_stream.worker.provisional import ProvisionalService

__all__ = ["WorkerService", "group_of", "in_shard", "models_key", "parse_shard"]
GROUPS = keys.alive("worker-group")
log = logging.getLogger("socnav.worker")


def models_key(ident: str) -> str:
    """Where a worker announces its active model: ``socnav/@models/<worker id>``."""
    return f"{keys.ROOT}/@models/{ident}"


def group_of(key_exprs: Sequence[str]) -> str:
    """The group id of workers with these key expressions (same set, same group)."""
    return hashlib.blake2b(",".join(sorted(set(key_exprs))).encode(), digest_size=6).hexdigest()


def _narrow(kx: str, leaf: str) -> str:
    """`socnav/fleetA/**` → `socnav/fleetA/*/episodes/*/<leaf>` (fleet and robot chunks kept)."""
    parts = kx.split("/")
    fleet = parts[1] if len(parts) > 2 and parts[1] != "**" else "*"
    robot = parts[2] if len(parts) > 3 and parts[2] != "**" else "*"
    return keys.episode_key(fleet, robot, "*", leaf)


class WorkerService(BusService):
    """Scores closed episodes announced on the bus and publishes `ScoreResult`s.

    session: an open Zenoh session.
    scorer: the SN26 scorer.
    key_exprs: which fleets/robots to score, e.g. ``("socnav/fleetA/**",)``.
    shard: static (K, N) shard; None or N == 1: rendezvous over live workers (failover).
    archive: this worker's archive root: trajectories are read from it, score records written to it, and
        unscored episodes caught up on (at start and every `rescan_interval` s).
    ident: worker id (default ``worker-<pid>``).
    max_batch: most episodes per `score_many` call.
    queue_size: capacity of the inbox.
    fetch_timeout: seconds to wait for the aggregator's trajectory queryable.
    rescan_interval: seconds between archive catch-up scans (0: only at start).
    join_grace: seconds a newly started worker holds episodes it owns, while the others learn of it.
    publish_status: publish `status()` every second.
    catalogue: catalogue URL, `.sqlite` file or archive directory (None: no catalogue).
    model_dir: directory watched for new models (None: no hot swap).
    model_poll: seconds between polls of `model_dir`.
    context_table: the context table for every model (None: each model's recorded table, else the
        current scorer's).
    provisional: run the provisional stage beside the worker (`worker.provisional.ProvisionalService`:
        provisional scores of open episodes from the aggregator's frame deltas), on its own thread.
    """

    def __init__(self, session: Any, scorer: Scorer, *, key_exprs: Sequence[str] = ("socnav/**",),
                 shard: tuple[int, int] | None = None, archive: str | os.PathLike[str] | None = None,
                 ident: str | None = None, max_batch: int = 32, queue_size: int = 10000, fetch_timeout: float = 2.0,
                 rescan_interval: float = 15.0, join_grace: float = 2.0, publish_status: bool = True,
                 catalogue: str | os.PathLike[str] | None = None, model_dir: str | os.PathLike[str] | None = None,
                 model_poll: float = 1.0, context_table: Any = None, provisional: bool = True) -> None:
        ident = keys.check_id(ident or f"worker-{os.getpid()}", "worker id")
        self.key_exprs = tuple(keyexpr.check(k) for k in key_exprs)
        self.shard = shard if shard is not None and shard[1] > 1 else None
        assign = StaticShard(ident, self.shard) if self.shard else Rendezvous(ident, join_grace=join_grace)
        self.archive = Layout(archive) if archive else None
        self._closed_patterns = sorted({_narrow(k, "closed") for k in self.key_exprs})
        counters: dict[str, int] = {}
        self.catalogue = CatalogueSink(catalogue, archive_root=archive, counters=counters, name=ident) \
            if catalogue is not None else None
        self.core = ScoringCore(scorer, self.publish, ident=ident, fetch=self._fetch,
                                scores=ScoreStore(self.archive) if self.archive else None, assign=assign,
                                wanted=self._wanted, max_batch=max_batch, catalogue=self.catalogue)
        self.core.counters.update(counters)
        if self.catalogue is not None:
            self.catalogue.counters = self.core.counters
        self.core.counters.update({"model_errors": 0})
        super().__init__(session, role="worker", ident=ident, priority_size=queue_size, bulk_size=1,
                         max_batch=max(max_batch, 64), publish_status=publish_status, counters=self.core.counters)
        self.scorer = scorer
        self.fetch_timeout = fetch_timeout
        self.rescan_interval = rescan_interval
        self.status_keys = ",".join(self.key_exprs)
        self.group = group_of(self.key_exprs)
        self._next_scan: float | None = None
        self._scan_all = False
        self.context_table = context_table
        self.idle = threading.Event()  # set while no announcement waits to be scored (the provisional stage yields)
        self.idle.set()
        self.provisional = ProvisionalService(session, lambda: self.scorer, key_exprs=self.key_exprs,
                                              ident=f"{ident[:59]}-prov", owner=assign.owner, me=ident,
                                              subscribe_closed=False, idle=self.idle) \
            if provisional else None
        self.model_sha: str | None = None
        self.model_file: str | None = str(getattr(scorer, "path", "")) or None
        self.watcher: ModelWatcher | None = None
        if model_dir is not None:
            self.model_sha = file_sha256(scorer.path)
            self.watcher = ModelWatcher(model_dir, load=self._load_model, on_ready=self._model_ready,
                                        on_error=self._model_error, active=self._active_model, interval=model_poll)

    # ------------------------------------------------------------------ bus side

    def on_start(self) -> None:
        if self.catalogue is not None:
            self.catalogue.start()
        enqueue = self.sample_callback("closed", priority=True)
        idle, prov = self.idle, self.provisional

        def on_closed(sample: Any) -> None:  # the Zenoh callback: O(1), as every callback
            idle.clear()
            if prov is not None:
                prov.closed_seen(str(sample.key_expr))
            enqueue(sample)

        for pattern in self._closed_patterns:
            self.declare(self.session.declare_subscriber(pattern, on_closed))
        for pattern in sorted({_narrow(k, "score") for k in self.key_exprs}):
            self.subscribe(pattern, "score", priority=True)
        if isinstance(self.core.assign, Rendezvous):
            members = f"{GROUPS}/{self.group}/*"
            others = [w for w in (self._worker_of(k) for k in self.alive_tokens(members, 1.0)) if w and w != self.ident]
            for w in others:
                self.core.member_alive(w)
            if not others:  # nobody else to race with: no join grace needed
                self.core.assign.settles_at = self.core.assign.clock()
            self.watch_liveliness(members, "worker-alive", "worker-lost")
        self._announce_model()
        if self.watcher is not None:
            self.watcher.start()
        if self.provisional is not None:
            self.provisional.start()

    def on_stop(self) -> None:
        if self.provisional is not None:
            self.provisional.stop()
        if self.watcher is not None:
            self.watcher.stop()
        if self.catalogue is not None:
            self.catalogue.stop()

    # ------------------------------------------------------------------ model hot swap (watcher thread)

    def _active_model(self) -> tuple[str, str | None]:
        return self.core.model_id, self.model_sha

    def _load_model(self, path: Path) -> Scorer:
        current = self.scorer
        scorer = Scorer(path, threads=current.threads, context_table=self.context_table,
                        quantiser=current.quantiser, max_batch=current.max_batch)
        if scorer.context_table is None:
            scorer.context_table = scorer.info.table() or current.context_table
        return scorer

    def _model_ready(self, scorer: Scorer, path: Path, sha: str) -> None:
        log.info("%s: model %s from %s loaded and validated; switching after the current batch", self.ident,
                 scorer.info.model_id, path)
        self.post("model", (scorer, str(path), sha))

    def _model_error(self, path: Path, reason: str) -> None:
        self.core.counters["model_errors"] += 1
        log.error("%s: model file %s refused, still scoring with %s: %s", self.ident, path, self.core.model_id,
                  reason)
        rec = ErrorRecord(key=str(path)[:500], kind="model", reason=f"model refused: {reason}"[:2000],
                          received_at=time.time(), source=self.ident)
        self.publish(keys.SERVICE_ERRORS, encode(rec))

    def _announce_model(self) -> None:
        body = {"worker": self.ident, "model_id": self.core.model_id, "sha256": self.model_sha,
                "file": self.model_file, "switched_at": time.time(),
                "switches": self.core.counters.get("model_switches", 0)}
        self.publish(models_key(self.ident), json.dumps(body).encode())

    def token_keys(self) -> list[str]:
        extra = [f"{GROUPS}/{self.group}/{self.ident}"] if isinstance(self.core.assign, Rendezvous) else []
        return [*super().token_keys(), *extra]

    def _fetch(self, fleet: str, robot: str, episode: str) -> bytes | None:
        replies = self.get(keys.trajectory(fleet, robot, episode), timeout=self.fetch_timeout)
        return replies[0][1] if replies else None

    def _wanted(self, fleet: str, robot: str, episode: str) -> bool:
        key = keys.closed(fleet, robot, episode)
        return any(keyexpr.includes(p, key) for p in self._closed_patterns)

    @staticmethod
    def _worker_of(key: str) -> str | None:
        """The worker id of a group token key ``socnav/alive/worker-group/<group>/<id>``."""
        parts = key.split("/")
        return parts[4] if len(parts) == 5 and keys.is_id(parts[4]) else None

    # ------------------------------------------------------------------ processing thread

    def handle_batch(self, batch: Sequence[Inbound]) -> None:
        for item in batch:
            self._safe(self._handle_one, item)
        self._safe(self.core.run)
        if not self.core.queue and not self.queue_depth("priority"):
            self.idle.set()

    def _handle_one(self, item: Inbound) -> None:
        if item.kind == "closed":
            self.core.offer(item.key, item.payload, item.rx)
        elif item.kind == "model":
            scorer, path, sha = item.extra
            old = self.core.switch(scorer)
            self.scorer, self.model_sha, self.model_file = scorer, sha, path
            log.info("%s: now scoring with model %s (was %s, file %s); catching up its backlog", self.ident,
                     self.core.model_id, old, path)
            self._announce_model()
            self.rescan(all_ages=True)
        elif item.kind == "score":
            self.core.seen_score(item.key, item.payload)
        elif item.kind in ("worker-alive", "worker-lost"):
            ident = self._worker_of(item.key)
            if ident is not None and ident != self.ident:
                if item.kind == "worker-alive":
                    self.core.member_alive(ident)
                else:
                    self.core.member_lost(ident)

    def tick(self, now: float) -> None:
        if self.core.more_to_catch_up and not self.core.backlog:  # a catalogue backlog read in pages
            self.core.more_to_catch_up = False
            self._next_scan = min(self._next_scan or 0.0, now)
        if self._next_scan is None or (self.rescan_interval > 0 and now >= self._next_scan):
            first = self._next_scan is None or self._scan_all
            self._next_scan, self._scan_all = now + self.rescan_interval, False
            if first:  # at start or after a model switch: everything unscored, however recent (an episode
                # just scored by the previous model gets no further announcement)
                saved, self.core.catch_up_min_age = self.core.catch_up_min_age, 0.0
                try:
                    self._safe(self.core.catch_up)
                finally:
                    self.core.catch_up_min_age = saved
            else:
                self._safe(self.core.catch_up)
            self.core.expire()
        self._safe(self.core.run)
        if not self.core.queue and not self.queue_depth("priority"):
            self.idle.set()  # also after a dropped announcement: the provisional stage never waits for nothing

    def rescan(self, all_ages: bool = False) -> None:
        """Make the processing thread scan the archive for unscored episodes at its next tick (all_ages:
        also those closed just now)."""
        self._next_scan = 0.0
        self._scan_all = self._scan_all or all_ages

    def status(self) -> ServiceStatus:
        st = super().status()
        return st.model_copy(update={"queue_depth": st.queue_depth + self.core.waiting, "lag_s": self.core.last_lag,
                                     "shard": self.core.assign.describe(), "model": self.core.model_id,
                                     "queue_capacity": self.queue_capacity("priority")})
