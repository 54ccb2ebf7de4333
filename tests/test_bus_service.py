"""BusService, the shared service skeleton, on real Zenoh sessions over loopback."""

from __future__ import annotations

import json
import threading
from collections.abc import Sequence

import pytest

from socnav_stream.bus import BusService, Inbound, keyexpr, open_session
from socnav_stream.errors import BusError
from socnav_stream.testing import CollectingSink, wait_until
from socnav_stream.wire import keys


class Recorder(BusService):
    """Records every batch; can be held (the processing thread waits) to let queues fill."""

    def __init__(self, session, **kw) -> None:
        super().__init__(session, role="worker", **kw)
        self.batches: list[list[Inbound]] = []
        self.hold = threading.Event()
        self.hold.set()
        self.held = threading.Event()
        self.ticks = 0

    def on_start(self) -> None:
        self.subscribe("t/bulk/*", "bulk")
        self.subscribe("t/pri/*", "pri", priority=True)
        self.queryable("t/q/*", "query")
        self.watch_liveliness("t/alive/*")

    def handle_batch(self, batch: Sequence[Inbound]) -> None:
        if not self.hold.is_set():
            self.held.set()
            self.hold.wait(30)
        self.batches.append(list(batch))
        super().handle_batch(batch)

    def handle(self, item: Inbound) -> None:
        if item.kind == "query":
            item.extra.reply(item.key, b"answer:" + item.key.encode())
        if item.payload == b"boom":
            raise RuntimeError("a bug in a handler")

    def tick(self, now: float) -> None:
        self.ticks += 1

    def kinds(self) -> list[str]:
        return [i.kind for b in self.batches for i in b]


def _routed(b, *keys_: str) -> None:
    """Wait until a subscriber for each key is known to peer `b` (a put before the subscription has reached
    `b` goes nowhere)."""
    pubs = [b.declare_publisher(k) for k in keys_]
    try:
        wait_until(lambda: all(p.matching_status for p in pubs), 20, message=f"subscribers of {keys_} routed")
    finally:
        for p in pubs:
            p.undeclare()


def _warmed(b, svc: Recorder) -> int:
    """Put `t/bulk/warm` until the service has handled one, then return how many items it has handled.

    Under CPU load, a put right after `_routed` sometimes never reached the service (9 of 80 runs with
    both cores busy, then 0 of 80 with this warm-up first); the tests below count exact queue depths, so
    they start from a link that has carried a sample."""
    def seen() -> bool:
        return any(i.key == "t/bulk/warm" for batch in svc.batches for i in batch)

    for _ in range(20):
        b.put("t/bulk/warm", b"w")
        try:
            wait_until(seen, timeout=1.0)
            break
        except AssertionError:
            continue
    wait_until(seen, message="a warm-up sample handled")
    return len(svc.kinds())


def test_batches_priority_first_and_handler_errors_do_not_stop_it(bus_pair):
    a, b = bus_pair
    svc = Recorder(a, ident="w-prio").start()
    try:
        _routed(b, "t/bulk/x", "t/pri/x")
        warm = _warmed(b, svc)
        svc.hold.clear()
        b.put("t/bulk/first", b"1")  # the thread takes this and then waits in handle_batch
        wait_until(svc.held.is_set)
        for i in range(5):
            b.put(f"t/bulk/{i}", b"boom" if i == 2 else b"x")
        for i in range(3):
            b.put(f"t/pri/{i}", b"p")
        wait_until(lambda: svc.queue_depth() == 8)
        svc.hold.set()
        wait_until(lambda: len(svc.kinds()) == warm + 9)
        second = svc.batches[-1]
        assert [i.kind for i in second] == ["pri"] * 3 + ["bulk"] * 5  # one batch, priority first
        assert [i.key for i in second[:3]] == [f"t/pri/{i}" for i in range(3)]  # FIFO within a queue
        assert svc.counters["internal_errors"] == 1
        assert all(i.rx > 0 and i.rx_ns > 0 for i in second)
        assert svc.ticks > 0
    finally:
        svc.stop()


