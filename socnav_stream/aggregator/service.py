"""The aggregator on Zenoh. Callbacks only enqueue; one processing thread parses, assembles and writes.

The bounded queue is the back-pressure point: with `on_full="drop"` (default) a sample that finds it
full is dropped and reported (counter + one error record per second), with `"block"` the Zenoh callback
waits, which slows the sender instead. Its depth is published in the status message every second.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections.abc import Sequence
from typing import Any

from socnav_stream.aggregator.assembly import Rules
from socnav_stream.aggregator.core import Aggregator
from socnav_stream.bus.session import undeclare_all
from socnav_stream.wire import keys
from socnav_stream.wire.codec import encode
from socnav_stream.wire.messages import ErrorRecord, ServiceStatus

log = logging.getLogger("socnav.aggregator")
STATUS_INTERVAL = 1.0
_WANTED = frozenset((*keys.STREAMS, "score"))
TICK = 0.05


def _fleet_of(key_expr: str) -> str:
    parts = key_expr.split("/")
    return parts[1] if len(parts) > 2 and parts[0] == keys.ROOT and parts[1] != "**" else "*"


class AggregatorService:
    def __init__(self, session: Any, archive: str | os.PathLike[str], *, key_exprs: Sequence[str] = ("socnav/**",),
                 rules: Rules | None = None, ident: str | None = None, queue_size: int = 20000,
                 on_full: str = "drop") -> None:
        self.session = session
        self.key_exprs = list(key_exprs)
        self.ident = ident or f"agg-{os.getpid()}"
        keys.check_id(self.ident, "aggregator id")
        self._jobs: queue.Queue[Any] = queue.Queue()
        self.core = Aggregator(archive, self._publish, rules=rules or Rules(), source=self.ident,
                               defer=self._jobs.put)
        self.queue: queue.Queue[tuple[Any, ...]] = queue.Queue(maxsize=queue_size)
        self.on_full = on_full
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._decls: list[Any] = []
        self._known: set[tuple[str, str]] = set()
        self._dropped_reported = 0.0
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ zenoh side (callbacks enqueue only)

    def _put(self, item: tuple[Any, ...]) -> None:
        if self.on_full == "block":
            self.queue.put(item)
            return
        try:
            self.queue.put_nowait(item)
        except queue.Full:
            with self._lock:
                self.core.counters["queue_dropped"] += 1

    def _on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        if key.rsplit("/", 1)[-1] not in _WANTED:  # errors, announcements, status: not ours to ingest
            return
        self._put(("sample", key, sample.payload.to_bytes(), time.monotonic(), time.time_ns()))

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        parts = str(sample.key_expr).split("/")
        if len(parts) == 5:
            self._put(("lost" if sample.kind == zenoh.SampleKind.DELETE else "alive", parts[3], parts[4],
                       time.monotonic()))

    def _on_query(self, query: Any) -> None:
        self._put(("query", query))

    def _publish(self, key: str, payload: bytes) -> None:
        try:
            self.session.put(key, payload)
        except Exception as exc:  # a closed session during shutdown
            log.debug("publish to %s failed: %s", key, exc)

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> AggregatorService:
        recovered = self.core.recover()
        if recovered:
            log.info("recovered %d interrupted episode(s)", len(recovered))
        for kx in self.key_exprs:
            self._decls.append(self.session.declare_subscriber(kx, self._on_sample))
            fleet = _fleet_of(kx)
            self._decls.append(self.session.declare_queryable(f"{keys.ROOT}/{fleet}/*/episodes/*/trajectory",
                                                              self._on_query))
        self._decls.append(self.session.liveliness().declare_subscriber(keys.alive("robot", "**"), self._on_alive))
        self._decls.append(self.session.liveliness().declare_token(keys.alive("aggregator", self.ident)))
        self._thread = threading.Thread(target=self._run, name=f"socnav-{self.ident}", daemon=True)
        self._thread.start()
        self._maint = threading.Thread(target=self._maintain, name=f"socnav-{self.ident}-archive", daemon=True)
        self._maint.start()
        threading.Thread(target=self._fetch_latched, args=(None,), daemon=True).start()
        return self

    def _maintain(self) -> None:
        """Slow archive upkeep (adding scores to finished MCAP files) off the ingest thread."""
        while True:
            job = self._jobs.get()
            if job is None:
                return
            try:
                job()
            except Exception:
                log.exception("archive maintenance failed")

    def close_open(self, reason: str = "shutdown") -> threading.Event:
        """Close every open episode (on the processing thread, after everything already queued) but keep
        serving, e.g. to record their scores. The returned event is set once it is done."""
        done = threading.Event()
        self.queue.put(("close-all", reason, done))
        return done

    def _fetch_latched(self, robot: tuple[str, str] | None) -> None:
        """Ask producers' queryables for their latest env and task (late join)."""
        selectors = ([keys.stream(robot[0], robot[1], s) for s in ("env", "task")] if robot else
                     [f"{keys.ROOT}/{_fleet_of(kx)}/*/{s}" for kx in self.key_exprs for s in ("env", "task")])
        for sel in selectors:
            try:
                for reply in self.session.get(sel, timeout=2.0):
                    if reply.ok is not None:
                        self._put(("latched", str(reply.ok.key_expr), reply.ok.payload.to_bytes(),
                                   time.monotonic(), time.time_ns()))
            except Exception as exc:
                log.debug("latched query %s failed: %s", sel, exc)

    def stop(self, reason: str = "shutdown") -> None:
        undeclare_all(self._decls)
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
        self._drain()
        self.core.shutdown(reason)
        self._status()
        if getattr(self, "_maint", None) is not None:
            self._jobs.put(None)
            self._maint.join(timeout=120)

    def __enter__(self) -> AggregatorService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ processing thread

    def _run(self) -> None:
        last_tick = last_status = time.monotonic()
        while not self._stop.is_set():
            try:
                item = self.queue.get(timeout=TICK)
            except queue.Empty:
                item = None
            if item is not None:
                self._handle(item)
            now = time.monotonic()
            if now - last_tick >= TICK:
                self._safe(self.core.tick, now)
                last_tick = now
                self._report_drops(now)
            if now - last_status >= STATUS_INTERVAL:
                self._status()
                last_status = now

    def _drain(self) -> None:
        while True:
            try:
                self._handle(self.queue.get_nowait())
            except queue.Empty:
                return

    def _safe(self, fn: Any, *args: Any) -> None:
        try:
            fn(*args)
        except Exception:  # a bug must not stop the service: log it and go on with the next sample
            log.exception("internal error in the aggregator")

    def _handle(self, item: tuple[Any, ...]) -> None:
        kind = item[0]
        if kind in ("sample", "latched"):
            _, key, payload, rx, rx_ns = item
            parsed = keys.parse(key)
            if parsed is not None and parsed.kind == "score":
                self._safe(self.core.record_score, payload)
                return
            self._safe(self.core.handle_sample, key, payload, rx, rx_ns, kind == "latched")
            if parsed is not None and kind == "sample" and (parsed.fleet, parsed.robot) not in self._known:
                self._known.add((parsed.fleet, parsed.robot))
                state = self.core.robots.get((parsed.fleet, parsed.robot))
                if state is not None and state.env is None:
                    threading.Thread(target=self._fetch_latched, args=((parsed.fleet, parsed.robot),),
                                     daemon=True).start()
        elif kind == "close-all":
            self._safe(self.core.shutdown, item[1])
            item[2].set()
        elif kind == "lost":
            self._safe(self.core.robot_lost, item[1], item[2], item[3])
        elif kind == "alive":
            self._safe(self.core.robot_alive, item[1], item[2])
        elif kind == "query":
            self._safe(self._answer, item[1])

    def _answer(self, query: Any) -> None:
        with query:
            parsed = keys.parse(str(query.key_expr))
            if parsed is None or parsed.episode is None:
                return
            path = self.core.closed_index.get((parsed.fleet, parsed.robot, parsed.episode))
            if path is not None and path.exists():
                query.reply(keys.trajectory(parsed.fleet, parsed.robot, parsed.episode), path.read_bytes())

    def _report_drops(self, now: float) -> None:
        dropped = self.core.counters["queue_dropped"]
        if dropped and now - self._dropped_reported >= 1.0 and dropped != getattr(self, "_last_dropped", 0):
            self._last_dropped = dropped
            self._dropped_reported = now
            rec = ErrorRecord(fleet=None, robot=None, key=",".join(self.key_exprs), kind="queue-full",
                              reason=f"ingest queue full ({self.queue.maxsize}); {dropped} samples dropped so far",
                              received_at=time.time(), source=self.ident)
            log.warning("%s", rec.reason)
            self._publish(keys.SERVICE_ERRORS, encode(rec))

    def status(self) -> ServiceStatus:
        return ServiceStatus(role="aggregator", id=self.ident, t=time.time(), queue_depth=self.queue.qsize(),
                             queue_capacity=self.queue.maxsize, open_episodes=self.core.open_episodes(),
                             counters=dict(self.core.counters), keys=",".join(self.key_exprs))

    def _status(self) -> None:
        self._publish(keys.status("aggregator", self.ident), encode(self.status()))
