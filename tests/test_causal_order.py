"""`bus.advanced.CausalOrder`: a producer's messages back in send order across its streams."""

from __future__ import annotations

import struct
import threading
import time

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
    # the straggler was sent before the episode message already applied: withheld, not applied out of place
    assert order.arrange([r1], now=23.3) == [] and order.take_stale() == [r1]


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
    vectors = {(k.rsplit("/", 1)[1], o[1]): struct.unpack_from("<6I", o[2]) for k, o in seen}
    assert all(struct.unpack_from("<6I", o[2], 24) == (0,) * 6 for _, o in seen)  # plain publishers: no cache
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


class CachedSender(Sender):
    """A producer with caches: its attachments carry each stream's cache depth after the send vector."""

    def __init__(self, instance: bytes = b"c1", depth: int = 100) -> None:
        super().__init__(instance)
        self.depth = struct.pack("<6I", *([depth] * len(STREAMS)))

    def send(self, stream: str) -> Inbound:
        item = super().send(stream)
        instance, counter, vec = item.extra
        item.extra = (instance, counter, vec + self.depth)
        return item


def test_a_resumed_producer_waits_for_its_late_history_however_late_the_live_samples_are():
    """An aggregator restart with a resume point (what the journal had): the live samples arrive first and
    all streams deliver past the gap, then the history fills it 20 s later (past `hold` and `history_hold`):
    nothing is given up, everything comes out in send order."""
    p = CachedSender()
    sent = [p.send(s) for s in ("task", "episode", "robot", "humans", "robot", "humans", "robot", "episode")]
    handled = 3  # task, start, robot #0 were journalled by the killed run
    order = CausalOrder(hold=3.0, settle=2.0, history_hold=6.0, vector_hold=30.0,
                        resume=lambda src, inst: [1, 0, 0, 1, 0, 1] if src == "socnav/f/r" else None)
    history, live = sent[:6], sent[6:]
    assert order.arrange(live, now=0.0) == [] and order.resumed == 1  # robot #2 + end: wait for #3..#5
    assert order.arrange([], now=19.0) == []
    out = order.arrange(history, now=20.0)
    assert counters(out) == [0, 1, 2, 3, 4, 5, 6, 7]  # duplicates pass through, then the missing ones, in order
    assert counters(out[handled:]) == [3, 4, 5, 6, 7] and order.gaps_given_up == 0


def test_a_gap_whose_messages_the_caches_no_longer_hold_is_given_up_at_once():
    """The producer's caches hold 1 message per stream: the robot messages missing since the resume point
    were gone from its cache when it was first seen, so the gap is not waited for (the seq check reports
    it). With 2, robot #9 could still come: it is waited for."""
    p = CachedSender(depth=1)
    for _ in range(10):
        p.send("robot")
    late = [p.send("robot") for _ in range(2)]
    order = CausalOrder(hold=3.0, settle=2.0, vector_hold=30.0, resume=lambda src, inst: [3, 0, 0, 0, 0, 0])
    assert counters(order.arrange(late, now=0.0)) == [10, 11]
    assert order.gaps_given_up == 1 and order.gaps_gone == 1
    p = CachedSender(b"c2", depth=2)
    sent = [p.send("robot") for _ in range(12)]
    order = CausalOrder(hold=3.0, settle=2.0, vector_hold=30.0, resume=lambda src, inst: [3, 0, 0, 0, 0, 0])
    assert order.arrange(sent[10:], now=0.0) == [] and order.arrange([], now=10.0) == []
    assert counters(order.arrange([sent[9]], now=11.0)) == [9, 10, 11] and order.gaps_gone == 1


def test_a_cached_gap_that_never_comes_is_given_up_after_cached_hold_and_a_miss_ends_it_sooner():
    p = CachedSender()
    first = p.send("robot")
    p.send("humans")  # recoverable (cached) but never arrives
    rest = [p.send("robot") for _ in range(2)]
    order = CausalOrder(hold=3.0, settle=0.0, vector_hold=10.0, cached_hold=30.0)
    assert counters(order.arrange([first], now=0.0)) == [0]
    assert order.arrange(rest, now=0.1) == []
    assert order.arrange([], now=10.0) == []  # past `hold` and `vector_hold`: still cached, still waited for
    order.link(False, now=20.0)
    assert order.arrange([], now=40.0) == []  # cut off from the bus: waited for without limit
    order.link(True, now=45.0)
    assert order.arrange([], now=74.9) == []  # `cached_hold` counts from the link's return
    assert counters(order.arrange([], now=75.1)) == [2, 3] and order.gaps_given_up == 1
    assert ("socnav/f/r/humans", 0, 0) in order.take_fetches()  # asked of the cache meanwhile
    q = CachedSender(b"c2")
    first = q.send("robot")
    q.send("humans")
    later = q.send("robot")
    assert counters(order.arrange([first], now=80.0)) == [0]
    assert order.arrange([later], now=80.1) == []
    assert order.give_up(later.key, now=81.0) == []  # a miss reported by Zenoh: asked of the cache instead
    assert order.take_fetches() == [("socnav/f/r/humans", 0, 0)]
    # an empty reply proves nothing (the query may not have reached the publisher): still waited for
    assert order.fetched("socnav/f/r/humans", 0, 0, set(), now=81.5) == [] and order.gaps_gone == 0
    # a reply that starts later proves what is before it gone
    assert counters(order.fetched("socnav/f/r/humans", 0, 1, {1}, now=82.0)) == [2]
    assert order.gaps_gone == 1


