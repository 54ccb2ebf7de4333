"""The aggregator's ingest path after the fast-path changes: the in-order sequence shortcut accounts exactly as
`StreamSeq.see`, and over real Zenoh (127.0.0.1) a sample burst that overflows the bulk queue while the
processing thread is busy loses nothing silently (archived + reported lost == sent), with the control messages
(start, end) taking their own path."""

from __future__ import annotations

import random
import threading
from collections.abc import Sequence

from conftest import subscribed

from socnav_stream.aggregator.accounting import StreamSeq
from socnav_stream.aggregator.assembly import Rules
from socnav_stream.aggregator.core import Aggregator
from socnav_stream.aggregator.service import AggregatorService
from socnav_stream.bus import Inbound
from socnav_stream.testing import Clock, CollectingSink, wait_until
from socnav_stream.wire import keys
from socnav_stream.wire.messages import EpisodeClosed

ROBOT = ('{"v":1,"t":%.4f,"seq":%d,"x":%.4f,"y":0.5,"angle":0.0,"speed_x":0.5,"speed_y":0.0,"speed_a":0.1}')


def test_in_order_sequence_shortcut_accounts_like_the_full_check(tmp_path):
    rng = random.Random(5)
    seqs = []
    s = 0
    for _ in range(3000):  # mostly in order, with gaps, late fills, duplicates and a restart at 0
        r = rng.random()
        s = s + 1 if r < 0.85 else s + rng.randint(2, 6) if r < 0.92 else max(0, s - rng.randint(1, 8)) \
            if r < 0.995 else 0
        seqs.append(s)
    agg = Aggregator(tmp_path, CollectingSink(), rules=Rules(rate_limit=1e9, gap_window=1e9),
                     clock=Clock(start=0.0, wall=1.7e9))
    ref = StreamSeq()
    dup = filled = 0
    for i, seq in enumerate(seqs):
        t = float("%.4f" % (1.0 + 0.01 * i))
        agg.handle_sample("socnav/fa/r1/robot", (ROBOT % (t, seq, 0.0)).encode(), rx=t)
        verdict = ref.see(seq, t, t)
        dup += verdict.kind == "duplicate"
        filled += verdict.kind == "filled"
    got = agg.robots[("fa", "r1")].seq["robot"]
    assert (got.last, got.last_t, [(g.first, g.last) for g in got.gaps]) == \
        (ref.last, ref.last_t, [(g.first, g.last) for g in ref.gaps])
    assert agg.counters["duplicates"] == dup > 0 and agg.counters["recovered_samples"] == filled > 0


class _Held(AggregatorService):
    """An aggregator whose processing thread can be made to wait (so the bulk queue fills)."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.go = threading.Event()
        self.go.set()
        self.waiting = threading.Event()

    def handle_batch(self, batch: Sequence[Inbound]) -> None:
        if batch and not self.go.is_set():
            self.waiting.set()
            self.go.wait(30)
        super().handle_batch(batch)


def test_a_burst_over_the_queue_is_archived_or_reported_never_lost_silently(bus_pair, tmp_path):
    from socnav_stream.producer import Producer

    agg_session, robot_session = bus_pair
    closed = CollectingSink()
    sub = robot_session.declare_subscriber(keys.ALL_CLOSED, closed.on_sample)
    svc = _Held(agg_session, tmp_path / "archive", rules=Rules(rate_limit=1e9, idle_timeout=60), queue_size=40)
    svc.start()
    prod = Producer(robot_session, "fa", "r1", advanced=False)
    try:
        wait_until(lambda: subscribed(robot_session, keys.stream("fa", "r1", "robot")), 20,
                   message="the aggregator's subscription seen by the robot's session")
        prod.environment([[0.0, 0.0, 10.0, 0.0]], t=1000.0)
        prod.task(8.0, 8.0, task_id="t1", t=1000.0)
        prod.start(t=1000.0)
        wait_until(lambda: svc.core.open_episodes(), 20, message="the episode opened")
        n = 300
        svc.go.clear()
        prod.publish_raw("robot", (ROBOT % (1000.0, 0, 0.0)).encode())  # taken, then the thread waits
        wait_until(svc.waiting.is_set, 20, message="the processing thread busy")
        for k in range(1, n):
            prod.publish_raw("robot", (ROBOT % (1000.0 + 0.01 * k, k, 0.001 * k)).encode())
        wait_until(lambda: svc.queue_depth("bulk") + svc.counters["queue_dropped"] >= n - 1, 20,
                   message="every sample of the burst queued or dropped")
        assert svc.counters["queue_dropped"] > 0  # the burst did overflow the 40-item queue
        svc.go.set()
        wait_until(lambda: svc.queue_depth() == 0, 20, message="the queue drained")
        for k in range(n, n + 5):  # the stream goes on after the overflow
            prod.publish_raw("robot", (ROBOT % (1000.0 + 0.01 * k, k, 0.001 * k)).encode())
        prod.end("done", t=1000.0 + 0.01 * (n + 5))
        closed.wait_for(lambda s: s.decoded(EpisodeClosed, keys.ALL_CLOSED), 30, "the close")
    finally:
        svc.go.set()
        prod.close()
        svc.stop()
        sub.undeclare()
    ann = closed.decoded(EpisodeClosed, keys.ALL_CLOSED)[0]
    assert ann.reason == "done"  # the end arrived on the control path, after its samples
    dropped = svc.counters["queue_dropped_bulk"]
    assert ann.frames + ann.lost_samples == n + 5  # every sample archived or reported lost
    assert ann.lost_samples == dropped and svc.counters["lost"] == dropped


def test_a_gap_fetch_asks_the_producer_s_cache_and_its_replies_come_back_as_samples(bus_pair, tmp_path):
    """Over real Zenoh: `AggregatorService._fetch_gaps` (what `CausalOrder` asks for when a cached gap stays
    open) queries the robot stream's advanced publisher by sequence number; the five replies come back
    through the subscription's routing (duplicates here: already archived, so dropped by the sequence
    check), and the completed fetch is reported with what it returned."""
    from socnav_stream.producer import Producer

    agg_session, robot_session = bus_pair
    svc = AggregatorService(agg_session, tmp_path / "archive", rules=Rules(idle_timeout=60))
    svc.start()
    prod = Producer(robot_session, "fg", "r1")
    try:
        wait_until(lambda: subscribed(robot_session, keys.stream("fg", "r1", "robot")), 20,
                   message="the aggregator's subscription seen by the robot's session")
        prod.task(8.0, 8.0, task_id="t1", t=1000.0)
        prod.start(t=1000.0)
        for k in range(30):
            prod.robot(0.01 * k, 0.0, 0.0, t=1000.0 + 0.1 * k)
        def frames() -> int:
            state = svc.core.robots.get(("fg", "r1"))
            return len(state.episode.builder.robot_samples) if state and state.episode else 0

        wait_until(lambda: frames() == 30, 30, message="30 frames archived")
        before = svc.counters["duplicates"]
        svc._fetch_gaps([(keys.stream("fg", "r1", "robot"), 10, 14)])
        wait_until(lambda: svc.fetched == 5 and svc.counters["duplicates"] == before + 5, 30,
                   message=lambda: f"5 fetched duplicates (fetched {svc.fetched}, "
                                   f"duplicates {svc.counters['duplicates'] - before})")
        assert svc.counters["gap_fetches"] == 1
        assert frames() == 30
    finally:
        prod.close()
        svc.stop()
