"""`bus.advanced.CausalOrder`: a producer's messages back in send order across its streams."""

from __future__ import annotations

import struct

from socnav_stream.bus.advanced import CausalOrder
from socnav_stream.bus.service import Inbound


def item(stream: str, counter: int, instance: bytes = b"i1") -> Inbound:
    return Inbound("sample", f"socnav/f/r/{stream}", b"", 0.0, 0, (instance, counter))


def test_new_producer_settles_then_releases_in_counter_order():
    order = CausalOrder(hold=3.0, settle=2.0)
    assert order.arrange([item("robot", 2), item("episode", 0), item("robot", 1)], now=0.0) == []
    out = order.arrange([], now=2.5)
    assert [i.extra[1] for i in out] == [0, 1, 2] and order.waiting() == 0


def test_a_gap_is_waited_for_then_given_up():
    order = CausalOrder(hold=3.0, settle=0.0)
    assert [i.extra[1] for i in order.arrange([item("robot", 0)], now=0.0)] == [0]
    assert order.arrange([item("robot", 2)], now=1.0) == []  # 1 missing: wait for recovery
    assert [i.extra[1] for i in order.arrange([item("robot", 1)], now=1.5)] == [1, 2]
    assert order.arrange([item("robot", 4)], now=2.0) == []
    assert [i.extra[1] for i in order.arrange([], now=5.5)] == [4]  # 3 never came: given up after `hold`
    assert order.gaps_given_up == 1


def test_drain_releases_everything_held_so_a_stop_loses_nothing():
    order = CausalOrder(hold=3.0, settle=2.0)
    assert order.arrange([item("task", 1), item("episode", 0), item("robot", 2)], now=0.0) == []
    assert [i.extra[1] for i in order.drain()] == [0, 1, 2] and order.waiting() == 0
    assert [i.extra[1] for i in order.arrange([item("robot", 3)], now=0.1)] == [3]  # after a drain: straight on


def test_a_gap_in_a_new_producers_history_is_waited_for_longer():
    """History arrives when Zenoh's history query completes (up to its timeout): a gap among a new producer's
    first items is held `history_hold`, not given up when settling ends."""
    order = CausalOrder(hold=3.0, settle=2.0, history_hold=10.0)
    assert order.arrange([item("episode", 0), item("robot", 2)], now=0.0) == []
    assert [i.extra[1] for i in order.arrange([], now=2.5)] == [0]  # 1 missing: still waited for
    assert order.arrange([], now=6.0) == []
    assert [i.extra[1] for i in order.arrange([item("robot", 1)], now=7.0)] == [1, 2]
    assert order.arrange([item("robot", 4)], now=8.0) == []  # a gap of live items: `hold`
    assert [i.extra[1] for i in order.arrange([], now=11.5)] == [4] and order.gaps_given_up == 1


STREAMS = ("robot", "humans", "objects", "task", "env", "episode")


class Sender:
    """Builds items as a producer sends them: robot-wide counter and send vector (`order_attachment`)."""

    def __init__(self, instance: bytes = b"v1") -> None:
        self.instance = instance
        self.counter = 0
        self.sent = [0] * len(STREAMS)

    def send(self, stream: str) -> Inbound:
        vec = struct.pack("<6I", *self.sent)
        self.sent[STREAMS.index(stream)] += 1
        self.counter += 1
        return Inbound("sample", f"socnav/f/r/{stream}", b"", 0.0, 0, (self.instance, self.counter - 1, vec))


def counters(items: list[Inbound]) -> list[int]:
    return [i.extra[1] for i in items]


def test_a_send_vector_holds_a_gap_as_long_as_a_stream_has_not_delivered_that_far():
    """The episode message follows robot #1: while the robot stream has not delivered past #0 the gap is
    certainly still coming (waited for beyond `hold`); once robot #2 came, the usual `hold` (from the held
    item's arrival) applies."""
    order = CausalOrder(hold=3.0, settle=0.0)
    p = Sender()
    r0, r1, e0, r2 = p.send("robot"), p.send("robot"), p.send("episode"), p.send("robot")
    assert counters(order.arrange([r0], now=0.0)) == [0]
    assert order.arrange([e0], now=0.1) == []
    assert order.arrange([], now=20.0) == []  # robot #1 has not come, and nothing after it on its stream
    assert counters(order.arrange([r2], now=20.1)) == [2, 3]  # delivered past it, `hold` long over
    assert order.gaps_given_up == 1
    assert counters(order.arrange([r1], now=23.3)) == [1]  # a straggler passes through (the seq check drops it)