def test_an_empty_fetch_waits_and_the_newest_send_vector_proves_an_evicted_gap_gone():
    """A gap whose fetch came back empty (an outage: the query never reached the publisher) is not given
    up; once a newer message's send vector shows that stream's cache has moved past the gap (more than its
    depth sent since), the gap is given up at once."""
    p = CachedSender(depth=3)
    first = p.send("robot")
    p.send("humans")  # lost
    later = p.send("robot")
    order = CausalOrder(hold=3.0, settle=0.0, vector_hold=30.0)
    assert counters(order.arrange([first], now=0.0)) == [0]
    assert order.arrange([later], now=0.1) == []
    assert order.fetched("socnav/f/r/humans", 0, 0, set(), now=1.5) == [] and order.gaps_gone == 0
    humans = [p.send("humans") for _ in range(2)]  # humans #1, #2: the cache (depth 3) still holds #0
    assert order.arrange(humans, now=2.0) == [] and order.gaps_gone == 0
    humans.append(p.send("humans"))  # humans #3: sent after 4 humans, #0 is out of the cache
    newest = p.send("robot")
    out = order.arrange([humans[-1], newest], now=2.5)
    assert counters(out) == [2, 3, 4, 5, 6] and order.gaps_gone == 1 and order.waiting() == 0


def test_held_items_beyond_the_budget_are_released_with_their_gaps_given_up():
    p = CachedSender()
    p.send("robot")  # never arrives: everything after waits
    held = [p.send("robot") for _ in range(10)]
    order = CausalOrder(hold=3.0, settle=0.0, vector_hold=30.0, max_held=8,
                        resume=lambda src, inst: [0] * 6)
    out = order.arrange(held, now=0.0)
    assert counters(out) == list(range(1, 11)) and order.overflows == 1 and order.waiting() == 0


def test_a_gap_still_open_after_fetch_after_is_asked_of_the_caches_by_sequence_number():
    """Zenoh's subscriber may drop a publisher's late history: a cached gap still open after `fetch_after`
    s is handed out (`take_fetches`) as stream key + own index range, at most every `refetch` s."""
    p = CachedSender()
    sent = [p.send(s) for s in ("task", "episode", "robot", "humans", "robot", "humans", "robot")]
    order = CausalOrder(hold=3.0, settle=2.0, vector_hold=30.0, fetch_after=1.0, refetch=5.0,
                        resume=lambda src, inst: [1, 0, 0, 1, 0, 1])  # task, start, robot #0 handled
    assert order.arrange([sent[6]], now=0.0) == []  # humans #0, robot #1, humans #1 missing before robot #2
    assert order.arrange([], now=0.5) == [] and order.take_fetches() == []
    assert order.arrange([], now=1.2) == []
    assert order.take_fetches() == [("socnav/f/r/robot", 1, 1), ("socnav/f/r/humans", 0, 1)]
    assert order.arrange([], now=3.0) == [] and order.take_fetches() == []  # not again before `refetch`
    assert order.arrange([], now=6.5) == [] and order.take_fetches() == []  # nor while those are outstanding
    for key, first, last in [("socnav/f/r/robot", 1, 1), ("socnav/f/r/humans", 0, 1)]:
        assert order.fetched(key, first, last, (), now=6.6) == []  # completed, nothing returned (an outage)
    assert order.arrange([], now=6.7) == [] and len(order.take_fetches()) == 2  # asked again
    for key, first, last in [("socnav/f/r/robot", 1, 1), ("socnav/f/r/humans", 0, 1)]:
        order.fetched(key, first, last, (), now=6.8)
    order.fetch_soon(now=7.0)  # e.g. the link came back: what was asked while it was down is asked again...
    assert order.arrange([], now=7.5) == [] and order.take_fetches() == []
    assert order.arrange([], now=8.1) == [] and len(order.take_fetches()) == 2  # ...`fetch_after` s later
    assert counters(order.arrange(sent[3:6], now=8.5)) == [3, 4, 5, 6]  # the replies fill it, in order


