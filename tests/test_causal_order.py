"""`bus.advanced.CausalOrder`: a producer's messages back in send order across its streams."""

from __future__ import annotations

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
