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