def test_a_producer_s_cache_answers_a_fetch_by_its_stream_indices(bus_pair):
    """On real Zenoh: `fetch_selector` asks a producer's advanced publisher for cached messages by their
    per-publisher sequence numbers, which are the stream's own indices in the send vector."""
    import zenoh

    from socnav_stream.bus.advanced import fetch_selector, read_order
    from socnav_stream.producer import Producer
    from socnav_stream.testing import wait_until

    services, robots = bus_pair
    with Producer(robots, "ff", "rf") as prod:
        prod.task(4.0, 0.0)
        for k in range(30):
            prod.robot(0.01 * k, 0.0, 0.0)
        got: list[tuple[int, int]] = []

        def on_reply(reply):
            if reply.ok is not None:
                order = read_order(reply.ok)
                got.append((struct.unpack_from("<6I", order[2])[0], order[1]))

        def ask():
            got.clear()
            services.get(fetch_selector("socnav/ff/rf/robot", 10, 14), on_reply, target=zenoh.QueryTarget.ALL,
                         consolidation=zenoh.ConsolidationMode.NONE, accept_replies=zenoh.ReplyKeyExpr.ANY,
                         timeout=5.0)
            time.sleep(0.5)
            return len(got) == 5

        wait_until(ask, timeout=20, message="five cached robot samples")
    assert sorted(got) == [(i, i + 1) for i in range(10, 15)]  # own index i, robot-wide counter i + 1 (task first)


def test_an_item_our_own_queue_dropped_is_fetched_again_not_given_up_when_the_cache_holds_it():
    """With cache depths, a message this subscriber dropped itself (full queue) is still in the producer's
    cache: `give_up_all` does not release the items behind it (an `end` would overtake its samples); the
    gap is asked of the cache like any other."""
    order = CausalOrder(hold=3.0, settle=0.0, vector_hold=30.0, fetch_after=1.0)
    p = CachedSender()
    r0, r1, end = p.send("robot"), p.send("robot"), p.send("episode")
    assert counters(order.arrange([r0], now=0.0)) == [0]
    assert order.arrange([end], now=0.1) == []
    assert order.dropped(r1.key, r1.extra, now=0.2) == []
    assert order.give_up_all(now=0.2) == [] and order.gaps_given_up == 0
    assert order.arrange([], now=1.5) == [] and order.take_fetches() == [("socnav/f/r/robot", 1, 1)]
    assert counters(order.arrange([r1], now=1.8)) == [1, 2]


def test_a_straggler_sent_before_a_released_end_is_withheld_and_one_of_the_same_episode_passes():
    """A gap given up lets the episode's `end` and the next `start` go ahead; its samples arriving later
    would land in the next episode: they are withheld (`take_stale`). A straggler with no control message
    released after it still belongs to the open episode and passes; a plain duplicate passes too."""
    p = Sender()
    r0, r1, r2, end, start, r3 = (p.send(s) for s in ("robot", "robot", "robot", "episode", "episode", "robot"))
    order = CausalOrder(hold=3.0, settle=0.0)
    assert counters(order.arrange([r0], now=0.0)) == [0]
    assert order.arrange([r2], now=0.1) == []  # robot #1 missing
    assert counters(order.arrange([], now=3.2)) == [2] and order.gaps_given_up == 1
    assert counters(order.arrange([r1], now=3.3)) == [1] and order.take_stale() == []  # same episode: passes
    q = Sender(b"v2")
    q0, q1, q2, qend, qstart, q3 = (q.send(s) for s in ("robot", "robot", "robot", "episode", "episode", "robot"))
    assert counters(order.arrange([q0], now=10.0)) == [0]
    assert order.arrange([q2, qend, qstart, q3], now=10.1) == []  # robot #1 missing
    assert counters(order.arrange([], now=13.2)) == [2, 3, 4, 5]  # given up: end, start go ahead
    assert order.arrange([q1], now=13.3) == [] and order.take_stale() == [q1]  # sent before the end: withheld
    assert order.take_stale() == []
    assert counters(order.arrange([q0, qend], now=13.4)) == [0, 3]  # duplicates of released items pass
    del end, start, r3


def test_a_late_subscriber_s_history_is_bounded_per_publisher_and_the_rest_is_fetched_by_number(bus_pair):
    """On real Zenoh: an advanced subscriber joining late with `history_samples=5` gets each producer
    stream's last 5 messages as history (a restarted aggregator does not replay every cache in full); the
    older ones are still in the cache and come back by sequence number (`fetch_cached`)."""
    from socnav_stream.bus.advanced import declare_subscriber, fetch_cached, read_order
    from socnav_stream.producer import Producer
    from socnav_stream.testing import wait_until

    services, robots = bus_pair
    with Producer(robots, "fh", "rh") as prod:
        for k in range(40):
            prod.robot(0.01 * k, 0.0, 0.0)
        time.sleep(0.5)
        seen: list[int] = []

        def own(sample) -> int:
            return struct.unpack_from("<6I", read_order(sample)[2])[0]

        sub = declare_subscriber(services, "socnav/fh/**", lambda s: seen.append(own(s)), history_samples=5)
        try:
            wait_until(lambda: len(seen) >= 5, timeout=20, message="the late joiner's history")
            time.sleep(1.0)  # nothing more comes
            assert sorted(seen) == [35, 36, 37, 38, 39]
            fetched: list[int] = []
            done = threading.Event()
            fetch_cached(services, "socnav/fh/rh/robot", 0, 34, lambda s: fetched.append(own(s)), done.set)
            assert done.wait(15) and sorted(fetched) == list(range(35))
        finally:
            sub.undeclare()
