"""What every exporter shares: key selection, a bounded inbox fed by Zenoh callbacks, one processing thread,
and the exporter's own status/liveliness.

Exporters are separate services: they see the system only through the published keys (ARCHITECTURE §5),
so this module imports `socnav_stream.wire` and `socnav_stream.bus` concepts and nothing of the aggregator
or the worker. Zenoh runs callbacks on one shared thread with a small FIFO (ECOSYSTEM_NOTES §1g), so the
callbacks here only append to a bounded queue; decoding, metrics and file I/O happen on the exporter thread.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections import OrderedDict
from collections.abc import Hashable, Sequence
from functools import partial
from typing import Any

from socnav_stream.errors import SocnavError
from socnav_stream.wire import keys
from socnav_stream.wire.codec import Rejection, encode
from socnav_stream.wire.messages import ServiceStatus

log = logging.getLogger("socnav.exporters")

#: The leaves an exporter can subscribe to, with the wildcard pattern covering all of each.
LEAF_PATTERNS: dict[str, str] = {
    "closed": keys.ALL_CLOSED,
    "score": keys.ALL_SCORES,
    "errors": keys.ALL_ERRORS,
    "svc-errors": keys.SERVICE_ERRORS,
    "status": keys.ALL_STATUS,
}
ROBOT_LEAVES = ("closed", "score", "errors")  # narrowed by --keys; the @svc leaves are service-wide
CLOSED_MAX_BYTES = 64 << 20  # announcements may carry the trajectory inline (the worker accepts as much)


class ExporterError(SocnavError):
    """An exporter cannot start as configured (bad key expression, missing package, locked directory...)."""


class KeySelection:
    """Which robot-level results an exporter processes, from user key expressions such as `socnav/fleetA/**`.

    Subscribing to a user's `socnav/fleetA/**` literally would also deliver every high-rate robot sample, so
    each expression is narrowed to the result leaves (its fleet and robot chunks kept, the rest wildcards),
    and received keys are checked against the user's expressions on the exporter thread. Overlapping
    subscriptions would deliver a sample twice, so overlapping narrowed patterns collapse into one.
    """

    def __init__(self, key_exprs: Sequence[str] | None = None) -> None:
        import zenoh

        self.exprs = tuple(key_exprs or ())
        try:
            self._kx = [zenoh.KeyExpr(k) for k in self.exprs]
        except Exception as exc:
            raise ExporterError(f"invalid key expression in {list(self.exprs)}: {exc}") from None
        if self.exprs and not any(self.subscriptions(ROBOT_LEAVES)):
            raise ExporterError(f"--keys {' '.join(self.exprs)} selects no closed/score/errors keys "
                                "(expected e.g. socnav/<fleet>/**)")

    @staticmethod
    def _narrow(kx: str, leaf: str) -> str:
        parts = kx.split("/")
        fleet = robot = "*"
        if len(parts) >= 3 and parts[1] != "**":
            fleet = parts[1]
            if len(parts) >= 4 and parts[2] != "**":
                robot = parts[2]
        if leaf == "errors":
            return keys.errors(fleet, robot)
        return keys.episode_key(fleet, robot, "*", leaf)

    def subscriptions(self, leaves: Sequence[str]) -> list[tuple[str, str]]:
        """(leaf, key expression) pairs to declare subscribers on; no two of one leaf intersect."""
        import zenoh

        out: list[tuple[str, str]] = []
        for leaf in leaves:
            if leaf not in ROBOT_LEAVES or not self.exprs:
                out.append((leaf, LEAF_PATTERNS[leaf]))
                continue
            pats: list[str] = []
            for user in self._kx:
                p = self._narrow(str(user), leaf)
                if user.intersects(zenoh.KeyExpr(p)) and p not in pats:
                    pats.append(p)
            kxs = [zenoh.KeyExpr(p) for p in pats]
            kept = [p for p, k in zip(pats, kxs, strict=True)
                    if not any(o is not k and o.includes(k) for o in kxs)]
            if any(zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b)) for i, a in enumerate(kept) for b in kept[i + 1:]):
                kept = [LEAF_PATTERNS[leaf]]
            out += [(leaf, p) for p in kept]
        return out

    def accepts(self, key: str) -> bool:
        if not self.exprs or key.startswith(f"{keys.ROOT}/@svc/"):
            return True
        return any(k.includes(key) for k in self._kx)


class Recent:
    """A bounded set of recently seen identities (LRU): duplicates are recognised without unbounded memory."""

    def __init__(self, maxlen: int) -> None:
        self.maxlen = maxlen
        self._d: OrderedDict[Hashable, None] = OrderedDict()

    def seen(self, item: Hashable) -> bool:
        """True if `item` was already seen; records it either way."""
        if item in self._d:
            self._d.move_to_end(item)
            return True
        self._d[item] = None
        if len(self._d) > self.maxlen:
            self._d.popitem(last=False)
        return False

    def __len__(self) -> int:
        return len(self._d)


def parse_hostport(text: str, default_port: int = 9464) -> tuple[str, int]:
    """`127.0.0.1:9464`, `[::1]:9464`, `:9464` or `0.0.0.0` → (host, port)."""
    host, sep, port = text.rpartition(":")
    if not sep or "]" in port:
        host, port = text, str(default_port)
    host = host.strip("[]") or "0.0.0.0"
    try:
        value = int(port)
    except ValueError:
        raise ExporterError(f"--listen {text!r}: expected HOST:PORT") from None
    if not 0 <= value <= 65535:
        raise ExporterError(f"--listen {text!r}: port out of range")
    return host, value


class BaseExporter:
    """A service that subscribes to result keys and hands each sample to `handle` on its own thread.

    Subclasses set `name` and `leaves` and implement `handle(leaf, key, payload)` (raising `Rejection` for a
    malformed message), optionally `open`/`close`, `on_malformed`, `on_dropped`, `tick` (about once a second)
    and `poll` (every loop).
    """

    name = "exporter"
    leaves: tuple[str, ...] = ()
    status_interval = 1.0

    def __init__(self, session: Any, *, key_exprs: Sequence[str] | None = None, ident: str | None = None,
                 queue_size: int = 10000, publish_status: bool = True) -> None:
        self.session = session
        self.selection = KeySelection(key_exprs)
        self.ident = keys.check_id(ident or f"{self.name}-{os.getpid()}", "exporter id")
        self.queue: queue.Queue[tuple[str, Any]] = queue.Queue(maxsize=queue_size)
        self.publish_status = publish_status
        self.counters: dict[str, int] = {"received": 0, "processed": 0, "malformed": 0, "dropped": 0,
                                         "filtered": 0, "internal_errors": 0}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._decls: list[Any] = []
        self._last_warning = 0.0
        self._suppressed = 0

    # ------------------------------------------------------------------ zenoh side (callbacks enqueue only)

    def _enqueue(self, leaf: str, sample: Any) -> None:
        try:
            self.queue.put_nowait((leaf, sample))
        except queue.Full:
            self.counters["dropped"] += 1
            self.on_dropped()

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> BaseExporter:
        self.open()
        try:
            for leaf, pattern in self.selection.subscriptions(self.leaves):
                self._decls.append(self.session.declare_subscriber(pattern, partial(self._enqueue, leaf)))
            self._decls.append(self.session.liveliness().declare_token(keys.alive("exporter", self.ident)))
            self._thread = threading.Thread(target=self._run, name=f"socnav-{self.ident}", daemon=True)
            self._thread.start()
        except BaseException:
            self.stop()  # release what open() took (HTTP port, file lock)
            raise
        return self

    def stop(self) -> None:
        """Undeclare first (nothing new arrives), then let the thread drain what is queued, then close."""
        for d in self._decls:
            try:
                d.undeclare()
            except Exception:  # the session may already be closed
                pass
        self._decls.clear()
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=60)
            self._thread = None
        self.close()

    def __enter__(self) -> BaseExporter:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ exporter thread

    def _run(self) -> None:
        next_tick = 0.0
        while True:
            try:
                leaf, sample = self.queue.get(timeout=0.1)
            except queue.Empty:
                if self._stop.is_set():
                    break
            else:
                self._process(leaf, sample)
            self._safe(self.poll)
            now = time.monotonic()
            if now >= next_tick:
                next_tick = now + self.status_interval
                self._safe(self.tick)
                if self.publish_status:
                    self._safe(self._publish_status)

    def _process(self, leaf: str, sample: Any) -> None:
        self.counters["received"] += 1
        try:
            key = str(sample.key_expr)
            payload = sample.payload.to_bytes()
        except Exception as exc:  # pragma: no cover - a broken sample object
            self._malformed(leaf, "?", f"unreadable sample: {exc}")
            return
        if not self.selection.accepts(key):
            self.counters["filtered"] += 1
            return
        try:
            self.handle(leaf, key, payload)
        except Rejection as rej:
            self._malformed(leaf, key, str(rej))
        except Exception:
            self.counters["internal_errors"] += 1
            log.exception("%s: failed to handle a sample on %s", self.ident, key)
        else:
            self.counters["processed"] += 1

    def _malformed(self, leaf: str, key: str, reason: str) -> None:
        self.counters["malformed"] += 1
        self.on_malformed(leaf)
        now = time.monotonic()
        if now - self._last_warning >= 5.0:  # a flood of bad messages must not become a flood of log lines
            more = f" ({self._suppressed} more since the last warning)" if self._suppressed else ""
            log.warning("%s: ignored a malformed %s message on %s: %s%s", self.ident, leaf, key, reason, more)
            self._last_warning, self._suppressed = now, 0
        else:
            self._suppressed += 1

    def _safe(self, fn: Any) -> None:
        try:
            fn()
        except Exception:
            self.counters["internal_errors"] += 1
            log.exception("%s: %s failed", self.ident, getattr(fn, "__name__", fn))

    def _publish_status(self) -> None:
        st = ServiceStatus(role="exporter", id=self.ident, t=time.time(), queue_depth=self.queue.qsize(),
                           queue_capacity=self.queue.maxsize, counters=dict(self.counters),
                           keys=",".join(self.selection.exprs) or None)
        try:
            self.session.put(keys.status("exporter", self.ident), encode(st))
        except Exception as exc:  # closing session: not worth more than a debug line
            log.debug("status publish failed: %s", exc)

    # ------------------------------------------------------------------ hooks

    def open(self) -> None:
        """Prepare resources before subscribing (files, HTTP server)."""

    def close(self) -> None:
        """Release resources after the thread has drained the queue."""

    def handle(self, leaf: str, key: str, payload: bytes) -> None:
        raise NotImplementedError

    def tick(self) -> None:
        """Periodic housekeeping on the exporter thread (about once a second)."""

    def poll(self) -> None:
        """Called on the exporter thread after every sample and at least every 0.1 s: must be cheap."""

    def on_malformed(self, leaf: str) -> None:
        """Called on the exporter thread for every malformed message."""

    def on_dropped(self) -> None:
        """Called from the Zenoh callback when the inbox is full: must be O(1) and never block."""


def parsed_ids(key: str, leaf: str) -> keys.ParsedKey:
    """The fleet/robot(/episode) of a result key, all valid ids, else a `Rejection` (counted as malformed)."""
    parsed = keys.parse(key)
    expected = {"errors": "errors"}.get(leaf, leaf)
    if parsed is None or parsed.kind != expected:
        raise Rejection("key", f"unexpected key {key!r} for a {leaf} message", "bad-key")
    for what, value in (("fleet", parsed.fleet), ("robot", parsed.robot), ("episode", parsed.episode)):
        if value is not None and not keys.is_id(value):
            raise Rejection("key", f"{what} {value!r} in the key is not a valid id", "bad-key")
    return parsed


def check_same_ids(parsed: keys.ParsedKey, msg: Any) -> None:
    """A message whose body names another robot or episode than its key is refused, not half-trusted."""
    for what in ("fleet", "robot", "episode"):
        want = getattr(parsed, what)
        if want is not None and getattr(msg, what) != want:
            raise Rejection(what, f"{what} {getattr(msg, what)!r} differs from the key's {want!r}", "bad-key")
