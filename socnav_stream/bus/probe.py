"""Is anyone listening? Zenoh-free answers for the CLI: live aggregators (their liveliness tokens) and
whether any subscriber matches a key (publisher matching status), plus opening a session that waits
for its router instead of failing when a service starts first.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from typing import Any

from socnav_stream.errors import BusError
from socnav_stream.wire import keys


def alive(session: Any, role: str, timeout: float = 1.0) -> list[str]:
    """Ids of the live services of `role` ("aggregator", "worker", "exporter", "robot"), from their tokens.

    :param session: an open Zenoh session.
    :param role: one of `wire.keys.ROLES`.
    :param timeout: seconds to wait for the liveliness replies.
    """
    out = []
    prefix = keys.alive(role)
    for reply in session.liveliness().get(keys.alive(role, "**"), timeout=timeout):
        ok = getattr(reply, "ok", None)
        if ok is not None:
            key = str(ok.key_expr)
            out.append(key[len(prefix):].lstrip("/") if key.startswith(prefix) else key)
    return sorted(set(out))


def aggregators_alive(session: Any, timeout: float = 1.0) -> list[str]:
    """Ids of the live aggregators (`alive(session, "aggregator", timeout)`)."""
    return alive(session, "aggregator", timeout)


class Listeners:
    """Whether any subscriber matches a key expression now (Zenoh publisher matching status).

    Declares a publisher that never publishes; `matched` asks Zenoh whether a subscriber anywhere in
    the network (this process included) matches `key_expr`.

    :param session: an open Zenoh session.
    :param key_expr: the key a producer publishes on, e.g. `keys.stream(fleet, robot, "robot")`.
    """

    def __init__(self, session: Any, key_expr: str) -> None:
        self.key_expr = key_expr
        self._pub = session.declare_publisher(key_expr)

    @property
    def matched(self) -> bool:
        try:
            return bool(self._pub.matching_status.matching)
        except Exception:  # the session is closing
            return False

    def wait(self, timeout: float) -> bool:
        """True as soon as a subscriber matches, False after `timeout` s without one."""
        deadline = time.monotonic() + timeout
        while not self.matched:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.05)
        return True

    def close(self) -> None:
        try:
            self._pub.undeclare()
        except Exception:  # already gone with its session
            pass


def _unreachable(exc: BaseException) -> bool:
    text = str(exc).lower()
    return "unable to connect" in text or "connection refused" in text or "timed out" in text


def open_with_retry(opener: Callable[[], Any], what: str, *, retry: float = 1.0, max_retry: float = 10.0,
                    log: Callable[[str], None] | None = None) -> Any:
    """Call `opener()` until it returns a session; while the endpoint is unreachable (router not up yet)
    retry with a growing delay, saying so once. Other errors (malformed config) raise at once.

    :param opener: opens the session (e.g. `lambda: open_bus(args)`); raises `BusError` on failure.
    :param what: the endpoints, for the message.
    :param retry: first delay in s; doubles up to `max_retry`.
    :param log: where the one-line notices go (default: stderr).
    """
    say = log or (lambda m: print(m, file=sys.stderr, flush=True))
    delay, told = retry, False
    while True:
        try:
            session = opener()
        except BusError as exc:
            if not _unreachable(exc):
                raise
            if not told:
                say(f"socnav: waiting for {what} (not reachable yet; retrying, Ctrl-C to give up)")
                told = True
            time.sleep(delay)
            delay = min(max_retry, delay * 2)
            continue
        if told:
            say(f"socnav: connected to {what}")
        return session


def open_bus_retrying(args: argparse.Namespace) -> Any:
    """`bus.cli.open_bus(args)`, waiting for the router when `--connect` endpoints are not up yet."""
    from socnav_stream.bus.cli import open_bus

    if not getattr(args, "connect", None):
        return open_bus(args)
    return open_with_retry(lambda: open_bus(args), ", ".join(args.connect))
