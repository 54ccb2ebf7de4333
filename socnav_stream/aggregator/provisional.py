"""The aggregator's half of provisional scoring: cheap deltas of the final frames of every open episode.

Every `interval` seconds of episode (producer) time, each open episode publishes its frames that can no
longer change as an `EpisodeFrames` message on ``.../episodes/<episode>/frames``: the frames older than the
newest robot sample minus `Rules.reorder_window` (any sample older than that is late and never used). The
frames are exactly the ones `EpisodeBuilder.frames()` gives at close (same rules, built only from the
position reached last time, so a delta costs what its own frames cost). Scoring happens elsewhere
(`socnav_stream.worker.provisional`), never in the aggregator's process.

Known approximation (documented): a task sample timestamped before frames already sent changes their goal
in the final trajectory, not in the deltas; a changed environment sends the new walls with the next delta.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from socnav_stream.aggregator.assembly import DEFAULT_SHAPE, EpisodeBuilder
from socnav_stream.wire import keys
from socnav_stream.wire.codec import encode
from socnav_stream.wire.messages import EpisodeFrames

DEFAULT_INTERVAL = 10.0
"""Seconds of episode time between provisional deltas (0 disables them)."""


@dataclass
class _Feed:
    """How far one open episode's frames were sent."""

    pos: int = 0  # index into builder.robot_samples of the next sample to turn into a frame
    sent: int = 0  # frames sent so far
    shape: dict[str, Any] = field(default_factory=DEFAULT_SHAPE.model_dump)
    due: float | None = None  # episode time of the next delta


class ProvisionalFeed:
    """Publishes the new final frames of open episodes at a low rate.

    publish: `publish(key, payload)`; interval: seconds of episode time between deltas (0: off);
    source: the aggregator id (in the messages); clock: wall clock for `sent_at`.
    """

    def __init__(self, publish: Callable[[str, bytes], Any], interval: float = DEFAULT_INTERVAL,
                 source: str = "aggregator", clock: Callable[[], float] = time.time) -> None:
        self.publish = publish
        self.interval = interval
        self.source = source
        self.clock = clock
        self.sent = 0
        self._feeds: dict[tuple[str, str, str], _Feed] = {}

    def sweep(self, builders: Iterable[EpisodeBuilder]) -> int:
        """Send the deltas that are due for these open episodes; forget episodes no longer open."""
        if self.interval <= 0:
            return 0
        seen = set()
        n = 0
        for b in builders:
            k = (b.fleet, b.robot, b.episode)
            seen.add(k)
            times = b.robot_samples.times
            if not times:
                continue
            feed = self._feeds.get(k)
            if feed is None:
                feed = self._feeds[k] = _Feed(due=times[0] + self.interval)
            cutoff = b.newest - b.rules.reorder_window
            if feed.due is None or cutoff < feed.due:
                continue
            feed.due = cutoff + self.interval
            frames = self.frames(b, feed, cutoff)
            if not frames:
                continue
            task = b.task
            env = b.env
            msg = EpisodeFrames(fleet=b.fleet, robot=b.robot, episode=b.episode, start=feed.sent, sequence=frames,
                                walls=[list(w) for w in env.walls] if env else [],
                                context=task.context if task else None,
                                context_values=list(task.context_values) if task and task.context_values else None,
                                aggregator=self.source, sent_at=self.clock())
            feed.sent += len(frames)
            self.publish(keys.frames(b.fleet, b.robot, b.episode), encode(msg))
            self.sent += 1
            n += 1
        if len(seen) != len(self._feeds):
            for k in [k for k in self._feeds if k not in seen]:
                del self._feeds[k]
        return n

    def forget(self, fleet: str, robot: str, episode: str) -> None:
        """The episode closed: no more deltas."""
        self._feeds.pop((fleet, robot, episode), None)

    @staticmethod
    def frames(b: EpisodeBuilder, feed: _Feed, cutoff: float) -> list[dict[str, Any]]:
        """The frames of robot samples from `feed.pos` with t < cutoff, as `EpisodeBuilder.frames()` makes them."""
        out, feed.pos, feed.shape = b.frames_from(feed.pos, cutoff, feed.shape)
        return out
