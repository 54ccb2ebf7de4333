"""Zenoh's own reliability machinery (`zenoh.ext` advanced pub/sub) for lossless producer streams.

* **Publishers** (`declare_publisher`, used by the producer SDK for every stream, samples and control):
  a bounded cache of the last samples (retransmission and history for late joiners), sample-miss
  detection (per-publisher sequence numbers plus a heartbeat carrying the last one, so a lost *tail* is
  noticed too) and publisher detection (a liveliness token under ``<key>/@adv/pub/<zid>/<eid>/...``).
* **Subscribers** (`declare_subscriber`, used through `BusService.subscribe_advanced`): recovery by
  heartbeat (or periodic queries), history for late joiners (detect late publishers and query their
  caches), delivery in sequence order per publisher, and a miss listener that names the publisher's
  key and how many samples could not be recovered.

Timestamping (ECOSYSTEM_NOTES §1b): a cache *without* miss detection needs the session's `timestamping`
enabled; with miss detection (always here) samples are sequenced and no timestamping is required. With
timestamping on the publisher's session, the subscriber's history is also limited by age (`max_age`).
Callbacks given to `declare_subscriber` run on Zenoh threads: they must only enqueue.
"""

from __future__ import annotations

import math
import struct
import threading
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from typing import Any

from socnav_stream.errors import BusError
from socnav_stream.wire.keys import STREAMS

ADV_MARK = "/@adv/"
"""The chunk zenoh.ext puts between a publisher's key and its liveliness token / cache queryable suffix."""


@dataclass(frozen=True)
class CachePolicy:
    """How much each advanced publisher keeps for retransmission, and how it announces its last sample.

    seconds: history kept per stream (default 30 s; a router outage or aggregator restart shorter than
        this loses nothing).
    rate: the highest sample rate (Hz) expected on one high-rate stream; the cache holds
        ``ceil(seconds * rate)`` samples, because Zenoh bounds caches by count, not age.
    control_samples: samples kept per control stream (task, env, episode: sporadic, so a count suffices).
    heartbeat: seconds between heartbeats carrying the last sequence number (how fast a lost tail is
        noticed and fetched); 0 disables miss detection (and with it retransmission).
    sporadic: send a heartbeat only when something was published since the last one (cheaper for idle
        streams; a lost tail is then recovered when the subscriber re-detects the publisher).
    """

    seconds: float = 30.0
    rate: float = 50.0
    control_samples: int = 256
    heartbeat: float = 1.0
    sporadic: bool = False

    def samples(self, bulk: bool) -> int:
        """Cache depth (samples) of one stream: high-rate (`bulk`) or control."""
        if bulk:
            return max(1, math.ceil(self.seconds * self.rate))
        return max(1, self.control_samples)


def is_zenoh_session(session: Any) -> bool:
    """Whether `session` is a real `zenoh.Session` (advanced declarations need one)."""
    import zenoh

    return isinstance(session, zenoh.Session)


def declare_publisher(session: Any, key: str, *, cache_samples: int, heartbeat: float = 1.0,
                      sporadic: bool = False, block: bool = True) -> Any:
    """An advanced publisher on `key` with a cache, miss detection and publisher detection.

    session: an open `zenoh.Session`.
    key: the key it publishes on.
    cache_samples: samples kept for retransmission / late-joiner history (>= 1).
    heartbeat: seconds between heartbeats (0: no miss detection; then the session must timestamp).
    sporadic: heartbeat only after new publications.
    block: congestion control BLOCK (a congested link slows the sender instead of dropping), else DROP.
    Raises BusError when Zenoh refuses the declaration (e.g. timestamping needed but off).
    """
    import zenoh
    from zenoh.ext import CacheConfig, MissDetectionConfig, RepliesConfig, declare_advanced_publisher

    cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
    miss = None
    if heartbeat > 0:
        miss = (MissDetectionConfig(heartbeat=None, sporadic_heartbeat=heartbeat) if sporadic
                else MissDetectionConfig(heartbeat=heartbeat, sporadic_heartbeat=None))
    try:
        return declare_advanced_publisher(
            session, key, congestion_control=cc, reliability=zenoh.Reliability.RELIABLE,
            cache=CacheConfig(max_samples=max(1, cache_samples),
                              replies_config=RepliesConfig(congestion_control=zenoh.CongestionControl.BLOCK)),
            sample_miss_detection=miss, publisher_detection=True)
    except Exception as exc:  # zenoh raises ZError with its reason
        raise BusError(f"cannot declare an advanced publisher on {key}: {exc}") from None