def test_a_new_producer_s_late_history_is_waited_for_past_the_old_limits():
    """An aggregator restart: the episode stream's history (start, end) arrives at once, the robot
    stream's 8 s later (slower than `history_hold`): the end waits for the samples it follows."""
    order = CausalOrder(hold=3.0, settle=2.0, history_hold=6.0)
    p = Sender()
    task, start = p.send("task"), p.send("episode")
    robots = [p.send("robot") for _ in range(8)]
    end = p.send("episode")
    live = p.send("humans")
    assert order.arrange([task, start, end, live], now=0.0) == []  # a new producer: settling
    assert counters(order.arrange([], now=2.5)) == [0, 1]
    assert order.arrange([], now=7.5) == []  # robot samples 0..7 preceded the end and have not arrived
    assert counters(order.arrange(robots, now=8.0)) == list(range(2, 12))
    assert order.gaps_given_up == 0 and order.waiting() == 0


def test_a_stream_that_never_delivers_is_given_up_after_vector_hold():
    order = CausalOrder(hold=3.0, settle=2.0, vector_hold=30.0)
    p = Sender()
    first = p.send("robot")
    p.send("humans")  # never arrives, nor anything after it on that stream
    second = p.send("robot")
    assert order.arrange([first, second], now=0.0) == []
    assert counters(order.arrange([], now=2.5)) == [0]
    assert order.arrange([], now=29.0) == []
    assert counters(order.arrange([], now=30.5)) == [2] and order.gaps_given_up == 1


def test_a_producer_s_attachments_carry_its_send_vector(bus_pair):
    """The producer SDK on real Zenoh: each message's attachment has the counter and the send vector."""
    from socnav_stream.bus.advanced import read_order
    from socnav_stream.producer import Producer
    from socnav_stream.testing import wait_until

    services, robots = bus_pair
    seen: list[tuple[str, tuple]] = []
    sub = services.declare_subscriber("socnav/fv/rv/*", lambda s: seen.append((str(s.key_expr), read_order(s))))
    try:
        with Producer(robots, "fv", "rv", advanced=False) as prod:
            wait_until(lambda: prod._pubs["robot"].matching_status.matching, timeout=10, message="a subscriber")
            prod.task(4.0, 0.0)
            prod.start("e1")
            for k in range(3):
                prod.robot(0.1 * k, 0.0, 0.0)
            prod.end()
            wait_until(lambda: len(seen) == 6, timeout=10, message="six messages")
    finally:
        sub.undeclare()
    vectors = {(k.rsplit("/", 1)[1], o[1]): struct.unpack("<6I", o[2]) for k, o in seen}
    assert vectors[("task", 0)] == (0, 0, 0, 0, 0, 0)
    assert vectors[("episode", 1)] == (0, 0, 0, 1, 0, 0)
    assert vectors[("robot", 4)] == (2, 0, 0, 1, 0, 1)
    assert vectors[("episode", 5)] == (3, 0, 0, 1, 0, 1)


def test_an_item_the_subscriber_dropped_itself_counts_as_gone_for_its_stream():
    """Our own full queue dropped the robot stream's tail: reported with `dropped`, it no longer makes the
    `end` after it wait `vector_hold`, and `give_up_all` releases it."""
    order = CausalOrder(hold=3.0, settle=0.0, vector_hold=30.0)
    p = Sender()
    r0, r1, end = p.send("robot"), p.send("robot"), p.send("episode")
    assert counters(order.arrange([r0], now=0.0)) == [0]
    assert order.arrange([end], now=0.1) == []
    assert order.dropped(r1.key, r1.extra, now=0.6) == []
    assert counters(order.give_up_all(now=0.6)) == [2]  # known dropped: not held `vector_hold` for it
