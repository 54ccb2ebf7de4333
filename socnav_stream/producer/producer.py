"""The producer SDK: what a robot calls from its own loop to publish its samples.

    with open_session(connect=["tcp/router:7447"]) as session:
        p = Producer(session, "fleetA", "robot7")
        p.environment(walls=[[0, 0, 10, 0], ...])
        p.task(4.0, 2.0, context="A delivery robot is navigating in a museum.")
        p.start()
        while running:
            p.robot(x, y, theta)
            p.humans([(1, hx, hy, ha), ...])
        p.end("reached goal")

Every call validates its message before sending (a bad value raises ValueError here, not a rejection
later). Every stream (samples and control: task, env, episode) is published with a `zenoh.ext` advanced
publisher (`bus.advanced`): a bounded cache (default the last 30 s of each stream, `CachePolicy`), sample-
miss detection with a heartbeat, and publisher detection; so a router outage or an aggregator restart
shorter than the cache loses nothing, and what is lost is detected. Every message carries a per-stream
sequence number (`seq`, control streams too). The producer holds a liveliness token, and answers queries
for its latest environment and task (the equivalent of a latched topic).
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from pydantic import ValidationError

from socnav_stream.bus.advanced import (
    CachePolicy,
    declare_publisher,
    is_zenoh_session,
    order_attachment,
    pack_depths,
)
from socnav_stream.wire import keys
from socnav_stream.wire.codec import encode
from socnav_stream.wire.messages import (
    Environment,
    EpisodeControl,
    HumansSample,
    ObjectMsg,
    ObjectsSample,
    PersonMsg,
    RobotSample,
    ShapeMsg,
    Task,
)

PersonLike = PersonMsg | dict[str, Any] | Sequence[float]
_BULK = frozenset(("robot", "humans", "objects"))


def _person(p: PersonLike) -> PersonMsg:
    if isinstance(p, PersonMsg):
        return p
    if isinstance(p, dict):
        return PersonMsg.model_validate(p)
    pid, x, y, a = p
    return PersonMsg(id=int(pid), x=float(x), y=float(y), angle=float(a))


class Producer:
    """Publishes one robot's samples on the bus: validated, sequence-numbered, env/task latched for late joiners.

    session: an open Zenoh session (`bus.open_session(...)`); the producer declares its publishers,
        queryables and liveliness token on it and undeclares them in `close()` (the session stays open).
    fleet: fleet id (`wire.keys.check_id` rules: [A-Za-z0-9][A-Za-z0-9_.-]{0,63}); raises InvalidId otherwise.
    robot: robot id, same rules; together with `fleet` it names every key (`socnav/<fleet>/<robot>/...`).
    shape: the robot's footprint (`{"type": "circle"|"rectangle", "width": m, "length": m}`), sent with the
        first robot sample of each episode; None: no footprint is sent unless `robot(shape=...)` gives one.
    clock: the time source for samples sent without `t=` (seconds; default `time.time`).
    cache: how much history each stream keeps for retransmission (`bus.advanced.CachePolicy`; default 30 s).
    advanced: publish with Zenoh's advanced publishers (cache, miss detection); None: whenever `session`
        is a real Zenoh session (not an in-memory stand-in such as `testing.MemorySession`).
    cache: what each stream's advanced publisher keeps for retransmission (`bus.advanced.CachePolicy`:
        default the last 30 s at up to 50 Hz per high-rate stream, 256 control messages, 1 s heartbeat).
    advanced: use advanced publishers (default: whenever `session` is a real Zenoh session); False gives
        plain publishers (no cache, no miss detection; for comparison benchmarks).
    Publishing blocks rather than drops when the link is congested, so a slow network slows the robot's
    loop instead of losing samples silently. Usable as a context manager (`with Producer(...) as p:`).
    """

    def __init__(self, session: Any, fleet: str, robot: str, *, shape: ShapeMsg | dict[str, Any] | None = None,
                 clock: Callable[[], float] = time.time, cache: CachePolicy | None = None,
                 advanced: bool | None = None) -> None:
        self.fleet = keys.check_id(fleet, "fleet")
        self.robot_id = keys.check_id(robot, "robot")
        self.session = session
        self.clock = clock
        self.shape = ShapeMsg.model_validate(shape) if isinstance(shape, dict) else shape
        self._shape_sent = False
        self.cache = cache or CachePolicy()
        self.advanced = is_zenoh_session(session) if advanced is None else advanced
        self._pubs = {s: self._publisher(keys.stream(self.fleet, self.robot_id, s), s in _BULK)
                      for s in keys.STREAMS}
        self._latched: dict[str, bytes] = {}
        self._seq = dict.fromkeys(keys.STREAMS, 0)
        self._instance = os.urandom(8)  # with `_order`, the attachment that lets a subscriber restore send order
        self._order = 0
        self._sent = [0] * len(keys.STREAMS)  # messages sent per stream (the send vector)
        # what each stream's cache holds: with the send vector, which of its messages can still be recovered
        self._depths = pack_depths([self.cache.samples(s in _BULK) if self.advanced else 0 for s in keys.STREAMS])
        self._order_lock = threading.Lock()
        self._lock = threading.Lock()
        self._queryables = [session.declare_queryable(keys.stream(self.fleet, self.robot_id, s), self._answer)
                            for s in ("env", "task")]
        self._token = session.liveliness().declare_token(keys.alive("robot", self.fleet, self.robot_id))

    def _publisher(self, key: str, bulk: bool) -> Any:
        # BLOCK: a congested link slows this robot's loop instead of silently dropping its samples
        if self.advanced:
            return declare_publisher(self.session, key, cache_samples=self.cache.samples(bulk),
                                     heartbeat=self.cache.heartbeat, sporadic=self.cache.sporadic)
        if not is_zenoh_session(self.session):
            return self.session.declare_publisher(key)  # an in-memory stand-in (socnav_stream.testing)
        import zenoh

        return self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                              reliability=zenoh.Reliability.RELIABLE)

    def _answer(self, query: Any) -> None:
        # runs on a Zenoh callback thread: only a dict lookup and a reply, nothing blocking
        with query:
            leaf = str(query.key_expr).rsplit("/", 1)[-1]
            with self._lock:
                payload = self._latched.get(leaf)
            if payload is not None:
                query.reply(keys.stream(self.fleet, self.robot_id, leaf), payload)

    def _send(self, stream: str, msg: Any) -> None:
        with self._lock:
            msg.seq = self._seq[stream]
            self._seq[stream] += 1
        payload = encode(msg)
        if stream in ("env", "task"):
            with self._lock:
                self._latched[stream] = payload
        self._put(stream, payload)

    def _put(self, stream: str, payload: bytes) -> None:
        # the robot-wide counter and the send vector (messages sent before this one, per stream) let the
        # aggregator restore the order across streams after recovery, and tell a gap Zenoh will still
        # fill from one that is gone (bus.advanced.CausalOrder)
        with self._order_lock:
            order = self._order
            self._order += 1
            sent = self._sent
            attachment = order_attachment(self._instance, order, sent, self._depths)
            sent[keys.STREAM_INDEX[stream]] += 1
            self._pubs[stream].put(payload, attachment=attachment)

    def publish_raw(self, stream: str, payload: bytes) -> None:
        """Send bytes unvalidated (for tests and bridges that already hold encoded samples).

        stream: one of `wire.keys.STREAMS` ("robot", "humans", "objects", "task", "env", "episode").
        payload: the encoded message, sent as is (not sequence-numbered, not latched).
        """
        self._put(stream, payload)

    def _now(self, t: float | None) -> float:
        return self.clock() if t is None else t

    @staticmethod
    def _build(model: Any, **fields: Any) -> Any:
        try:
            return model(**fields)
        except ValidationError as exc:
            err = exc.errors()[0]
            where = ".".join(str(p) for p in err["loc"])
            raise ValueError(f"{model.__name__}.{where}: {err['msg']}") from None

    # ------------------------------------------------------------------ samples

    def robot(self, x: float, y: float, angle: float, *, t: float | None = None, speed_x: float = 0.0,
              speed_y: float = 0.0, speed_a: float = 0.0, shape: ShapeMsg | dict[str, Any] | None = None,
              drive: str | None = None) -> None:
        """Publish the robot's pose (one sample of the `robot` stream; each one becomes a frame).

        x, y: position in metres (world frame); angle: heading in radians.
        t: sample time in seconds (default: `clock()`); must not go backwards within an episode.
        speed_x, speed_y: velocity in m/s (robot frame); speed_a: angular velocity in rad/s.
        shape: a new footprint (sent with this sample, then remembered); None keeps the current one.
        drive: "differential", "omnidirectional", "ackerman" or "biomimetic" (None: not stated).
        Raises ValueError naming the field if a value is invalid (e.g. not finite).
        """
        if shape is not None:
            self.shape = ShapeMsg.model_validate(shape) if isinstance(shape, dict) else shape
            self._shape_sent = False
        send_shape = self.shape if not self._shape_sent else None
        self._send("robot", self._build(RobotSample, t=self._now(t), x=float(x), y=float(y), angle=float(angle),
                                        speed_x=float(speed_x), speed_y=float(speed_y), speed_a=float(speed_a),
                                        shape=send_shape, drive=drive))
        self._shape_sent = self._shape_sent or send_shape is not None

    def humans(self, people: Iterable[PersonLike], *, t: float | None = None) -> None:
        """Publish the people seen now (the whole set: an empty list means nobody is there).

        people: `PersonMsg`s, dicts `{"id", "x", "y", "angle"}` or `(id, x, y, angle)` tuples (m, rad).
        t: sample time in seconds (default: `clock()`).
        """
        self._send("humans", self._build(HumansSample, t=self._now(t), people=[_person(p) for p in people]))

    def objects(self, objects: Iterable[ObjectMsg | dict[str, Any]], *, t: float | None = None) -> None:
        """Publish the objects seen now (the whole set, like `humans`).

        objects: `ObjectMsg`s or dicts with `id`, `x`, `y`, `angle`, `type` and `shape` (see `wire.messages`).
        t: sample time in seconds (default: `clock()`).
        """
        objs = [o if isinstance(o, ObjectMsg) else ObjectMsg.model_validate(o) for o in objects]
        self._send("objects", self._build(ObjectsSample, t=self._now(t), objects=objs))

    def task(self, x: float, y: float, angle: float = 0.0, *, task_id: str | None = None, type: str = "go-to",
             pos_threshold: float = 0.3, angle_threshold: float = 3.2, context: str | None = None,
             context_values: Sequence[float] | None = None, human: int | None = None,
             t: float | None = None) -> None:
        """Publish the current task (latched: an aggregator that starts later asks for it).

        x, y, angle: the goal pose (m, rad). task_id: a new id opens a new episode; the same id with a new
            pose is a moving goal within the episode. type: "go-to", "guide-to", "follow" or "interact-with".
        pos_threshold, angle_threshold: success tolerances (m, rad; an angle tolerance >= pi ignores heading).
        context: the context description (text looked up in the context table), or
        context_values: the 10 quantised context values (0-100) directly.
        human: id of the person the task is about (guide-to, follow, interact-with).
        t: sample time in seconds (default: `clock()`).
        """
        self._send("task", self._build(Task, t=self._now(t), task_id=task_id, type=type, x=float(x), y=float(y),
                                       angle=float(angle), pos_threshold=float(pos_threshold),
                                       angle_threshold=float(angle_threshold), context=context,
                                       context_values=list(context_values) if context_values is not None else None,
                                       human=human))

    def environment(self, walls: Iterable[Sequence[float]] = (), *, grid: dict[str, Any] | None = None,
                    area_semantics: str | None = None, t: float | None = None) -> None:
        """Publish the static surroundings (latched like the task).

        walls: wall segments `(x1, y1, x2, y2)` in metres.
        grid: an occupancy grid as in the SocNav format (`width`, `height`, `cell_size`, `x_orig`, `y_orig`,
            `angle_orig`, `data`).
        area_semantics: a short name of the place ("museum", "hospital corridor").
        t: sample time in seconds (default: `clock()`).
        """
        self._send("env", self._build(Environment, t=self._now(t), walls=[tuple(float(v) for v in w) for w in walls],
                                      grid=grid, area_semantics=area_semantics))

    def start(self, episode: str | None = None, *, t: float | None = None) -> None:
        """Start an episode now (publish env and task first: an episode needs a task).

        episode: an episode id to use (id rules of `wire.keys.check_id`); None lets the aggregator name it.
        t: time of the start in seconds (default: `clock()`).
        """
        self._shape_sent = False  # the first robot sample of an episode carries the shape
        self._send("episode", self._build(EpisodeControl, t=self._now(t), action="start", episode=episode))

    def end(self, reason: str = "end", *, t: float | None = None) -> None:
        """End the episode normally: the aggregator archives it and announces it for scoring.

        reason: why it ended ("reached goal", "timeout", ...), recorded with the episode.
        t: time of the end in seconds (default: `clock()`).
        """
        self._send("episode", self._build(EpisodeControl, t=self._now(t), action="end", reason=reason))

    def abort(self, reason: str | None = None, *, t: float | None = None) -> None:
        """Abort the episode: the aggregator closes it as aborted (archived, reason recorded).

        reason: why (optional). t: time of the abort in seconds (default: `clock()`).
        """
        self._send("episode", self._build(EpisodeControl, t=self._now(t), action="abort", reason=reason))

    def close(self) -> None:
        """Undeclare the publishers, queryables and the liveliness token (an aggregator then sees the robot
        leave); the session itself stays open. Does not end an open episode: call `end` first."""
        for q in self._queryables:
            q.undeclare()
        for p in self._pubs.values():
            p.undeclare()
        self._token.undeclare()

    def __enter__(self) -> Producer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
