"""`BusService`: the one skeleton of every long-running service on Zenoh (aggregator, worker, exporters).

What it does, so a service only says *what* it subscribes to and *how* it handles a batch:

* **Callbacks only enqueue bytes.** Zenoh runs Python callbacks on a shared thread with a small FIFO
  (ECOSYSTEM_NOTES §1g), so each callback copies key and payload into an `Inbound` and returns.
* **Two bounded queues.** `priority` (control, task, env, episode, liveliness, queries, scores, anything a
  service must not lose behind a flood) and `bulk` (high-rate robot/humans/objects samples). A full queue
  drops the new item (or, with ``on_full="block"``, makes the Zenoh callback wait, which slows the sender);
  drops are counted per queue (`queue_dropped`, `queue_dropped_<queue>`) and reported as this service's own
  drop — an `ErrorRecord` of kind ``queue-full`` on ``socnav/@svc/errors`` at most once a second — never
  as transit loss. Order is FIFO within a queue, not across the two.
* **One processing thread** drains the priority queue first and hands **batches** to `handle_batch`
  (default: `handle(item)` for each, an exception in one item does not stop the others), calls
  `tick(now)` every `tick_interval` seconds, publishes `status()` on ``keys.status(role, ident)`` every
  `status_interval` seconds and reports queue drops.
* **Liveliness token** ``keys.alive(role, ident)``, declared after every subscription (when others see the
  service, it already listens) and undeclared only after the queues are drained on stop.
* **`publish(key, payload) -> bool`** never raises; failures are counted (`publish_failed`) and logged,
  rate-limited. **`get(selector, timeout)`** and **`alive_tokens(key_expr)`** query the bus; call them from
  the processing thread (or any thread of yours), never from a Zenoh callback.

Subclass hooks: `on_start()` (declare subscriptions with `subscribe`/`queryable`/`watch_liveliness`, and
`watch_link` for this session's own connectivity; runs before the processing thread starts, so nothing is
handled before it returns), `handle_batch`/`handle`, `tick`, `status`, `on_stop()` (after the thread has
drained the queues; the session is still open), `on_dropped(queue)` (from the callback thread, O(1)).

A new kind of declaration (e.g. a `zenoh.ext` advanced subscriber) needs only its declare call:
``self.declare(declare_advanced_subscriber(self.session, kx, self.sample_callback("sample"), ...))``;
`sample_callback` gives the same enqueue-only callback `subscribe` uses and `declare` undeclares it on stop.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import msgspec

from socnav_stream.bus.session import undeclare_all
from socnav_stream.wire import keys
from socnav_stream.wire.codec import encode
from socnav_stream.wire.messages import ErrorRecord, ServiceStatus

log = logging.getLogger("socnav.bus")
QUEUES = ("priority", "bulk")
_DROPPED_ORDERS = 100_000  # dropped items' order attachments kept for the processing thread


class Inbound(msgspec.Struct):
    """One received item, as the processing thread sees it (a msgspec Struct: made in C, about half the cost of
    a slotted dataclass, on the Zenoh callback thread for every sample).

    kind: what the service declared it as (`subscribe(..., kind)`), or "alive"/"lost" for liveliness.
    key: the key expression it arrived on.
    payload: its bytes (empty for liveliness and most queries).
    rx: `time.monotonic()` at reception.
    rx_ns: `time.time_ns()` at reception (wall clock, for archives).
    extra: a `Request` for queries; whatever `post` was given for internal items.
    """

    kind: str
    key: str
    payload: bytes
    rx: float
    rx_ns: int
    extra: Any = None


class Request:
    """A query received by `BusService.queryable`; answer it on the processing thread.

    It is finalised (the querier's wait ends) right after the batch that holds it is handled.
    """

    __slots__ = ("_query", "key", "parameters")

    def __init__(self, query: Any) -> None:
        self._query = query
        self.key = str(query.key_expr)
        self.parameters = str(query.parameters)

    def reply(self, key: str, payload: bytes) -> None:
        """Send one reply.

        key: the reply's key (must intersect the query's key expression).
        payload: its bytes.
        """
        self._query.reply(key, payload)

    def reply_err(self, payload: bytes) -> None:
        """Send an error reply with `payload` (e.g. a UTF-8 reason)."""
        self._query.reply_err(payload)

    def close(self) -> None:
        """Finalise the query (idempotent)."""
        try:
            self._query.drop()
        except Exception:  # already finalised, or the session is closed
            pass


class _Inbox:
    """Two bounded FIFOs sharing one lock; takers wait on one condition for both."""

    def __init__(self, capacity: dict[str, int]) -> None:
        self.lock = threading.Lock()
        self.not_empty = threading.Condition(self.lock)
        self.not_full = threading.Condition(self.lock)
        self.queues: dict[str, deque[Inbound]] = {q: deque() for q in QUEUES}
        self.capacity = dict(capacity)
        self.dropped = dict.fromkeys(QUEUES, 0)
        # (key, order attachment) of the last dropped producer items (`BusService.take_dropped_orders`)
        self.dropped_orders: deque[tuple[str, Any]] = deque(maxlen=_DROPPED_ORDERS)
        self.closed = False
        self.takers = 0  # threads waiting in `take` (a put wakes one only then: notify is not free)
        self.putters = 0  # callbacks blocked in `put` on a full queue

    def put(self, item: Inbound, queue: str, *, block: bool = False, force: bool = False) -> bool:
        with self.lock:
            q = self.queues[queue]
            if not force and len(q) >= self.capacity[queue]:
                while block and len(q) >= self.capacity[queue] and not self.closed:
                    self.putters += 1
                    try:
                        self.not_full.wait(0.5)
                    finally:
                        self.putters -= 1
                if len(q) >= self.capacity[queue]:
                    self.dropped[queue] += 1
                    if item.extra.__class__ is tuple:  # a producer's order attachment: what never comes
                        self.dropped_orders.append((item.key, item.extra))
                    return False
            q.append(item)
            if self.takers:
                self.not_empty.notify()
            return True

    def take(self, max_items: int, timeout: float) -> list[Inbound]:
        with self.lock:
            pri, bulk = self.queues["priority"], self.queues["bulk"]
            if not pri and not bulk and not self.closed and timeout > 0:
                self.takers += 1
                try:
                    self.not_empty.wait(timeout)
                finally:
                    self.takers -= 1
            if not pri and len(bulk) <= max_items:  # the common case under load: everything in one go
                out = list(bulk)
                bulk.clear()
            else:
                out = []
                while pri and len(out) < max_items:
                    out.append(pri.popleft())
                while bulk and len(out) < max_items:
                    out.append(bulk.popleft())
            if self.putters:
                self.not_full.notify_all()
            return out

    def close(self) -> None:
        with self.lock:
            self.closed = True
            self.not_empty.notify_all()
            self.not_full.notify_all()

    def depth(self, queue: str | None = None) -> int:
        with self.lock:
            return sum(len(self.queues[q]) for q in ([queue] if queue else QUEUES))


class _Throttle:
    """At most one log line per `interval` seconds per topic, with a count of what was suppressed."""

    def __init__(self, interval: float = 5.0) -> None:
        self.interval = interval
        self._last: dict[str, tuple[float, int]] = {}

    def __call__(self, topic: str, level: int, msg: str, *args: Any, exc_info: bool = False) -> None:
        now = time.monotonic()
        last, suppressed = self._last.get(topic, (-1e18, 0))
        if now - last < self.interval:
            self._last[topic] = (last, suppressed + 1)
            return
        self._last[topic] = (now, 0)
        more = f" ({suppressed} more like this since the last report)" if suppressed else ""
        log.log(level, msg + more, *args, exc_info=exc_info)


class BusService:
    """Base class of a service on one Zenoh session; see the module docstring for what it provides.

    session: an open Zenoh session (`socnav_stream.bus.open_session`); the caller closes it after `stop()`.
    role: the service's role in status keys and its liveliness token (e.g. "worker").
    ident: its id (default ``<role>-<pid>``), validated with `keys.check_id`.
    priority_size, bulk_size: capacities of the two queues.
    on_full: "drop" (default) or "block" (a full bulk queue makes the Zenoh callback wait).
    max_batch: most items handed to one `handle_batch` call.
    publish_status: publish `status()` every `status_interval` seconds.
    token: declare the liveliness token ``keys.alive(role, ident)``.
    counters: the dict to count into (e.g. a core's), else a new one; `queue_dropped`, `publish_failed`
        and `internal_errors` are added to it.
    """

    tick_interval: float = 0.05
    status_interval: float = 1.0
    drop_report_interval: float = 1.0

    def __init__(self, session: Any, *, role: str, ident: str | None = None, priority_size: int = 10000,
                 bulk_size: int = 20000, on_full: str = "drop", max_batch: int = 256, publish_status: bool = True,
                 token: bool = True, counters: dict[str, int] | None = None) -> None:
        if on_full not in ("drop", "block"):
            raise ValueError(f"on_full must be 'drop' or 'block', not {on_full!r}")
        self.session = session
        self.role = role
        self.ident = keys.check_id(ident or f"{role}-{os.getpid()}", f"{role} id")
        self.on_full = on_full
        self.max_batch = max(1, max_batch)
        self.publish_status = publish_status
        self.token = token
        self.counters: dict[str, int] = counters if counters is not None else {}
        for name in ("queue_dropped", "publish_failed", "internal_errors"):
            self.counters.setdefault(name, 0)
        self.status_keys: str | None = None  # shown as `keys` in the status message
        self._inbox = _Inbox({"priority": priority_size, "bulk": bulk_size})
        self._decls: list[Any] = []
        self._tokens: list[Any] = []
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._stopped = False
        self._throttle = _Throttle()
        self._dropped_reported = 0
        self._dropped_report_at = 0.0
        self.history_skipped = 0  # replayed messages handled already, dropped unqueued (`routing_callback`)

    # ------------------------------------------------------------------ declarations (call from on_start)

    def sample_callback(self, kind: str, priority: bool = False, order: bool = False) -> Callable[[Any], None]:
        """The enqueue-only callback for samples of `kind` (for `subscribe` and any other declaration).

        kind: the `Inbound.kind` given to the items.
        priority: put them on the priority queue (else bulk).
        order: set `Inbound.extra` to the producer's (instance, counter) order attachment, or None
            (`bus.advanced.CausalOrder` restores the send order across streams from it).
        """
        return self.routing_callback({"": (kind, priority, order)})

    def routing_callback(self, routes: Mapping[str, tuple[str, bool, bool]], *, force: bool = False,
                         handled: Mapping[str, tuple[bytes, int]] | None = None) -> Callable[[Any], None]:
        """One enqueue-only callback for samples of several kinds, chosen by the last chunk of their key.

        routes: leaf -> (kind, priority, order) as in `sample_callback`; the leaf "" matches every key
            (alone); samples whose leaf has no route are ignored.
        force: queue past the capacity (never dropped): only for samples this service asked for itself in
            a bounded amount (e.g. gap fetches from the producers' caches, budgeted by their caller).
        handled: stream key -> (producer instance, index): that instance's messages on that key whose own
            index in its send vector (`bus.advanced.order_attachment`) is below the index are handled
            already and dropped here, unqueued (counted in `history_skipped`): a restarted service's history
            replay of the producers' caches. Only routes with order.
        """
        from socnav_stream.bus.advanced import own_index, read_order

        put, monotonic, time_ns = self._inbox.put, time.monotonic, time.time_ns
        table = {leaf: (kind, "priority" if pri else "bulk", self.on_full == "block" and not pri and not force,
                        order) for leaf, (kind, pri, order) in routes.items()}
        anything = table.get("") if len(table) == 1 else None
        index = keys.STREAM_INDEX

        def on_sample(sample: Any) -> None:
            key = str(sample.key_expr)
            route = anything or table.get(key[key.rfind("/") + 1:])
            if route is None:
                return
            kind, queue, block, order = route
            extra = read_order(sample) if order else None
            if handled and extra is not None and (h := handled.get(key)) is not None and h[0] == extra[0] \
                    and (own := own_index(extra, index.get(key[key.rfind("/") + 1:]))) is not None and own < h[1]:
                self.history_skipped += 1
                return
            item = Inbound(kind, key, sample.payload.to_bytes(), monotonic(), time_ns(), extra)
            if not put(item, queue, block=block, force=force):
                self._count_drop(queue)

        return on_sample

    def subscribe(self, key_expr: str, kind: str, priority: bool = False) -> None:
        """Subscribe to `key_expr`; each sample becomes an `Inbound` of `kind`.

        key_expr: a Zenoh key expression.
        kind: the `Inbound.kind` of its samples.
        priority: queue them on the priority queue (control, results) instead of bulk (high-rate samples).
        """
        self.declare(self.session.declare_subscriber(key_expr, self.sample_callback(kind, priority)))

    def subscribe_advanced(self, key_expr: str, kind: str = "sample", priority: bool = False, *,
                           callback: Callable[[Any], None] | None = None, miss_kind: str = "miss",
                           history: bool = True, history_age: float | None = 30.0,
                           history_samples: int | None = None,
                           periodic_queries: float | None = None) -> None:
        """Subscribe with a `zenoh.ext` advanced subscriber (`bus.advanced`): missed samples are recovered
        from the publishers' caches (heartbeat, or `periodic_queries` s), late joiners get `history_age` s
        of history (at most `history_samples` per publisher); each unrecoverable miss becomes an
        `Inbound(miss_kind, publisher key, b"", extra=count)` on the priority queue.

        key_expr: what to subscribe to. kind, priority: as in `subscribe` (ignored with `callback`).
        callback: an enqueue-only callback of yours instead (e.g. routing by key to several kinds).
        """
        from socnav_stream.bus.advanced import declare_subscriber

        def on_miss(key: str, count: int) -> None:
            item = Inbound(miss_kind, key, b"", time.monotonic(), time.time_ns(), count)
            if not self._inbox.put(item, "priority"):
                self._count_drop("priority")

        self.declare(declare_subscriber(self.session, key_expr, callback or self.sample_callback(kind, priority),
                                        on_miss=on_miss, history=history, history_age=history_age,
                                        history_samples=history_samples,
                                        periodic_queries=periodic_queries))

    def queryable(self, key_expr: str, kind: str) -> None:
        """Serve queries on `key_expr`; each becomes an `Inbound` of `kind` whose `extra` is a `Request`.

        key_expr: the key expression served.
        kind: the `Inbound.kind` of its queries (always on the priority queue).
        """
        def on_query(query: Any) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            item = Inbound(kind, str(query.key_expr), payload, time.monotonic(), time.time_ns(), Request(query))
            if not self._inbox.put(item, "priority"):
                self._count_drop("priority")
                item.extra.close()

        self.declare(self.session.declare_queryable(key_expr, on_query))

    def watch_liveliness(self, key_expr: str, kind: str = "alive", lost_kind: str = "lost",
                         history: bool = True) -> None:
        """Watch liveliness tokens under `key_expr` (priority queue).

        key_expr: e.g. ``keys.alive("robot", "**")``.
        kind: `Inbound.kind` when a token appears (or already exists, with `history`).
        lost_kind: `Inbound.kind` when it disappears.
        history: also report the tokens alive when the watch starts.
        """
        import zenoh

        delete = zenoh.SampleKind.DELETE

        def on_token(sample: Any) -> None:
            item = Inbound(lost_kind if sample.kind == delete else kind, str(sample.key_expr), b"",
                           time.monotonic(), time.time_ns())
            if not self._inbox.put(item, "priority"):
                self._count_drop("priority")

        self.declare(self.session.liveliness().declare_subscriber(key_expr, on_token, history=history))

    def watch_link(self, kind: str = "link") -> bool:
        """Watch this session's own connectivity: each transport opened or closed (to a router or peer)
        becomes an `Inbound(kind, remote zid, b"", extra=<transports open now>)` on the priority queue, so
        ``extra == 0`` means this service is cut off from the bus (e.g. its router is down). The transports
        open when the watch starts are reported too. False (nothing declared) for a session without
        transport events (a process-local stand-in).

        kind: the `Inbound.kind` of the items.
        """
        declare = getattr(getattr(self.session, "info", None), "declare_transport_events_listener", None)
        if declare is None:
            return False
        import zenoh

        delete = zenoh.SampleKind.DELETE
        open_zids: set[str] = set()  # remote zids with an open transport
        lock = threading.Lock()

        def on_event(event: Any) -> None:
            zid = str(event.transport.zid)
            with lock:
                if event.kind == delete:
                    open_zids.discard(zid)
                else:
                    open_zids.add(zid)
                n = len(open_zids)
            self.post(kind, n, key=zid)

        self.declare(declare(on_event, history=True))
        return True

    def declare(self, declaration: Any) -> Any:
        """Keep `declaration` (anything with `undeclare()`) to undeclare it on stop; returns it."""
        self._decls.append(declaration)
        return declaration

    # ------------------------------------------------------------------ bus access (never from a callback)

    def publish(self, key: str, payload: bytes, block: bool = False) -> bool:
        """Put `payload` on `key`; False (counted in `publish_failed`, logged rate-limited) if it failed.

        block: congestion control BLOCK instead of DROP (large messages, e.g. announcements carrying a
        trajectory, whose fragments DROP may lose under load: ECOSYSTEM_NOTES §1g)."""
        try:
            if block:
                import zenoh

                self.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            else:
                self.session.put(key, payload)
            return True
        except Exception as exc:  # a closed session during shutdown, an ACL-refused key...
            self.counters["publish_failed"] += 1
            self._throttle("publish", logging.WARNING, "%s: publish to %s failed: %s", self.ident, key, exc)
            return False

    def get(self, selector: str, timeout: float = 2.0, payload: bytes | None = None) -> list[tuple[str, bytes]]:
        """Query `selector` and return the (key, payload) of every successful reply within `timeout` s."""
        out: list[tuple[str, bytes]] = []
        try:
            kwargs: dict[str, Any] = {"timeout": timeout}
            if payload is not None:
                kwargs["payload"] = payload
            for reply in self.session.get(selector, **kwargs):
                if reply.ok is not None:
                    out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
        except Exception as exc:
            self._throttle("get", logging.DEBUG, "%s: query %s failed: %s", self.ident, selector, exc)
        return out

    def alive_tokens(self, key_expr: str, timeout: float = 2.0) -> list[str]:
        """The keys of the liveliness tokens under `key_expr` alive now."""
        try:
            return [str(r.ok.key_expr) for r in self.session.liveliness().get(key_expr, timeout=timeout)
                    if r.ok is not None]
        except Exception as exc:
            self._throttle("alive", logging.DEBUG, "%s: liveliness query %s failed: %s", self.ident, key_expr, exc)
            return []

    def post(self, kind: str, extra: Any = None, key: str = "", payload: bytes = b"", *,
             queue: str = "priority") -> None:
        """Queue an internal item for the processing thread (never dropped for capacity).

        queue: "priority" (handled before waiting bulk items) or "bulk" (after every item already queued).
        """
        self._inbox.put(Inbound(kind, key, payload, time.monotonic(), time.time_ns(), extra), queue, force=True)

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> BusService:
        """Run `on_start`, declare the liveliness token and start the processing thread; returns self."""
        try:
            self.on_start()
            if self.token:
                for key in self.token_keys():
                    self._tokens.append(self.session.liveliness().declare_token(key))
        except BaseException:
            undeclare_all(self._decls)
            undeclare_all(self._tokens)
            raise
        self._thread = threading.Thread(target=self._run, name=f"socnav-{self.ident}", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 60.0) -> None:
        """Undeclare subscriptions, drain the queues, run `on_stop`, publish a last status, drop the token.

        timeout: longest wait for the processing thread to drain. A second call does nothing.
        """
        if self._stopped:
            return
        self._stopped = True
        undeclare_all(self._decls)
        self._stopping.set()
        self._inbox.close()
        if self._thread is not None:
            self._thread.join(timeout=timeout)
            self._thread = None
        try:
            self.on_stop()
        finally:
            if self.publish_status:
                self._publish_status()
            undeclare_all(self._tokens)

    def __enter__(self) -> BusService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def stopping(self) -> bool:
        """True once `stop()` has begun: the subscriptions are undeclared and the queues drain."""
        return self._stopping.is_set()

    @property
    def running(self) -> bool:
        """True between `start()` and `stop()`."""
        return self._thread is not None and not self._stopping.is_set()

    # ------------------------------------------------------------------ processing thread

    def _run(self) -> None:
        next_tick = next_status = time.monotonic()
        while True:
            now = time.monotonic()
            batch = self._inbox.take(self.max_batch, max(0.0, min(next_tick, next_status) - now))
            if batch:
                self._dispatch(batch)
            elif self._stopping.is_set():
                break  # stopped and drained
            now = time.monotonic()
            if now >= next_tick:
                next_tick = now + self.tick_interval
                self._safe(self.tick, now)
                self._report_drops(now)
            if now >= next_status:
                next_status = now + self.status_interval
                if self.publish_status:
                    self._publish_status()

    def _dispatch(self, batch: list[Inbound]) -> None:
        try:
            self._safe(self.handle_batch, batch)
        finally:
            for item in batch:
                if isinstance(item.extra, Request):
                    item.extra.close()

    def _safe(self, fn: Callable[..., Any], *args: Any) -> None:
        try:
            fn(*args)
        except Exception:  # a bug must not stop the service: log it (rate-limited) and go on
            self._internal_error(fn)

    def _internal_error(self, fn: Callable[..., Any]) -> None:
        """Count and log (rate-limited, with the traceback being handled) an exception that `fn` raised."""
        self.counters["internal_errors"] += 1
        self._throttle(f"internal:{getattr(fn, '__name__', fn)}", logging.ERROR, "%s: internal error in %s",
                       self.ident, getattr(fn, "__name__", "a handler"), exc_info=True)

    def _count_drop(self, queue: str) -> None:
        self.counters["queue_dropped"] = sum(self._inbox.dropped.values())
        self.counters[f"queue_dropped_{queue}"] = self._inbox.dropped[queue]
        self.on_dropped(queue)

    def _report_drops(self, now: float) -> None:
        dropped = sum(self._inbox.dropped.values())
        if dropped == self._dropped_reported or now - self._dropped_report_at < self.drop_report_interval:
            return
        new, self._dropped_reported, self._dropped_report_at = dropped - self._dropped_reported, dropped, now
        per_queue = ", ".join(f"{q} {n}" for q, n in self._inbox.dropped.items() if n)
        reason = (f"{self.role} {self.ident}: queue full, {new} item(s) dropped by this service since the last "
                  f"report ({dropped} so far: {per_queue})")
        log.warning("%s", reason)
        rec = ErrorRecord(key=self.status_keys or keys.status(self.role, self.ident), kind="queue-full",
                          reason=reason, received_at=time.time(), source=self.ident)
        self.publish(keys.SERVICE_ERRORS, encode(rec))

    def _publish_status(self) -> None:
        try:
            st = self.status()
        except Exception:
            self.counters["internal_errors"] += 1
            self._throttle("status", logging.ERROR, "%s: status() failed", self.ident, exc_info=True)
            return
        self.publish(keys.status(self.role, self.ident), encode(st))

    def take_dropped_orders(self) -> list[tuple[str, Any]]:
        """(key, order attachment) of producer items the queues dropped since the last call (the most recent
        `_DROPPED_ORDERS`): lets `CausalOrder` know exactly which messages will never come."""
        out = []
        pop = self._inbox.dropped_orders.popleft
        try:
            while True:
                out.append(pop())
        except IndexError:
            return out

    def queue_dropped(self, queue: str) -> int:
        """Items `queue` dropped so far (counted before any later item is queued)."""
        return self._inbox.dropped[queue]

    def queue_depth(self, queue: str | None = None) -> int:
        """Items waiting in `queue` ("priority" or "bulk"), or in both."""
        return self._inbox.depth(queue)

    def queue_capacity(self, queue: str | None = None) -> int:
        """Capacity of `queue`, or of both."""
        return sum(self._inbox.capacity[q] for q in ([queue] if queue else QUEUES))

    # ------------------------------------------------------------------ hooks

    def token_keys(self) -> list[str]:
        """The liveliness tokens declared after `on_start` and dropped after the drain on stop."""
        return [keys.alive(self.role, self.ident)]

    def on_start(self) -> None:
        """Declare subscriptions and prepare state; runs in `start()` before the processing thread."""

    def on_stop(self) -> None:
        """Release resources; runs in `stop()` after the queues are drained (the session is still open)."""

    def handle_batch(self, batch: Sequence[Inbound]) -> None:
        """Handle what was waiting, priority items first; default: `handle(item)` for each."""
        for item in batch:
            self._safe(self.handle, item)

    def handle(self, item: Inbound) -> None:
        """Handle one item (when `handle_batch` is not overridden)."""
        raise NotImplementedError

    def tick(self, now: float) -> None:
        """Periodic work on the processing thread, every `tick_interval` s; `now` is `time.monotonic()`."""

    def on_dropped(self, queue: str) -> None:
        """Called from the Zenoh callback thread when `queue` was full; must be O(1) and never block."""

    def status(self) -> ServiceStatus:
        """The status message published every `status_interval` s (override to add fields)."""
        return ServiceStatus(role=self.role, id=self.ident, t=time.time(), queue_depth=self.queue_depth(),
                             queue_capacity=self.queue_capacity(), counters=dict(self.counters),
                             keys=self.status_keys)
