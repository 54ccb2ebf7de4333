"""The aggregator's half of provisional scoring: cheap deltas of the final frames of every open episode.

Every `interval` seconds of episode (producer) time, each open episode publishes its frames that can no
longer change as an `EpisodeFrames` message on ``.../episodes/<episode>/frames``: the frames older than the
newest robot sample minus `Rules.reorder_window` (any sample older than that is late and never used). The
frames are exactly the ones `EpisodeBuilder.frames()` gives at close (same rules, built only from the
position reached last time, so a delta costs what its own frames cost). Scoring happens elsewhere
(`socnav_stream.worker.provisional`), never in the aggregator's process.

The message is encoded straight to the bytes `wire.codec.encode(EpisodeFrames(...))` gives (same keys, same
order, same numbers; tests/test_ingest_provisional.py compares them), with msgspec Structs instead of a dict
and a pydantic model per frame, so a delta costs about a microsecond per frame.

Known approximation (documented): a task sample timestamped before frames already sent changes their goal
in the final trajectory, not in the deltas; a changed environment sends the new walls with the next delta.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import msgspec

from socnav_stream.aggregator.assembly import DEFAULT_SHAPE, ROBOT_COLUMNS, EpisodeBuilder, _people
from socnav_stream.wire import keys
from socnav_stream.wire.messages import VERSION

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
            sequence, count = self.encode_frames(b, feed, cutoff)
            if not count:
                continue
            task = b.task
            env = b.env
            self.publish(keys.frames(b.fleet, b.robot, b.episode),
                         _ENVELOPE.encode(_envelope(b, feed.sent, sequence, env, task, self.source, self.clock())))
            feed.sent += count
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

    @staticmethod
    def encode_frames(b: EpisodeBuilder, feed: _Feed, cutoff: float) -> tuple[bytes, int]:
        """The JSON array of the frames of robot samples from `feed.pos` with t < cutoff (what `frames` gives,
        encoded) and their number; advances `feed` like `frames`. The walk is `EpisodeBuilder.frame_rows`."""
        rows, feed.pos, feed.shape = b.frame_rows(feed.pos, cutoff, feed.shape)
        if not rows:
            return b"[]", 0
        values = b.robot_samples.values
        h_items, o_items = b.humans.items, b.objects.items
        goal_of: Any = None
        goal: Any = None
        people_of, people = -1, _EMPTY  # index of the humans sample `people` was made of (held frames share it)
        objects_of, objects = -1, _EMPTY
        out: list[_Frame] = []
        append, frame, robot = out.append, _Frame, _Robot
        for t, i, task, h, o, shape, drive in rows:
            x, y, angle, vx, vy, va = values[ROBOT_COLUMNS * i:ROBOT_COLUMNS * (i + 1)]
            if task is None:
                g: Any = _Goal("go-to", None, x, y, angle, 0.0, 0.0)
            else:
                if task is not goal_of:
                    goal_of = task
                    goal = _Goal(task.type, task.human, task.x, task.y, task.angle, task.pos_threshold,
                                 task.angle_threshold)
                g = goal
            if h:
                if people_of != h:
                    people_of, people = h, _people(h_items[h - 1])
                p = people
            else:
                p = _EMPTY
            if o:
                if objects_of != o:
                    objects_of, objects = o, [_Object(oid, kind, ox, oy, oa, _Shape(st, w, ln))
                                              for oid, kind, ox, oy, oa, st, w, ln in o_items[o - 1]]
                ob = objects
            else:
                ob = _EMPTY
            append(frame(t, robot(x, y, angle, vx, vy, va, shape, drive or None), g, p, ob))
        return _SEQUENCE.encode(out), len(out)


# the frame format of `EpisodeBuilder.frames_from` (keys in its order), for encoding only
class _Robot(msgspec.Struct, omit_defaults=True):
    x: float
    y: float
    angle: float
    speed_x: float
    speed_y: float
    speed_a: float
    shape: Any
    drive: str | None = None  # only when given (the dict has no "drive" key then)


class _Goal(msgspec.Struct):
    type: str
    human: Any
    x: float
    y: float
    angle: float
    pos_threshold: float
    angle_threshold: float


class _Shape(msgspec.Struct):
    type: str
    width: float
    length: float


class _Object(msgspec.Struct):
    id: Any
    type: str
    x: float
    y: float
    angle: float
    shape: _Shape


class _Frame(msgspec.Struct):
    timestamp: float
    robot: _Robot
    goal: Any
    people: Any
    objects: Any


_EMPTY: list[Any] = []
_SEQUENCE = msgspec.json.Encoder()
_ENVELOPE = msgspec.json.Encoder()


def _envelope(b: EpisodeBuilder, start: int, sequence: bytes, env: Any, task: Any, source: str,
              sent_at: float) -> dict[str, Any]:
    """The `EpisodeFrames` fields as `encode(EpisodeFrames(...))` writes them (model order, None left out)."""
    msg: dict[str, Any] = {"v": VERSION, "fleet": b.fleet, "robot": b.robot, "episode": b.episode, "start": start,
                           "sequence": msgspec.Raw(sequence),
                           "walls": [[float(v) for v in w] for w in env.walls] if env else []}
    if task is not None and task.context is not None:
        msg["context"] = task.context
    if task is not None and task.context_values:
        msg["context_values"] = [float(v) for v in task.context_values]
    msg["aggregator"] = source
    msg["sent_at"] = float(sent_at)
    return msg
