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
import time
from collections import OrderedDict
from collections.abc import Hashable, Sequence
from typing import Any

from socnav_stream.bus import keyexpr
from socnav_stream.bus.service import BusService, Inbound
from socnav_stream.errors import BusError, ExporterError
from socnav_stream.wire import keys
from socnav_stream.wire.codec import Rejection

__all__ = ["BaseExporter", "ExporterError", "KeySelection", "Recent", "check_same_ids", "parse_hostport",
           "parsed_ids"]

log = logging.getLogger("socnav.exporters")

#: The leaves an exporter can subscribe to, with the wildcard pattern covering all of each.
LEAF_PATTERNS: dict[str, str] = {
    "closed": keys.ALL_CLOSED,
    "score": keys.ALL_SCORES,
    "provisional": keys.ALL_PROVISIONAL,
    "errors": keys.ALL_ERRORS,
    "svc-errors": keys.SERVICE_ERRORS,
    "status": keys.ALL_STATUS,
}
ROBOT_LEAVES = ("closed", "score", "errors", "provisional")  # narrowed by --keys; the @svc leaves are service-wide
CLOSED_MAX_BYTES = 64 << 20  # announcements may carry the trajectory inline (the worker accepts as much)


class KeySelection:
    """Which robot-level results an exporter processes, from user key expressions such as `socnav/fleetA/**`.

    Subscribing to a user's `socnav/fleetA/**` literally would also deliver every high-rate robot sample, so
    each expression is narrowed to the result leaves (its fleet and robot chunks kept, the rest wildcards),
    and received keys are checked against the user's expressions on the exporter thread. Overlapping
    subscriptions would deliver a sample twice, so overlapping narrowed patterns collapse into one.
    """

    def __init__(self, key_exprs: Sequence[str] | None = None) -> None:
        self.exprs = tuple(key_exprs or ())
        try:
            for k in self.exprs:
                keyexpr.check(k)
        except BusError as exc:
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
        out: list[tuple[str, str]] = []
        for leaf in leaves:
            if leaf not in ROBOT_LEAVES or not self.exprs:
                out.append((leaf, LEAF_PATTERNS[leaf]))
                continue
            pats: list[str] = []
            for user in self.exprs:
                p = self._narrow(user, leaf)
                if keyexpr.intersects(user, p) and p not in pats:
                    pats.append(p)
            kept = [p for i, p in enumerate(pats)
                    if not any(j != i and keyexpr.includes(o, p) for j, o in enumerate(pats))]
            if any(keyexpr.intersects(a, b) for i, a in enumerate(kept) for b in kept[i + 1:]):
                kept = [LEAF_PATTERNS[leaf]]
            out += [(leaf, p) for p in kept]
        return out

    def accepts(self, key: str) -> bool:
        if not self.exprs or key.startswith(f"{keys.ROOT}/@svc/"):
            return True
        return any(keyexpr.includes(k, key) for k in self.exprs)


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


class BaseExporter(BusService):
    """A `BusService` that subscribes to result keys and hands each message to `process` on its thread.

    Subclasses set `name` and `leaves` and implement `process(leaf, key, payload)` (raising `Rejection` for a
    malformed message), optionally `open`/`close` (before subscribing / after draining), `on_malformed`,
    `on_dropped`, `housekeeping` (about once a second) and `poll` (at least every 0.1 s).

    session: an open Zenoh session.
    key_exprs: user key expressions selecting robots (default: every fleet), see `KeySelection`.
    ident: exporter id for its status and liveliness token (default ``<name>-<pid>``).
    queue_size: capacity of each inbox queue (results; errors and status).
    publish_status: publish the exporter's own `ServiceStatus` every second.
    """

    name = "exporter"
    leaves: tuple[str, ...] = ()
    tick_interval = 0.1
    housekeeping_interval = 1.0
    _PRIORITY_LEAVES = frozenset({"closed", "score"})  # results never wait behind error or status floods

    def __init__(self, session: Any, *, key_exprs: Sequence[str] | None = None, ident: str | None = None,
                 queue_size: int = 10000, publish_status: bool = True) -> None:
        self.selection = KeySelection(key_exprs)
        counters = {"received": 0, "processed": 0, "malformed": 0, "dropped": 0, "filtered": 0,
                    "internal_errors": 0}
        super().__init__(session, role="exporter", ident=ident or f"{self.name}-{os.getpid()}",
                         priority_size=queue_size, bulk_size=queue_size, publish_status=publish_status,
                         counters=counters)
        self.status_keys = ",".join(self.selection.exprs) or None
        self._opened = False
        self._next_housekeeping = 0.0
        self._last_warning = 0.0
        self._suppressed = 0

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> BaseExporter:
        try:
            super().start()
        except BaseException:
            if self._opened:
                self._opened = False
                self.close()  # release what open() took (HTTP port, file lock)
            raise
        return self

    def on_start(self) -> None:
        self.open()
        self._opened = True
        for leaf, pattern in self.selection.subscriptions(self.leaves):
            self.subscribe(pattern, leaf, priority=leaf in self._PRIORITY_LEAVES)

    def on_stop(self) -> None:
        if self._opened:
            self._opened = False
            self.close()

    def __enter__(self) -> BaseExporter:
        return self.start()

    # ------------------------------------------------------------------ exporter thread

    def handle(self, item: Inbound) -> None:
        leaf, key = item.kind, item.key
        self.counters["received"] += 1
        if not self.selection.accepts(key):
            self.counters["filtered"] += 1
            return
        try:
            self.process(leaf, key, item.payload)
        except Rejection as rej:
            self._malformed(leaf, key, str(rej))
        except Exception:
            self.counters["internal_errors"] += 1
            log.exception("%s: failed to handle a sample on %s", self.ident, key)
        else:
            self.counters["processed"] += 1
        self._poll()

    def tick(self, now: float) -> None:
        self._poll()
        if now >= self._next_housekeeping:
            self._next_housekeeping = now + self.housekeeping_interval
            self.housekeeping()

    def _poll(self) -> None:
        try:
            self.poll()
        except Exception:
            self.counters["internal_errors"] += 1
            log.exception("%s: poll failed", self.ident)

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

    # ------------------------------------------------------------------ hooks

    def open(self) -> None:
        """Prepare resources before subscribing (files, HTTP server)."""

    def close(self) -> None:
        """Release resources after the thread has drained the queue."""

    def process(self, leaf: str, key: str, payload: bytes) -> None:
        """Handle one message of `leaf` received on `key`; raise `Rejection` if it is malformed."""
        raise NotImplementedError

    def housekeeping(self) -> None:
        """Periodic work on the exporter thread (about once a second)."""

    def poll(self) -> None:
        """Called on the exporter thread after every message and at least every 0.1 s: must be cheap."""

    def on_malformed(self, leaf: str) -> None:
        """Called on the exporter thread for every malformed message."""

    def on_dropped(self, queue: str) -> None:
        """Called from the Zenoh callback when the inbox is full: must be O(1) and never block."""
        self.counters["dropped"] += 1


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
