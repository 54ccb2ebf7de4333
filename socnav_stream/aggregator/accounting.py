"""Rate, sequence and error-traffic accounting of the aggregator (no I/O: results are returned).

* `RateLimiter`: samples per second per robot (sliding one-second window of receive times).
* `SequenceTracker`: per-stream producer sequence numbers. A forward jump opens a *gap*; samples that
  arrive later (recovered by the transport, or merely reordered) fill it; what is still missing
  `gap_window` seconds (receive clock) after the gap was seen is reported as lost, once.
* `ErrorLimiter`: error records per target key and kind, as a token bucket (`burst`, then `rate`/s);
  what it holds back is counted and summarised in one record per key every `summary_interval` seconds.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field

LOST_TOPIC = "/socnav/lost"
"""Journal channel of loss reports: one JSON message per sequence gap reported lost into an open episode, so
a resumed episode keeps its `lost_samples` (and the final MCAP shows when samples went missing)."""
LOST_SCHEMA_NAME = "socnav.LostSamples"
LOST_SCHEMA = json.dumps({
    "title": LOST_SCHEMA_NAME, "type": "object", "required": ["stream", "lost"],
    "properties": {"stream": {"type": "string"}, "lost": {"type": "integer", "minimum": 1},
                   "reason": {"type": "string"}}}).encode()


def lost_record(stream: str, lost: int, reason: str) -> bytes:
    """The `LOST_TOPIC` message body for `lost` samples of `stream` reported lost (`reason`)."""
    return json.dumps({"stream": stream, "lost": int(lost), "reason": reason}).encode()


def parse_lost(data: bytes) -> tuple[str, int] | None:
    """(stream, count) of a `LOST_TOPIC` message, or None if it is not one."""
    try:
        body = json.loads(data)
        stream, lost = body["stream"], body["lost"]
    except (ValueError, KeyError, TypeError):
        return None
    if not isinstance(stream, str) or not isinstance(lost, int) or isinstance(lost, bool) or lost < 1:
        return None
    return stream, lost


@dataclass
class RateLimiter:
    """A token bucket: `limit` samples per second sustained, bursts of up to `burst` seconds' worth (a
    producer's recovered backlog, up to its cache window, arrives at once). O(1) memory per robot.

    `allow(rx)` is False once the bucket is empty (then the sample is not counted)."""

    limit: float
    burst: float = 1.0
    tokens: float = -1.0  # full on the first sample
    last: float = float("-inf")
    dropped: int = 0

    def allow(self, rx: float) -> bool:
        """Count a sample received at `rx` (monotonic s); False if it exceeds the limit (then not counted)."""
        cap = self.limit * self.burst
        tokens = cap if self.tokens < 0 else min(cap, self.tokens + max(0.0, rx - self.last) * self.limit)
        self.last = rx
        if tokens >= 1.0:
            self.tokens = tokens - 1.0
            return True
        self.tokens = tokens
        self.dropped += 1
        return False


@dataclass
class _Gap:
    first: int  # first missing sequence number
    last: int  # last missing sequence number (inclusive)
    seen: float  # receive clock when the gap was detected

    @property
    def size(self) -> int:
        return self.last - self.first + 1


@dataclass
class SeqVerdict:
    """What one sequence number means: `fresh` (new, in order or after a gap), `filled` (a late sample
    of an open gap), `duplicate` (already seen), `reset` (the producer restarted at 0)."""

    kind: str
    gap: int = 0  # samples newly found missing before this one


MAX_GAPS = 256  # per stream; older gaps beyond it are reported at once


@dataclass
class StreamSeq:
    """Sequence state of one stream of one robot."""

    last: int | None = None
    gaps: list[_Gap] = field(default_factory=list)
    last_t: float = float("-inf")  # newest sample time seen (a restart is told from a replay by it)

    @classmethod
    def resumed(cls, last: int, last_t: float, holes: Sequence[tuple[int, int]], now: float) -> StreamSeq:
        """The state of a resumed episode's stream: its last number, and the `holes` (first, last) among its
        journalled numbers that were never reported, waited for again from `now`."""
        return cls(last=last, last_t=last_t, gaps=[_Gap(a, b, now) for a, b in holes])

    def see(self, seq: int, rx: float, t: float = float("inf")) -> SeqVerdict:
        """Account for sequence number `seq` of a sample with time `t`, received at `rx`."""
        last = self.last
        if last is None or seq >= last + 1:
            gap = 0 if last is None else seq - last - 1
            if gap:
                self.gaps.append(_Gap(last + 1, seq - 1, rx))  # type: ignore[operator]
            self.last = seq
            self.last_t = max(self.last_t, t)
            return SeqVerdict("fresh", gap)
        if seq == 0 and last > 0 and t > self.last_t and not self._in_gap(0):
            # the producer restarted (its counter is back at 0 and its clock went on); a replay of the
            # first sample (history from a cache) has an old time and is a duplicate instead
            self.last, self.gaps, self.last_t = 0, [], t
            return SeqVerdict("reset")
        for i, g in enumerate(self.gaps):
            if g.first <= seq <= g.last:
                parts = [p for p in (_Gap(g.first, seq - 1, g.seen), _Gap(seq + 1, g.last, g.seen)) if p.size > 0]
                self.gaps[i:i + 1] = parts
                return SeqVerdict("filled")
        return SeqVerdict("duplicate")

    def _in_gap(self, seq: int) -> bool:
        return any(g.first <= seq <= g.last for g in self.gaps)

    def expire(self, now: float, window: float) -> int:
        """Remove gaps older than `window` (or beyond MAX_GAPS); return how many samples they held."""
        lost = 0
        keep = []
        for g in self.gaps:
            if now - g.seen >= window:
                lost += g.size
            else:
                keep.append(g)
        while len(keep) > MAX_GAPS:
            lost += keep.pop(0).size
        self.gaps = keep
        return lost

    @property
    def pending(self) -> int:
        """Samples missing but still within the window (they may yet arrive)."""
        return sum(g.size for g in self.gaps)


@dataclass
class _Bucket:
    tokens: float
    stamp: float
    suppressed: int = 0
    kinds: dict[str, int] = field(default_factory=dict)
    summary_due: float = 0.0


class ErrorLimiter:
    """Token bucket per (target key, kind) for error records, with periodic summaries of suppressed ones.

    :param burst: records let through at once per target key and kind
    :param rate: records per second per target key and kind after the burst
    :param summary_interval: seconds between summary records of what was held back, per target key
    :param max_keys: buckets kept (least recently used evicted, its suppressed count summarised first)
    """

    def __init__(self, burst: int = 20, rate: float = 1.0, summary_interval: float = 10.0,
                 max_keys: int = 4096) -> None:
        self.burst, self.rate, self.summary_interval, self.max_keys = burst, rate, summary_interval, max_keys
        self._buckets: OrderedDict[tuple[str, str], _Bucket] = OrderedDict()
        self.suppressed_total = 0
        self._evicted: dict[str, dict[str, int]] = {}

    def allow(self, target: str, kind: str, now: float) -> bool:
        """Whether an error record of `kind` may be published on `target` at `now` (monotonic s)."""
        key = (target, kind)
        b = self._buckets.get(key)
        if b is None:
            b = self._buckets[key] = _Bucket(float(self.burst), now)
            if len(self._buckets) > self.max_keys:
                (old_target, old_kind), old = self._buckets.popitem(last=False)
                if old.suppressed:
                    agg = self._evicted.setdefault(old_target, {})
                    agg[old_kind] = agg.get(old_kind, 0) + old.suppressed
        else:
            self._buckets.move_to_end(key)
            b.tokens = min(float(self.burst), b.tokens + (now - b.stamp) * self.rate)
            b.stamp = now
        if b.tokens >= 1.0:
            b.tokens -= 1.0
            return True
        if not b.suppressed:
            b.summary_due = now + self.summary_interval
        b.suppressed += 1
        self.suppressed_total += 1
        return False

    def due_summaries(self, now: float, force: bool = False) -> list[tuple[str, dict[str, int]]]:
        """(target, {kind: suppressed count}) for every target whose summary is due; resets those counts."""
        out: dict[str, dict[str, int]] = {t: dict(k) for t, k in self._evicted.items()}
        self._evicted.clear()
        for (target, kind), b in self._buckets.items():
            if b.suppressed and (force or now >= b.summary_due):
                out.setdefault(target, {})[kind] = out.get(target, {}).get(kind, 0) + b.suppressed
                b.suppressed = 0
        return sorted(out.items())