def test_overflow_is_counted_and_reported_as_own_drop(bus_pair):
    a, b = bus_pair
    errors = CollectingSink()
    sub = b.declare_subscriber(keys.SERVICE_ERRORS, errors.on_sample)
    svc = Recorder(a, ident="w-full", bulk_size=3).start()
    try:
        _routed(b, "t/bulk/x", "t/pri/x")
        warm = _warmed(b, svc)
        svc.hold.clear()
        b.put("t/bulk/first", b"1")
        wait_until(svc.held.is_set)
        for i in range(10):
            b.put(f"t/bulk/{i}", b"x")
        wait_until(lambda: svc.counters["queue_dropped"] == 7)
        assert svc.counters["queue_dropped_bulk"] == 7
        svc.hold.set()
        (rec,) = errors.wait_for(lambda s: s.json(keys.SERVICE_ERRORS), message="a queue-full error record")
        assert rec["kind"] == "queue-full" and "7" in rec["reason"] and rec["source"] == "w-full"
        wait_until(lambda: len(svc.kinds()) == warm + 4)
    finally:
        svc.stop()
        sub.undeclare()


def test_status_token_query_liveliness_and_stop_drains(bus_pair):
    a, b = bus_pair
    status = CollectingSink()
    sub = b.declare_subscriber(keys.status("worker", "w-st"), status.on_sample)
    svc = Recorder(a, ident="w-st").start()
    token = None
    try:
        st = status.wait_for(lambda s: s.json(keys.ALL_STATUS), message="a status message")[0]
        assert st["role"] == "worker" and st["id"] == "w-st" and st["queue_capacity"] == 30000
        wait_until(lambda: [r for r in b.liveliness().get(keys.alive("worker", "w-st"), timeout=1.0) if r.ok],
                   message="the service's liveliness token")
        replies = [r.ok.payload.to_bytes() for r in b.get("t/q/x", timeout=5.0) if r.ok is not None]
        assert replies == [b"answer:t/q/x"]
        token = b.liveliness().declare_token("t/alive/robot1")
        wait_until(lambda: "alive" in svc.kinds())
        token.undeclare()
        token = None
        wait_until(lambda: "lost" in svc.kinds())
        assert [i.key for b_ in svc.batches for i in b_ if i.kind == "lost"] == ["t/alive/robot1"]
        # stop drains what is queued before the token goes
        svc.hold.clear()
        b.put("t/bulk/first", b"1")
        wait_until(svc.held.is_set)
        for i in range(4):
            b.put(f"t/bulk/{i}", b"x")
        wait_until(lambda: svc.queue_depth() == 4)
        threading.Timer(0.2, svc.hold.set).start()
    finally:
        if token is not None:
            token.undeclare()
        svc.stop()
        sub.undeclare()
    assert [i.key for i in svc.batches[-1]] == [f"t/bulk/{i}" for i in range(4)]
    wait_until(lambda: not [r for r in b.liveliness().get(keys.alive("worker", "w-st"), timeout=1.0) if r.ok],
               message="the token gone after stop")


def test_publish_failures_are_counted_not_raised():
    session = open_session()
    svc = BusService(session, role="worker", ident="w-pub", publish_status=False, token=False)
    assert svc.publish("t/x", b"1") is True
    session.close()
    assert svc.publish("t/x", b"1") is False
    assert svc.counters["publish_failed"] == 1


def test_post_reaches_the_thread_and_get_returns_replies(bus_pair):
    a, b = bus_pair
    q = b.declare_queryable("t/srv/*", lambda query: (query.reply(str(query.key_expr), b"v"), query.drop()))
    svc = Recorder(a, ident="w-get").start()
    try:
        svc.post("internal", extra={"n": 1})
        wait_until(lambda: "internal" in svc.kinds())
        assert svc.get("t/srv/a", timeout=5.0) == [("t/srv/a", b"v")]
        assert svc.get("t/none/a", timeout=0.5) == []
        assert svc.alive_tokens(keys.alive("worker", "*")) == [keys.alive("worker", "w-get")]
    finally:
        svc.stop()
        q.undeclare()


def test_ids_and_key_expressions_are_checked():
    session = open_session()
    try:
        with pytest.raises(ValueError):
            BusService(session, role="worker", ident="../x")
        with pytest.raises(ValueError):
            BusService(session, role="worker", on_full="maybe")
    finally:
        session.close()
    assert keyexpr.includes("socnav/**", "socnav/a/b") and not keyexpr.includes("socnav/a/*", "socnav/**")
    assert keyexpr.intersects("socnav/*/r", "socnav/a/*")
    with pytest.raises(BusError):
        keyexpr.check("socnav//x")
    assert json.loads(json.dumps(keyexpr.check("socnav/a/**"))) == "socnav/a/**"
