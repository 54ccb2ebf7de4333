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
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from typing import Any

from socnav_stream.archive import Layout, ScoreStore
from socnav_stream.bus import keyexpr
from socnav_stream.bus.service import BusService, Inbound
from socnav_stream.sn26.scorer import Scorer
from socnav_stream.wire import keys
from socnav_stream.wire.messages import ServiceStatus
from socnav_stream.worker.assign import Rendezvous, StaticShard, in_shard, parse_shard
from socnav_stream.worker.core import ScoringCore

__all__ = ["WorkerService", "group_of", "in_shard", "parse_shard"]
GROUPS = keys.alive("worker-group")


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
    """

    def __init__(self, session: Any, scorer: Scorer, *, key_exprs: Sequence[str] = ("socnav/**",),
                 shard: tuple[int, int] | None = None, archive: str | os.PathLike[str] | None = None,
                 ident: str | None = None, max_batch: int = 32, queue_size: int = 10000, fetch_timeout: float = 2.0,
                 rescan_interval: float = 15.0, join_grace: float = 2.0, publish_status: bool = True) -> None:
        ident = keys.check_id(ident or f"worker-{os.getpid()}", "worker id")
        self.key_exprs = tuple(keyexpr.check(k) for k in key_exprs)
        self.shard = shard if shard is not None and shard[1] > 1 else None
        assign = StaticShard(ident, self.shard) if self.shard else Rendezvous(ident, join_grace=join_grace)
        self.archive = Layout(archive) if archive else None
        self._closed_patterns = sorted({_narrow(k, "closed") for k in self.key_exprs})
        self.core = ScoringCore(scorer, self.publish, ident=ident, fetch=self._fetch,
                                scores=ScoreStore(self.archive) if self.archive else None, assign=assign,
                                wanted=self._wanted, max_batch=max_batch)
        super().__init__(session, role="worker", ident=ident, priority_size=queue_size, bulk_size=1,
                         max_batch=max(max_batch, 64), publish_status=publish_status, counters=self.core.counters)
        self.scorer = scorer
        self.fetch_timeout = fetch_timeout
        self.rescan_interval = rescan_interval
        self.status_keys = ",".join(self.key_exprs)
        self.group = group_of(self.key_exprs)
        self._next_scan: float | None = None

    # ------------------------------------------------------------------ bus side

    def on_start(self) -> None:
        for pattern in self._closed_patterns:
            self.subscribe(pattern, "closed", priority=True)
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

    def _handle_one(self, item: Inbound) -> None:
        if item.kind == "closed":
            self.core.offer(item.key, item.payload)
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
        if self._next_scan is None or (self.rescan_interval > 0 and now >= self._next_scan):
            first = self._next_scan is None
            self._next_scan = now + self.rescan_interval
            if first:  # at start: everything unscored, however recent (no announcement may come)
                saved, self.core.catch_up_min_age = self.core.catch_up_min_age, 0.0
                try:
                    self._safe(self.core.catch_up)
                finally:
                    self.core.catch_up_min_age = saved
            else:
                self._safe(self.core.catch_up)
            self.core.expire()
        self._safe(self.core.run)

    def rescan(self) -> None:
        """Make the processing thread scan the archive for unscored episodes at its next tick."""
        self._next_scan = 0.0

    def status(self) -> ServiceStatus:
        st = super().status()
        return st.model_copy(update={"queue_depth": st.queue_depth + self.core.waiting, "lag_s": self.core.last_lag,
                                     "shard": self.core.assign.describe(),
                                     "queue_capacity": self.queue_capacity("priority")})