class PublisherKeys:
    """Maps advanced publishers' ids to their keys, from their liveliness tokens (publisher detection).

    A `Miss` names only the publisher's (zid, eid); this turns it back into the stream key it publishes on.
    `on_token` runs on a Zenoh thread: it only updates a dict under a lock.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._keys: dict[tuple[str, str], str] = {}

    def on_token(self, sample: Any) -> None:
        """Liveliness callback: remember ``<key>/@adv/pub/<zid>/<eid>/...`` as (zid, eid) → key."""
        token = str(sample.key_expr)
        base, sep, rest = token.partition(ADV_MARK)
        parts = rest.split("/")
        if not sep or len(parts) < 3 or parts[0] != "pub":
            return
        with self._lock:
            self._keys[(parts[1], parts[2])] = base
            if len(self._keys) > 200_000:  # publishers come and go; keep the map bounded
                self._keys.pop(next(iter(self._keys)))

    def key_of(self, zid: str, eid: str) -> str | None:
        """The key the publisher (zid, eid) publishes on, if its token was seen."""
        with self._lock:
            return self._keys.get((zid, eid))


class AdvancedSubscription:
    """An advanced subscriber with its miss listener and publisher watch; `undeclare()` releases all."""

    def __init__(self, subscriber: Any, listeners: list[Any]) -> None:
        self.subscriber = subscriber
        self._listeners = listeners

    def undeclare(self) -> None:
        """Undeclare the listeners first, then the subscriber (ECOSYSTEM_NOTES §1g: shutdown hangs)."""
        for d in [*self._listeners, self.subscriber]:
            try:
                d.undeclare()
            except Exception:  # already gone with a closed session
                pass
        self._listeners = []


def declare_subscriber(session: Any, key_expr: str, on_sample: Callable[[Any], None], *,
                       on_miss: Callable[[str, int], None] | None = None, history: bool = True,
                       history_age: float | None = 30.0, history_samples: int | None = None,
                       periodic_queries: float | None = None) -> AdvancedSubscription:
    """An advanced subscriber on `key_expr` that recovers missed samples from the publishers' caches.

    session: an open `zenoh.Session`.
    key_expr: what to subscribe to (e.g. ``socnav/fleetA/**``).
    on_sample: called (on a Zenoh thread: enqueue only) with every sample, in sequence order per publisher.
    on_miss: called (on a Zenoh thread: enqueue only) with (publisher key, count) for samples that could
        not be recovered; the key is ``@<zid>/<eid>`` if the publisher's token was never seen.
    history: detect late publishers and fetch their cached history (an aggregator that starts late or
        restarts gets what the caches still hold).
    history_age: fetch at most this many seconds of history (applies when the publisher's session
        timestamps its samples; else the cache depth bounds it).
    history_samples: fetch at most this many of each publisher's last samples as history (None: its whole
        cache).
    periodic_queries: recover by querying every this many seconds instead of by heartbeat (for
        publishers without heartbeat).
    Raises BusError when Zenoh refuses the declaration.
    """
    from zenoh.ext import HistoryConfig, RecoveryConfig, declare_advanced_subscriber

    recovery = (RecoveryConfig(periodic_queries=periodic_queries, heartbeat=None) if periodic_queries
                else RecoveryConfig(periodic_queries=None, heartbeat=True))
    hist = HistoryConfig(detect_late_publishers=True, max_age=history_age, max_samples=history_samples) \
        if history else None
    try:
        sub = declare_advanced_subscriber(session, key_expr, on_sample, history=hist, recovery=recovery,
                                          subscriber_detection=True)
    except Exception as exc:
        raise BusError(f"cannot declare an advanced subscriber on {key_expr}: {exc}") from None
    listeners: list[Any] = []
    if on_miss is not None:
        names = PublisherKeys()
        report = on_miss

        def miss(m: Any) -> None:
            zid, eid = str(m.source.zid), str(m.source.eid)
            report(names.key_of(zid, eid) or f"@{zid}/{eid}", int(m.nb))

        try:
            listeners.append(sub.detect_publishers(names.on_token, history=True))
            listeners.append(sub.sample_miss_listener(miss))
        except Exception as exc:
            AdvancedSubscription(sub, listeners).undeclare()
            raise BusError(f"cannot watch misses on {key_expr}: {exc}") from None
    return AdvancedSubscription(sub, listeners)


# ----------------------------------------------------------------------------- causal order across streams

def order_attachment(instance: bytes, counter: int, sent: Sequence[int] | None = None,
                     depth: bytes = b"") -> bytes:
    """The attachment a producer puts on every message: its instance id (8 bytes), robot-wide counter and,
    optionally, how many messages of each of its streams it had sent before this one (its send vector) and
    how many messages each stream's cache holds.

    instance: 8 random bytes chosen when the producer starts (a restarted robot is a new instance).
    counter: position of the message among *all* the producer's streams (0, 1, 2, ...).
    sent: messages sent before this one per stream, in `wire.keys.STREAMS` order (so this message's own
        index in its stream is ``sent[its stream]``); lets a subscriber tell a gap that Zenoh will still
        fill (a stream that has not delivered up to there) from one that is gone (`CausalOrder`).
    depth: `pack_depths` of each stream's cache depth (only with `sent`): with the send vector it says
        which messages the producer's caches still hold, so a gap is waited for exactly while its messages
        can still be recovered.
    """
    head = instance + counter.to_bytes(8, "little")
    return head if sent is None else head + struct.pack(f"<{len(sent)}I", *sent) + depth


def pack_depths(depths: Sequence[int]) -> bytes:
    """Each stream's cache depth (messages; 0: no cache), in `wire.keys.STREAMS` order, for `order_attachment`."""
    return struct.pack(f"<{len(depths)}I", *depths)


def fetch_selector(key: str, first: int, last: int) -> str:
    """The selector that asks the advanced publisher of stream `key` for its cached messages `first`..`last`
    (its per-publisher sequence numbers, which are the stream's own indices: inclusive)."""
    return f"{key}{ADV_MARK}pub/**?_sn={first}..{last}"


def fetch_cached(session: Any, key: str, first: int, last: int, on_sample: Callable[[Any], None],
                 on_done: Callable[[], None], timeout: float = 10.0) -> None:
    """Ask the advanced publisher of stream `key` for its cached messages `first`..`last` (`fetch_selector`).

    session: an open `zenoh.Session`. on_sample: called (on a Zenoh thread: enqueue only) with each cached
    sample returned; on_done: called once the query is over (all replies in, or `timeout` s). Returns at once.
    Raises BusError when the query cannot be sent (e.g. a closed session)."""
    import zenoh

    def on_reply(reply: Any) -> None:
        sample = reply.ok
        if sample is not None:
            on_sample(sample)

    try:
        session.get(fetch_selector(key, first, last), zenoh.handlers.Callback(on_reply, on_done),
                    target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                    accept_replies=zenoh.ReplyKeyExpr.ANY, timeout=timeout)
    except Exception as exc:
        raise BusError(f"cannot fetch {key} {first}..{last} from its cache: {exc}") from None


def read_order(sample: Any) -> tuple[bytes, int] | tuple[bytes, int, bytes] | None:
    """(instance, counter) or (instance, counter, packed send vector [+ cache depths]) from a sample's order
    attachment, or None (not from a `Producer`)."""
    att = sample.attachment
    if att is None:
        return None
    raw = att.to_bytes()
    if len(raw) == 16:
        return raw[:8], int.from_bytes(raw[8:], "little")
    if len(raw) > 16 and (len(raw) - 16) % 4 == 0:
        return raw[:8], int.from_bytes(raw[8:16], "little"), raw[16:]
    return None


def own_index(order: Any, index: int | None) -> int | None:
    """A message's own index in its stream, from its `read_order` attachment: position `index` (the
    stream's place in `wire.keys.STREAMS`) of its send vector; None without a vector or an index."""
    if index is None or order is None or len(order) != 3 or len(order[2]) < 4 * index + 4:
        return None
    return int.from_bytes(order[2][4 * index:4 * index + 4], "little")


_MAX_SKIPPED = 64  # given-up counter ranges remembered per producer (stragglers of older ones pass)


@dataclass
class _Source:
    instance: bytes
    next: int | None = None  # next counter to release (None: still settling)
    buf: dict[int, tuple[Any, float]] | None = None  # counter -> (item, arrival)
    since: float = 0.0  # when settling began
    settled: float = float("-inf")  # when a miss was reported (`give_up`): what arrived before waits for no gap
    known: list[int] | None = None  # per stream: newest own index received (or dropped by us) + 1
    last: Any = None  # the last item released in order (its send vector says what was delivered before `next`)
    done: list[int] | None = None  # per stream: messages before `next` (when `last` is None: a seed, a give-up)
    floor: list[int] | None = None  # per stream: indices below are no longer in the producer's cache
    fetched: float = float("-inf")  # when its missing messages were last asked of the caches (`take_fetches`)
    pending: int = 0  # fetches handed out whose completion (`fetched`) has not come back yet
    skipped: list[tuple[int, int]] | None = None  # counter ranges [a, b) given up (newest last, bounded)
    newest: int = -1  # the highest counter seen with a send vector and depths...
    newest_vec: bytes = b""  # ...and that vector: what each cache holds at least gone below (`_floor`)


class CausalOrder:
    """Puts one producer's messages back in the order it sent them, across its streams (issue 9).

    Each stream is its own publisher: after a router outage or an aggregator restart, Zenoh recovers each
    one from its cache independently, so an `end` may arrive before the episode's last robot samples, or
    the next episode's samples before it. Items carry the producer's robot-wide counter (`order_attachment`,
    `extra=(instance, counter[, send vector [+ cache depths]])`); `arrange` releases each producer's items
    in counter order, holding items behind a gap until it is filled (recovery), a miss is reported for the
    producer (`give_up`), or a time limit passes. Items without a counter pass straight through; an older
    counter (a duplicate from a history replay) passes through (the sequence check drops it), unless it is a
    straggler that would land out of its context (`barriers`).

    * **Exact waits** (producers of this package: send vector and cache depths). What was released says,
      per stream, which messages came before the gap; the head item's vector says which preceded it; the
      depths, the producer's first and newest messages seen and the fetches that returned something say
      which of the missing ones its caches can still hold. A gap is waited for while one of its messages
      can still be recovered: without limit while the link is down (`link`), else up to `cached_hold` s
      from the later of its arrival and the link's return; it is given up at once when none can (the
      sequence accounting reports them lost). Delivery order of
      history and live samples does not matter. A gap still open after `fetch_after` s is also asked of
      the caches directly (`take_fetches`: stream key and sequence range, every `refetch` s), because
      Zenoh's advanced subscriber silently drops a publisher's history that arrives after its first live
      sample (seen with 20 producers after a restart).
    * **Resuming**: `resume(producer key, instance)` may give, per stream, how many of the instance's
      messages were handled before this run (the aggregator's journal or sequence record): the producer is
      then not settled but continued, and its live messages wait for the missing ones (its cache's history).
    * Without cache depths: a gap is waited for up to `hold` s (up to `history_hold` s among the items of a
      new or restarted producer's first `settle` s, which are buffered: Zenoh delivers a publisher's
      history when the subscriber's history query completes, seconds on a busy machine), or up to
      `vector_hold` s while one stream has not delivered as far as the head item's send vector.

    hold: longest wait for a gap (s). settle: buffering of a new producer (s). history_hold: longest wait
    for a gap among a new producer's first items (s). vector_hold: longest wait for a gap whose messages are
    still coming (s; default the producers' 30 s cache). cached_hold: longest wait for a gap the caches
    still hold by the send vectors (s; the caches keep it up to their depth at the producer's rate: after a
    router outage the routes to them take tens of seconds to come back on a loaded machine).
    source_of: the producer key of an item (default: its key without the last chunk, i.e.
    ``socnav/<fleet>/<robot>``). streams: stream names in send-vector order. resume: see above (called on
    the caller's thread; None: every producer is settled). max_held: most items held across producers
    (memory budget); beyond it the producers holding most give up their gaps. fetch_after, refetch: see
    above (s). barriers: streams whose messages change the context of what follows (task, episode): a
    straggler of a gap given up that was sent before one of their messages already released is withheld
    (`take_stale`) instead of being applied out of its context (it would land in the next episode).
    """

    def __init__(self, hold: float = 3.0, settle: float = 2.0, max_sources: int = 100_000,
                 source_of: Callable[[str], str] | None = None, history_hold: float = 6.0,
                 vector_hold: float = 30.0, streams: Sequence[str] = STREAMS,
                 resume: Callable[[str, bytes], Sequence[int] | None] | None = None,
                 max_held: int = 300_000, fetch_after: float = 1.0, refetch: float = 5.0,
                 barriers: Sequence[str] = ("task", "episode"), cached_hold: float = 120.0) -> None:
        self.hold = hold
        self.settle = settle
        self.history_hold = max(history_hold, hold)
        self.vector_hold = vector_hold
        self.cached_hold = cached_hold
        self.max_sources = max_sources
        self.max_held = max_held
        self.source_of = source_of or (lambda key: key.rsplit("/", 1)[0])
        self.resume = resume
        self.fetch_after = fetch_after
        self.refetch = refetch
        self._fetches: list[tuple[str, int, int]] = []
        self._names = tuple(streams)
        self._streams = len(streams)
        self._unpack = struct.Struct(f"<{len(streams)}I").unpack_from
        self._stream_index = {name: i for i, name in enumerate(streams)}
        self._sources: dict[str, _Source] = {}
        self._barriers = tuple(self._stream_index[b] for b in barriers if b in self._stream_index)
        self.stale: list[Any] = []  # stragglers withheld (`take_stale`)
        self._down = False  # the subscriber is cut off from the bus (`link`)
        self._up_at = float("-inf")  # when it was last reconnected
        self.held = 0
        self.gaps_given_up = 0
        self.gaps_gone = 0  # of those: given up at once, their messages no longer cached
        self.resumed = 0
        self.overflows = 0

    def arrange(self, items: list[Any], now: float) -> list[Any]:
        """`items` (with `.key`, `.extra`) plus whatever became due, in release order."""
        out: list[Any] = []
        touched: dict[str, None] = {}  # in first-touch order: release order is deterministic
        for item in items:
            order = item.extra
            if not (isinstance(order, tuple) and len(order) in (2, 3) and isinstance(order[1], int)):
                out.append(item)
                continue
            instance, counter = order[0], order[1]
            key = item.key
            src = self.source_of(key)
            st = self._sources.get(src)
            if st is None or st.instance != instance:  # new or restarted producer: settle (or resume) first
                st = self._sources[src] = self._new_source(src, instance, key, order, now)
                if len(self._sources) > self.max_sources:
                    self._flush(next(iter(self._sources)), out)
            assert st.buf is not None
            if len(order) == 3:  # a send vector: this stream has delivered up to this message
                self._see(st, key, order[2])
                if counter > st.newest:
                    st.newest, st.newest_vec = counter, order[2]
            if st.next is not None and counter < st.next:
                # older than what was released: a duplicate, or a straggler of a gap given up (`_stale`)
                if st.skipped is not None and self._stale(st, counter, item):
                    self.stale.append(item)
                else:
                    out.append(item)
                continue
            if counter == st.next and not st.buf:  # the next one with nothing held: released at once
                st.next = counter + 1
                st.last = item
                out.append(item)
                continue
            if counter not in st.buf:
                st.buf[counter] = (item, now)
                self.held += 1
            touched[src] = None
        for src in touched:
            self._release(src, now, out)
        if self.held:
            for src, st in list(self._sources.items()):
                if st.buf and src not in touched:
                    self._release(src, now, out)
            if self.held > self.max_held:
                self._overflow(now, out)
        return out

    def _new_source(self, src: str, instance: bytes, key: str, order: tuple[Any, ...], now: float) -> _Source:
        st = _Source(instance, None, {}, now)
        vec = order[2] if len(order) == 3 else b""
        n = self._streams
        if len(vec) >= 8 * n:  # cache depths: what the caches held when this producer was first seen
            sent = list(self._unpack(vec))
            depth = self._unpack(vec, 4 * n)
            own = self._index(key)
            if own is not None:
                sent[own] += 1
            st.floor = [s - d for s, d in zip(sent, depth, strict=True)]
        if self.resume is not None:
            seed = self.resume(src, instance)
            if seed is not None and len(seed) == n:
                st.done = [max(0, int(v)) for v in seed]
                st.next = sum(st.done)  # a producer's counter is the sum of its send vector
                self.resumed += 1
        return st

    def give_up(self, key: str, now: float) -> list[Any]:
        """A miss was reported for the producer of `key`: release what waits behind its gaps now, unless
        the producer's caches can still hold what is missing (send vector and depths): then the gap is
        asked of them at once (`take_fetches`), and `fetched` says what is really gone."""
        out: list[Any] = []
        src = self.source_of(key)
        st = self._sources.get(src)
        if st is not None and st.buf:
            head = min(st.buf)
            item = st.buf[head][0]
            if st.next is not None and head != st.next and self._cached(st, item):
                if not self._asking(st, now):
                    self._want(src, st, item, now)
                return out
            st.settled = now  # everything held now waits for no gap any more
            self._release(src, now, out)
        return out

    def fetched(self, key: str, first: int, last: int, got: Collection[int], now: float) -> list[Any]:
        """A fetch of stream `key`'s messages `first`..`last` from the caches completed with `got` (own
        indices): what it did not return before the first one returned is gone from the cache (the
        sequence accounting reports it); returns what that releases. A fetch that returned nothing proves
        nothing (the query may not have reached the publisher: an outage, routes not yet restored): what the
        caches hold is then known only from the producer's newest send vector (`_floor`), and the gap waits
        up to `cached_hold` s for recovery or the next fetch."""
        out: list[Any] = []
        src = self.source_of(key)
        st = self._sources.get(src)
        idx = self._index(key)
        if st is None or st.floor is None or idx is None:
            return out
        if st.pending:
            st.pending -= 1
        if not got:
            return out
        gone_below = min(got)
        if gone_below > st.floor[idx]:
            st.floor[idx] = gone_below
        if st.buf:
            self._release(src, now, out)
        return out

    def give_up_all(self, now: float) -> list[Any]:
        """Release what waits behind every producer's gaps now (the subscriber knows they will not be filled,
        e.g. it dropped samples itself on a full queue); producers still settling keep settling, and so do
        producers whose caches can still hold what is missing (send vector and depths: a dropped message is
        fetched again from the cache, `take_fetches`). Call `dropped` first for the dropped items with send
        vectors, so what follows them waits for no more."""
        out: list[Any] = []
        if self.held:
            for src, st in self._sources.items():
                if st.buf and st.next is not None:
                    if self._cached(st, st.buf[min(st.buf)][0]) is not None:
                        continue  # exact mode (depths and a release point): fetched again, not given up
                    st.settled = now
                    self._release(src, now, out)
        return out

    def dropped(self, key: str, order: Any, now: float) -> list[Any]:
        """A producer item that the subscriber dropped itself (full queue): with a send vector it counts as
        delivered for its stream, so nothing waits `vector_hold` for it; returns what that releases."""
        out: list[Any] = []
        if not (isinstance(order, tuple) and len(order) == 3):
            return out
        src = self.source_of(key)
        st = self._sources.get(src)
        if st is None or st.instance != order[0]:
            return out
        self._see(st, key, order[2])
        if st.buf:
            self._ask_soon(st, now)  # asked of the caches again soon
            self._release(src, now, out)
        return out

    def _index(self, key: str) -> int | None:
        """The send-vector position of the stream `key` is on (its last chunk; None: not a stream)."""
        return self._stream_index.get(key[key.rfind("/") + 1:])

    def _see(self, st: _Source, key: str, vec: bytes) -> None:
        """Note that `key`'s stream delivered (or lost) the message with send vector `vec`."""
        idx = self._index(key)
        if idx is not None and 4 * idx + 4 <= len(vec):
            known = st.known
            if known is None:
                known = st.known = [0] * self._streams
            own = int.from_bytes(vec[4 * idx:4 * idx + 4], "little") + 1
            if own > known[idx]:
                known[idx] = own

    def _complete(self, st: _Source, item: Any) -> bool | None:
        """Whether every message that preceded `item` has been delivered or is gone (None: no vector)."""
        order = item.extra
        known = st.known
        if len(order) != 3 or known is None or len(order[2]) < 4 * self._streams:
            return None
        return all(a <= b for a, b in zip(self._unpack(order[2]), known, strict=True))

    def _done(self, st: _Source) -> list[int] | None:
        """Per stream, how many of the producer's messages came before `st.next` (None: unknown)."""
        last = st.last
        if last is None:
            return st.done
        order = last.extra
        if len(order) != 3 or len(order[2]) < 4 * self._streams:
            return None
        done = list(self._unpack(order[2]))
        own = self._index(last.key)
        if own is None:
            return None
        done[own] += 1
        return done

    def _floor(self, st: _Source) -> list[int] | None:
        """Per stream, the index below which the producer's cache certainly holds nothing any more: the
        floor seen so far, raised by the newest send vector (a cache of depth d after s messages holds only
        the last d). None: no depths."""
        floor = st.floor
        if floor is None:
            return None
        vec = st.newest_vec
        n = self._streams
        if len(vec) < 8 * n:
            return floor
        for t, (sent, depth) in enumerate(zip(self._unpack(vec), self._unpack(vec, 4 * n), strict=True)):
            if depth and sent - depth > floor[t]:
                floor[t] = sent - depth
        return floor

    def _cached(self, st: _Source, item: Any) -> bool | None:
        """Whether a message missing before `item` (the head of the held items) can still come from the
        producer's caches (False: all are gone; None: unknown, no depths or no release point)."""
        order = item.extra
        if st.floor is None or len(order) != 3 or len(order[2]) < 8 * self._streams:
            return None
        floor = self._floor(st)
        assert floor is not None
        done = self._done(st)
        if done is None:
            return None
        vec = order[2]
        depth = self._unpack(vec, 4 * self._streams)
        for t, before in enumerate(self._unpack(vec)):
            if max(done[t], floor[t]) < before:  # stream t misses messages its cache still held
                return True if depth[t] else None  # no cache on that stream: nothing says they come
        return False

    def _asking(self, st: _Source, now: float) -> bool:
        """Whether an earlier fetch of the producer's gaps is still outstanding (its replies may still be
        queued behind a backlog: asking again would only add to it), for at most `6 * refetch` s."""
        return st.pending > 0 and now - st.fetched < 6 * self.refetch

    def _want(self, src: str, st: _Source, item: Any, now: float) -> None:
        """Ask for every message missing before the newest held item that the caches can still hold
        (`take_fetches`): per stream, from what was released up to its first held message."""
        done, floor, buf = self._done(st), self._floor(st), st.buf
        if done is None or floor is None or not buf:
            return
        st.fetched = now
        n, names, unpack = self._streams, self._names, self._unpack
        top = buf[max(buf)][0]
        upto = list(unpack(top.extra[2]))  # per stream: messages sent before the newest held item...
        own = self._index(top.key)
        if own is not None:
            upto[own] += 1  # ...and the newest itself
        for held, _arrived in buf.values():  # a stream's first held message ends its missing range
            t = self._index(held.key)
            order = held.extra
            if t is not None and len(order) == 3 and len(order[2]) >= 4 * n:
                i = int.from_bytes(order[2][4 * t:4 * t + 4], "little")
                if i < upto[t]:
                    upto[t] = i
        depth = unpack(item.extra[2], 4 * n)
        for t in range(n):
            first = max(done[t], floor[t])
            if depth[t] and first < upto[t]:
                self._fetches.append((f"{src}/{names[t]}", first, upto[t] - 1))
                st.pending += 1

    def link(self, up: bool, now: float) -> None:
        """The subscriber lost (`up` False) or regained its connection to the bus at `now`. While it is down,
        gaps the caches can still fill are not given up; when it returns, their `cached_hold` starts again
        and they are asked of the caches `fetch_after` s later (`fetch_soon`)."""
        if up and self._down:
            self._up_at = now
            self.fetch_soon(now)
        self._down = not up

    def fetch_soon(self, now: float) -> None:
        """Ask again for every open gap `fetch_after` s from `now` (not `refetch` s after the last ask): e.g.
        when the link comes back, because fetches asked while it was down could not reach the caches."""
        for st in self._sources.values():
            self._ask_soon(st, now)

    def _ask_soon(self, st: _Source, now: float) -> None:
        """Let the producer's open gaps be asked of the caches `fetch_after` s from `now` at the latest."""
        at = now - self.refetch + self.fetch_after
        if st.fetched > at:
            st.fetched = at

    def take_fetches(self) -> list[tuple[str, int, int]]:
        """Gaps to ask of the producers' caches now: (stream key, first, last own index, inclusive). The
        caller queries ``<key>/@adv/pub/**?_sn=<first>..<last>`` (`fetch_selector`), feeds the replies in
        like samples (`arrange` puts them in place), then reports each fetch's completion with `fetched`
        (also one it did not send, with nothing returned): until then the producer is not asked again."""
        out = self._fetches
        if out:
            self._fetches = []
        return out

    def _stale(self, st: _Source, counter: int, item: Any) -> bool:
        """Whether `item` (counter below the release point) is a straggler of a gap given up that was sent
        before a message of a `barriers` stream already released (e.g. a sample of an episode whose `end`
        went ahead of it): applying it now would put it in the wrong context."""
        skipped = st.skipped
        assert skipped is not None
        if not any(a <= counter < b for a, b in skipped):
            return False  # a duplicate of something released: passes (the sequence check drops it)
        order = item.extra
        done = self._done(st)
        if done is None or len(order) != 3 or len(order[2]) < 4 * self._streams:
            return False
        vec = self._unpack(order[2])
        return any(vec[t] < done[t] for t in self._barriers)

    def take_stale(self) -> list[Any]:
        """Stragglers withheld since the last call (`barriers`): each missed its place for good; the caller
        counts and reports them (their sequence numbers stay gaps, so the sequence accounting reports them
        lost from their episode)."""
        out = self.stale
        if out:
            self.stale = []
        return out

    def _start_at(self, st: _Source, head: int) -> None:
        """Release from `head` on (settled, or a gap before it given up)."""
        if st.next is not None and st.next < head:  # the gap given up: what fills it later is a straggler
            skipped = st.skipped if st.skipped is not None else []
            if skipped and skipped[-1][1] == st.next:
                skipped[-1] = (skipped[-1][0], head)
            else:
                skipped.append((st.next, head))
                if len(skipped) > _MAX_SKIPPED:
                    del skipped[0]
            st.skipped = skipped
        st.next = head
        st.last = None
        assert st.buf is not None
        order = st.buf[head][0].extra
        st.done = list(self._unpack(order[2])) if len(order) == 3 and len(order[2]) >= 4 * self._streams \
            else None

    def _release(self, src: str, now: float, out: list[Any]) -> None:
        st = self._sources[src]
        buf = st.buf
        assert buf is not None
        if st.next is None:
            if now - st.since < self.settle:
                return
            head = min(buf) if buf else 0
            if buf and buf[head][1] > st.settled and now - st.since < max(self.vector_hold, self.hold) and \
                    self._complete(st, buf[head][0]) is False:
                return  # a stream has not delivered what preceded the first item yet (its history is late)
            if buf:
                self._start_at(st, head)
            else:
                st.next = head
        while buf:
            if st.next in buf:
                item = buf.pop(st.next)[0]
                out.append(item)
                st.last = item
                self.held -= 1
                st.next += 1
                continue
            head = min(buf)
            item, arrived = buf[head]
            cached = self._cached(st, item)
            if cached is None:
                if self._complete(st, item) is False:
                    wait = max(self.vector_hold, self.hold)  # a stream has not delivered that far: still coming
                else:
                    wait = self.history_hold if arrived < st.since + self.settle else self.hold
            elif cached:  # its messages can still be recovered: waited for while the link is down, and up to
                if self._down:  # `cached_hold` s from their arrival or the link's return, whichever is later
                    return
                wait = max(self.cached_hold, self.hold)
                arrived = max(arrived, self._up_at)
            else:
                wait = 0.0  # none of them is cached any more
                self.gaps_gone += 1
            if arrived > st.settled and now - arrived < wait:
                if cached and now - arrived >= self.fetch_after and now - st.fetched >= self.refetch and \
                        not self._asking(st, now):
                    self._want(src, st, item, now)
                return  # a gap behind a recent item: wait for the transport to recover it
            self.gaps_given_up += 1
            self._start_at(st, head)  # given up: what fills it later passes through as an old counter

    def _overflow(self, now: float, out: list[Any]) -> None:
        """More than `max_held` items held: the producers holding most give up their gaps."""
        self.overflows += 1
        for src, st in sorted(self._sources.items(), key=lambda kv: -len(kv[1].buf or ())):
            if self.held <= self.max_held // 2:
                break
            if st.buf:
                if st.next is None:
                    self._start_at(st, min(st.buf))
                st.settled = now
                self._release(src, now, out)

    def _flush(self, src: str, out: list[Any]) -> None:
        st = self._sources.pop(src)
        for counter in sorted(st.buf or {}):
            out.append((st.buf or {})[counter][0])
            self.held -= 1

    def drain(self) -> list[Any]:
        """Release everything held now, each producer's items in counter order (for a stop or a close-all:
        nothing held is ever left behind). Later items of the same producers pass straight through."""
        out: list[Any] = []
        for st in self._sources.values():
            buf = st.buf
            if not buf:
                continue
            top = max(buf)
            out.extend(buf[c][0] for c in sorted(buf))
            self.held -= len(buf)
            if top + 1 > (st.next or 0):
                st.next, st.last = top + 1, buf[top][0]
            st.settled = st.since
            buf.clear()
        return out

    def waiting(self) -> int:
        """Items held now."""
        return self.held

    def holding(self) -> list[str]:
        """Producers with items held now: their items wait for a gap (e.g. recovery after an outage)."""
        return [src for src, st in self._sources.items() if st.buf]
