"""The aggregator on the bus: `BusService` wiring for the Zenoh-free `core.Aggregator`.

Callbacks only enqueue: robot/humans/objects samples go to the bulk queue; task, env, episode control,
scores, liveliness and trajectory queries to the priority queue, so a sample flood never drops a control
message. Priority items are applied in receive order relative to the samples: a control message waits
(never dropped) until every bulk sample received before it has been processed, so an `end` cannot
overtake the episode's last samples. Idle timeouts run at the processing position (the receive time of
the last bulk sample processed while the queue is not empty), so a lagging queue never closes live
episodes. Bulk-queue overflow is counted and reported as this aggregator's own drop (`queue-full`).
While this aggregator has no transport at all (`BusService.watch_link`: its router is down), idle and
robot-lost timeouts are suspended (at most `Rules.outage_grace` s) and restart on reconnection, so what the
producers' caches recover lands in its episodes (`link_downs` counts outages; status: `link_down`).

Start: subscribe (scores first), then resume the `.active` episodes of the previous run and queue
re-announcements of unscored ones. Stop: open episodes stay resumable (`.active`), unless
`close_on_exit` (then they close with reason `shutdown`). Closes are two-phase: the processing thread
commits (trajectory JSON) and announces; `CloseWorker`, one bounded thread, finishes each MCAP (phase B)
and is drained on stop.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Sequence
from typing import Any

from socnav_stream.aggregator.assembly import Rules
from socnav_stream.aggregator.core import Aggregator
from socnav_stream.bus.advanced import CausalOrder, fetch_cached, is_zenoh_session, own_index, read_order
from socnav_stream.bus.service import BusService, Inbound, Request
from socnav_stream.catalogue.sink import CatalogueSink
from socnav_stream.errors import BusError
from socnav_stream.wire import keys
from socnav_stream.wire.messages import EpisodeClosed, ServiceStatus

log = logging.getLogger("socnav.aggregator")
BULK = frozenset(("robot", "humans", "objects"))
PRIORITY = frozenset(("task", "env", "episode"))
_KNOWN = 50_000
_MAX_INSTANCES = 100_000  # producer instances remembered (as many sources as `CausalOrder` keeps)


class CloseWorker:
    """Phase B of episode closes (scene messages, MCAP summary, `.active` -> `.mcap`) on one bounded worker
    thread: the `closer` of the service's core. Jobs run in order; a full queue blocks the processing thread
    (back-pressure, nothing dropped); before `start` and after `stop` a job runs inline. `stop` drains it.

    size: jobs waiting at most; name: the thread's name."""

    def __init__(self, size: int = 32, name: str = "socnav-closer") -> None:
        self._jobs: queue.Queue[Callable[[], None] | None] = queue.Queue(maxsize=size)
        self._name = name
        self._thread: threading.Thread | None = None
        self.done = 0

    def start(self) -> CloseWorker:
        """Start the worker thread (once)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
            self._thread.start()
        return self

    def __call__(self, job: Callable[[], None]) -> None:
        if self._thread is None:
            job()
            return
        self._jobs.put(job)

    def depth(self) -> int:
        """Jobs waiting or running."""
        return self._jobs.unfinished_tasks

    def drain(self) -> None:
        """Wait until every job submitted so far has run."""
        self._jobs.join()

    def stop(self) -> None:
        """Run every queued job, then end the thread; later jobs run inline."""
        thread, self._thread = self._thread, None
        if thread is not None:
            self._jobs.put(None)
            thread.join()

    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            try:
                if job is None:
                    return
                job()
                self.done += 1
            except Exception:  # the core's own jobs report their failures; this is a last resort
                log.exception("close job failed")
            finally:
                self._jobs.task_done()


def _fleet_of(key_expr: str) -> str:
    parts = key_expr.split("/")
    return parts[1] if len(parts) > 2 and parts[0] == keys.ROOT and parts[1] != "**" else "*"


class AggregatorService(BusService):
    """The aggregator service.

    session: an open Zenoh session; archive: the archive directory; key_exprs: what to ingest (e.g.
    ``socnav/fleetA/**``); rules: episode rules and budgets; ident: aggregator id; queue_size: bulk queue
    capacity; on_full: "drop" or "block"; close_on_exit: close open episodes on stop (else they stay
    resumable); on_closed: optional hook for every closed episode; catalogue: the catalogue to index closed
    episodes, announcements and scores in (URL, `.sqlite` file or archive directory; None: none), written
    off the processing thread by a `catalogue.sink.CatalogueSink` whose failures are logged and counted,
    never stopping ingest; catalogue_sync: sync new archive files into it at start.
    """

    def __init__(self, session: Any, archive: Any, *, key_exprs: Sequence[str] = ("socnav/**",),
                 rules: Rules | None = None, ident: str | None = None, queue_size: int = 20000,
                 on_full: str = "drop", close_on_exit: bool = False,
                 on_closed: Callable[[EpisodeClosed], None] | None = None, catalogue: Any = None,
                 catalogue_sync: bool = True) -> None:
        super().__init__(session, role="aggregator", ident=ident, bulk_size=queue_size, on_full=on_full)
        self.key_exprs = list(key_exprs)
        self.status_keys = ",".join(self.key_exprs)
        self.close_on_exit = close_on_exit
        self.closer = CloseWorker(name=f"socnav-{self.ident}-closer")  # phase B of closes, off this thread
        self.core = Aggregator(archive, self._publish, rules=rules or Rules(), source=self.ident, on_closed=on_closed,
                               closer=self.closer)
        self.core.counters.update(self.counters)
        self.counters = self.core.counters
        self.catalogue: CatalogueSink | None = None
        if catalogue is not None:
            self.catalogue = CatalogueSink(catalogue, archive_root=self.core.root, counters=self.counters,
                                           sync_layout=self.core.layout if catalogue_sync else None,
                                           name=self.ident)
            self.core.catalogue = self.catalogue
        self._held: deque[Inbound] = deque()  # control items waiting for the bulk samples received before them
        self._bulk_pos = float("-inf")
        self._known: OrderedDict[str, None] = OrderedDict()  # "socnav/<fleet>/<robot>" of robots already seen
        self._fetches: queue.Queue[str | None] = queue.Queue(maxsize=1000)
        self._fetcher: threading.Thread | None = None
        self.history_age: float | None = 30.0  # s of producer-cache history fetched on start (late join)
        # ...and at most this many messages per stream (None: the whole cache; what is older and missing is
        # then fetched by sequence number from the resume point). The whole cache measured better: with 100
        # per stream, 20 robots x 10 kills lost 162 samples to idle closes, with the whole cache none
        self.history_samples: int | None = None
        # each robot's messages in the order it sent them, across its streams; a gap that a producer's send
        # vector says is still coming is waited for as long as the caches can still deliver it
        self._order = CausalOrder(vector_hold=self.core.rules.outage_grace, resume=self._resume_point)
        self._order_rx = float("-inf")
        self._route: Callable[[Any], None] | None = None
        self.fetched = 0  # samples received from the caches for gaps (`_fetch_gaps`)
        self._fetch_inflight = 0  # samples asked of the caches whose fetch has not completed yet
        self._stale_logged = float("-inf")
        self._instances: dict[str, bytes] = {}  # producer key → its instance last passed to `producer_seen`
        self._drops_seen = 0  # queue drops already answered (fetched again from the caches, or gaps given up)
        self._transports = -1  # transports open (from `watch_link`; -1: not known yet)
        self._base_hold = self._order.hold
        self._recover_until: float | None = None  # the reorder buffer's long hold ends then (see `_link`)
        self._waiting_at = float("-inf")
        self.counters.setdefault("link_downs", 0)

    # ------------------------------------------------------------------ declarations

    def on_start(self) -> None:
        """Subscribe to scores, resume the previous run's episodes, then subscribe to the samples.

        Scores come first (nothing is announced before). The resume comes before the sample subscription so
        that the history Zenoh replays to a restarted aggregator is checked against what this archive has
        handled already (`Aggregator.handled_points`) and dropped on arrival instead of filling the queues,
        and so that the idle grace after a restart counts from the subscription (`Aggregator.listening`)."""
        scores = self.sample_callback("score", priority=True)
        for kx in self.key_exprs:
            self.declare(self.session.declare_subscriber(f"{keys.ROOT}/{_fleet_of(kx)}/*/episodes/*/score", scores))
        self.closer.start()
        if self.catalogue is not None:
            self.catalogue.start()
        fleets = {_fleet_of(kx) for kx in self.key_exprs}
        resumed = self.core.start(None if "*" in fleets else fleets)
        if resumed:
            log.info("resumed %d open episode(s): %s", len(resumed), ", ".join(resumed[:10]))
        handled = self.core.handled_points()
        # enqueue only: the leaf decides the kind and the queue
        routes = {**dict.fromkeys(BULK, ("sample", False, True)), **dict.fromkeys(PRIORITY, ("control", True, True)),
                  "score": ("score", True, False)}
        route = self.routing_callback(routes, handled=handled)
        # the samples fetched from the producers' caches (`_fetch_gaps`): never dropped, the fetch budget bounds them
        self._route = self.routing_callback(routes, force=True, handled=handled)
        for kx in self.key_exprs:
            # zenoh.ext advanced subscriber: misses recovered from the producers' caches, history for a late
            # or restarted aggregator, unrecoverable misses as "miss" items (bus/advanced.py)
            self.subscribe_advanced(kx, callback=route, history_age=self.history_age,
                                    history_samples=self.history_samples)
            self.queryable(f"{keys.ROOT}/{_fleet_of(kx)}/*/episodes/*/trajectory", "query")
        self.core.listening()
        self.watch_liveliness(keys.alive("robot", "**"))
        self.watch_link()  # no transport at all (router down): timeouts wait, the caches recover the gap
        self._fetcher = threading.Thread(target=self._fetch_loop, name=f"socnav-{self.ident}-latched", daemon=True)
        self._fetcher.start()
        for kx in self.key_exprs:
            for s in ("env", "task"):
                self._fetch(f"{keys.ROOT}/{_fleet_of(kx)}/*/{s}")

    def on_stop(self) -> None:
        """Leave open episodes resumable (or, with `close_on_exit`, apply everything held and close them).

        Items the ordering buffer still holds behind a gap are not applied when a restart may follow: the
        gap could be filled by the producers' caches, and applying them now would close episodes with
        samples counted lost that the next run would have recovered. They stay in the producers' caches (the
        next run fetches them as history); what a cache no longer holds shows up there as a reported gap."""
        if self.close_on_exit:
            held = self._order.drain()
            if held:
                self.handle_batch(held)
        elif self._order.waiting():
            log.info("stopping with %d item(s) held for ordering; left to the producers' caches for the next run",
                     self._order.waiting())
        self._release(float("inf"))
        if self.close_on_exit:
            self.core.shutdown("shutdown")
        else:
            self.core.suspend()
        self.core.counters["history_skipped"] = self.history_skipped
        log.info("stopped; counters: %s", ", ".join(f"{k}={v}" for k, v in sorted(self.core.counters.items()) if v))
        self.closer.stop()  # every committed close finished (final .mcap) before exit
        if self.catalogue is not None:
            self.catalogue.stop()
        self._fetches.put(None)
        if self._fetcher is not None:
            self._fetcher.join(timeout=5)

    def close_open(self, reason: str = "shutdown") -> threading.Event:
        """Close every open episode (on the processing thread, after what is already queued) but keep
        serving, e.g. to record their scores. The returned event is set once it is done."""
        done = threading.Event()
        self.post("close-all", (reason, done), queue="bulk")  # behind every sample already queued
        return done

    @property
    def queue(self) -> _QueueView:
        """The bulk queue's depth and capacity as `qsize()` / `maxsize` (for benches written against the
        old single-queue service)."""
        return _QueueView(self)

    # ------------------------------------------------------------------ latched env/task (one fetch thread)

    def _fetch(self, selector: str) -> None:
        try:
            self._fetches.put_nowait(selector)
        except queue.Full:
            self.counters["latched_fetch_dropped"] = self.counters.get("latched_fetch_dropped", 0) + 1

    def _fetch_loop(self) -> None:
        """Ask producers' queryables for their latest env and task (late join), one query at a time."""
        while True:
            selector = self._fetches.get()
            if selector is None:
                return
            for key, payload in self.get(selector, timeout=2.0):
                self.post("latched", key=key, payload=payload)

    # ------------------------------------------------------------------ processing thread

    def _resume_point(self, source: str, instance: bytes) -> list[int] | None:
        """`Aggregator.resume_point` for `CausalOrder` (a failure only means the producer is settled)."""
        try:
            return self.core.resume_point(source, instance)
        except Exception:
            self._internal_error(self.core.resume_point)
            return None

    def _arrange(self, batch: Sequence[Inbound]) -> list[Inbound]:
        """The batch (plus held items now due) in each robot's send order (`bus.advanced.CausalOrder`); a
        reported miss releases what waits behind that robot's gap, and so does a drop by this service's own
        full bulk queue for every gap (a dropped sample never comes back: waiting `hold` s for it would only
        stall the robots behind it and make the overload worse; the sequence accounting reports it lost),
        except where the producer's caches can still hold what is missing: those gaps are fetched from the
        caches (`_fetch_gaps`), and a completed fetch ("fetched" items) says what is gone.
        Receive times are made non-decreasing along that order, so the control hold below keeps it."""
        now = time.monotonic()
        ready: list[Inbound] = []
        fetched = False
        for item in batch:
            if item.kind == "miss":
                ready += self._order.give_up(item.key, now)
            elif item.kind == "fetched":  # a gap fetch from the caches completed (`_fetch_gaps`)
                first, last, got = item.extra
                self._fetch_inflight -= last - first + 1
                ready += self._order.fetched(item.key, first, last, got, now)
                fetched = True
        ready += self._order.arrange([i for i in batch if i.kind != "fetched"] if fetched else list(batch), now)
        # counted before any later item was queued: seen by now
        dropped = self.queue_dropped("bulk") + self.queue_dropped("priority")
        if dropped != self._drops_seen:
            self._drops_seen = dropped
            for key, order in self.take_dropped_orders():  # exactly what will never come (send vectors)
                ready += self._order.dropped(key, order, now)
            ready += self._order.give_up_all(now)
        stale = self._order.take_stale()
        if stale:
            self._stale(stale)
        fetches = self._order.take_fetches()
        if fetches:  # gaps still open that the caches can fill
            unsent = self._fetch_gaps(fetches) if self.core.machine.link_down_at is None else fetches
            if unsent:  # cut off from the bus (asked again once the link is back, `_link`) or over the budget
                self.counters["gap_fetch_deferred"] = self.counters.get("gap_fetch_deferred", 0) + len(unsent)
                for key, first, last in unsent:
                    ready += self._order.fetched(key, first, last, (), now)
        instances = self._instances
        for item in ready:
            if isinstance(item.extra, tuple):
                src = item.key[:item.key.rfind("/")]
                if instances.get(src) != item.extra[0]:  # a producer instance first handled here
                    instances[src] = item.extra[0]
                    if len(instances) > _MAX_INSTANCES:
                        instances.pop(next(iter(instances)))
                    self._safe(self.core.producer_seen, item.key, item.extra[0], item.extra[1], item.rx)
                if item.rx < self._order_rx:
                    item.rx = self._order_rx
                else:
                    self._order_rx = item.rx
        return ready

    def _fetch_gaps(self, gaps: list[tuple[str, int, int]]) -> list[tuple[str, int, int]]:
        """Ask the producers' caches for the messages `CausalOrder` still waits for (stream key, first, last
        index): the replies come back through the subscription's own routing callback, as samples.

        Zenoh's advanced subscriber recovers gaps itself, but drops a publisher's history that arrives after
        that publisher's first live sample (seen with 20 producers after a restart); the cache still holds
        it, so it is asked for by sequence number, the way the subscriber's own recovery does. Returns the gaps
        not asked for (over the budget, or no Zenoh session)."""
        route = self._route
        if route is None or not is_zenoh_session(self.session):
            return gaps
        # the replies land in the bulk queue past its capacity (never dropped): ask for at most half its free
        # room, less what earlier fetches may still return (the rest is asked for `CausalOrder.refetch` s
        # later), so the queue holds at most 1.5 times its capacity
        budget = max(0, self.queue_capacity("bulk") - self.queue_depth("bulk") - self._fetch_inflight) // 2
        unsent = []
        for key, first, last in gaps:
            if budget <= 0:
                unsent.append((key, first, last))
                continue
            last = min(last, first + budget - 1)
            budget -= last - first + 1
            got: set[int] = set()
            idx = keys.STREAM_INDEX.get(key[key.rfind("/") + 1:], 0)

            def on_sample(sample: Any, got: set[int] = got, idx: int = idx) -> None:  # Zenoh thread: enqueue only
                own = own_index(read_order(sample), idx)
                if own is not None:
                    got.add(own)
                self.fetched += 1
                route(sample)

            def on_done(key: str = key, first: int = first, last: int = last, got: set[int] = got) -> None:
                # after its replies, on the same queue: what the cache did not return is gone
                self.post("fetched", key=key, extra=(first, last, frozenset(got)), queue="bulk")

            try:
                fetch_cached(self.session, key, first, last, on_sample, on_done)
                self._fetch_inflight += last - first + 1
                self.counters["gap_fetches"] = self.counters.get("gap_fetches", 0) + 1
            except BusError:  # a closed session: the gap is given up by its time limit
                self.counters["gap_fetch_failed"] = self.counters.get("gap_fetch_failed", 0) + 1
                unsent.append((key, first, last))
        return unsent

    def handle_batch(self, batch: Sequence[Inbound]) -> None:
        """Apply a batch: producers' messages in their send order (`_arrange`); control messages without an
        order attachment in receive order relative to the bulk samples (held until those are applied)."""
        core = self.core
        batch = self._arrange(batch)
        handle, held, known = core.handle_sample, self._held, self._known
        for item in batch:
            kind = item.kind
            if kind == "sample":  # the hot path, inlined: `_release`, `_safe(handle, ...)`, `_maybe_fetch`
                rx, key = item.rx, item.key
                if held:
                    self._release(rx)
                self._bulk_pos = rx
                try:
                    handle(key, item.payload, rx, item.rx_ns)
                except Exception:  # a bug must not stop the service
                    self._internal_error(handle)
                if key[:key.rfind("/")] not in known:
                    self._maybe_fetch(key)
            elif kind == "control":
                if item.extra.__class__ is tuple:  # put in send order by `_arrange` already: apply it now
                    self._safe(handle, item.key, item.payload, item.rx, item.rx_ns)
                    self._maybe_fetch(item.key)
                else:  # no order attachment: held until the bulk samples received before it are applied
                    self._held.append(item)
            elif kind == "score":
                self._safe(core.record_score, item.key, item.payload)
            elif kind == "latched":
                self._safe(core.handle_sample, item.key, item.payload, item.rx, item.rx_ns, True)
            elif kind in ("alive", "lost"):
                parts = item.key.split("/")
                if len(parts) == 5:
                    if kind == "lost":
                        self._safe(core.robot_lost, parts[3], parts[4], item.rx)
                    else:
                        self._safe(core.robot_alive, parts[3], parts[4], item.rx)
            elif kind == "link":  # extra: transports open now; 0 = cut off from the bus
                self._safe(self._link, int(item.extra), item.rx)
            elif kind == "miss":  # the transport gave up on `extra` samples of a publisher (key)
                self._safe(self._miss, item.key, item.extra)
            elif kind == "query":
                self._safe(self._answer, item.extra)
            elif kind == "close-all":
                held = self._order.drain()  # samples still being put in order belong before the close
                if held:
                    self.handle_batch(held)
                self._release(float("inf"))
                reason, done = item.extra
                self._safe(core.shutdown, reason)
                self.closer.drain()  # "done" means every MCAP is final
                done.set()
        if self.queue_depth("bulk") == 0:
            self._release(float("inf"))

    def _release(self, upto: float) -> None:
        held = self._held
        while held and held[0].rx <= upto:
            item = held.popleft()
            self._safe(self.core.handle_sample, item.key, item.payload, item.rx, item.rx_ns)
            self._maybe_fetch(item.key)

    def _maybe_fetch(self, key: str) -> None:
        if key.rsplit("/", 1)[0] in self._known:  # the common case, without parsing the key again
            return
        parsed = keys.parse(key)
        if parsed is None:
            return
        robot = (parsed.fleet, parsed.robot)
        state = self.core.robots.get(robot)
        if state is None:
            return
        self._known[key.rsplit("/", 1)[0]] = None
        if len(self._known) > _KNOWN:
            self._known.popitem(last=False)
        if state.env is None:
            for s in ("env", "task"):
                self._fetch(keys.stream(robot[0], robot[1], s))

    def _miss(self, key: str, count: int) -> None:
        """Count an unrecoverable transport miss; the sequence gap it leaves is reported as lost (error
        record, `lost` counter, the episode's `lost_samples`) by the core's gap accounting."""
        self.core.count("transport_missed", int(count))
        log.warning("transport: %d sample(s) of %s could not be recovered from the producer's cache", count, key)

    def _stale(self, items: list[Inbound]) -> None:
        """Count (`order_stale`) and log stragglers that arrived after a later control message of their robot
        was applied (`CausalOrder.take_stale`): not applied, so no episode takes samples of another; their
        sequence numbers stay gaps, reported lost with their episode by the sequence accounting."""
        self.core.count("order_stale", len(items))
        now = time.monotonic()
        if now - self._stale_logged >= 1.0:  # at most one line a second
            self._stale_logged = now
            log.warning("transport: %d sample(s) (e.g. %s) arrived after a later task/episode message of their "
                        "robot had been applied: not archived, reported lost with their episode (order_stale)",
                        len(items), items[0].key)

    def _publish(self, key: str, payload: bytes) -> None:
        # announcements can be MBs (inline trajectory): BLOCK, so no fragment is dropped under load
        self.publish(key, payload, block=key.endswith("/closed"))

    def _answer(self, request: Request) -> None:
        parsed = keys.parse(request.key)
        if parsed is None or parsed.episode is None:
            return
        data = self.core.trajectory_bytes(parsed.fleet, parsed.robot, parsed.episode)
        if data is not None:
            request.reply(keys.trajectory(parsed.fleet, parsed.robot, parsed.episode), data)

    def _link(self, n: int, rx: float) -> None:
        """`n` transports open at `rx` (0: cut off from the bus). While the link is down and for
        `outage_grace` s after it returns, the reorder buffer waits up to `outage_grace` s for a gap instead
        of its usual 3 s: the caches' recovery after an outage is a burst that can take longer, and giving up
        early would let an `end` overtake its episode's recovered samples."""
        was_down = self.core.machine.link_down_at is not None
        self._transports = n
        grace = self.core.rules.outage_grace
        self._order.link(n > 0, time.monotonic())  # cached gaps: not given up while down, fetched on return
        if n == 0:
            self.core.link_down(rx)
            self._order.hold = max(self._base_hold, grace)
            self._recover_until = None
        else:
            self.core.link_up(rx)
            if was_down:
                self._recover_until = rx + grace

    def tick(self, now: float) -> None:
        """Timeouts at the processing position, flushing, gap reports and re-announcements."""
        if self._recover_until is not None and now >= self._recover_until:
            self._order.hold, self._recover_until = self._base_hold, None
        if self._order.waiting():
            self.handle_batch([])  # items held for a gap or a new robot's history that are now due
            if self._order.waiting() and now - self._waiting_at >= 0.2:
                self._waiting_at = now  # robots whose samples wait for a gap are not idle
                for src in self._order.holding():  # their held items are applied once the gap is filled:
                    parts = src.split("/")  # not idle before that, however long the recovery takes
                    if len(parts) == 3:
                        self.core.robot_waiting(parts[1], parts[2], now)
        caught_up = self.queue_depth("bulk") == 0 and not self._held
        # stopping: the subscriptions are gone and the queues drain, so every robot would look idle
        self.core.tick(now if caught_up else min(now, self._bulk_pos), timeouts=not self.stopping)

    def status(self) -> ServiceStatus:
        """Queue depths, open episodes and every counter (exported to Prometheus)."""
        depth = self.queue_depth("bulk")
        lag = max(0.0, time.monotonic() - self._bulk_pos) if depth and self._bulk_pos > float("-inf") else 0.0
        counters = dict(self.core.counters)
        counters["memory_bytes"] = self.core.memory
        counters["robots_tracked"] = len(self.core.robots)
        counters["pending_announcements"] = len(self.core.pending)
        counters["closes_finishing"] = self.closer.depth()
        counters["queue_depth_priority"] = self.queue_depth("priority")
        counters["link_transports"] = self._transports
        counters["link_down"] = int(self.core.machine.link_down_at is not None)
        order = self._order  # the send-order restoration: held items, gaps given up, fetched from caches
        counters["order_held"] = order.waiting()
        counters["order_gaps_given_up"] = order.gaps_given_up
        counters["order_gaps_gone"] = order.gaps_gone
        counters["order_resumed"] = order.resumed
        counters["order_overflows"] = order.overflows
        counters["gap_fetched"] = self.fetched
        counters["history_skipped"] = self.history_skipped
        return ServiceStatus(role="aggregator", id=self.ident, t=time.time(), queue_depth=self.queue_depth(),
                             queue_capacity=self.queue_capacity(), open_episodes=self.core.open_episodes(),
                             counters=counters, lag_s=lag, keys=self.status_keys)


class _QueueView:
    """`queue.Queue`-like read-only view of a service's bulk queue."""

    def __init__(self, svc: BusService) -> None:
        self._svc = svc

    def qsize(self) -> int:
        """Items waiting in the bulk queue."""
        return self._svc.queue_depth("bulk")

    @property
    def maxsize(self) -> int:
        """Bulk queue capacity."""
        return self._svc.queue_capacity("bulk")
