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
later). The producer holds a liveliness token, and answers queries for its latest environment and task
so an aggregator that starts late still gets them (the equivalent of a latched topic).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from pydantic import ValidationError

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


def _person(p: PersonLike) -> PersonMsg:
    if isinstance(p, PersonMsg):
        return p
    if isinstance(p, dict):
        return PersonMsg.model_validate(p)
    pid, x, y, a = p
    return PersonMsg(id=int(pid), x=float(x), y=float(y), angle=float(a))


class Producer:
    def __init__(self, session: Any, fleet: str, robot: str, *, shape: ShapeMsg | dict[str, Any] | None = None,
                 clock: Callable[[], float] = time.time) -> None:
        self.fleet = keys.check_id(fleet, "fleet")
        self.robot_id = keys.check_id(robot, "robot")
        self.session = session
        self.clock = clock
        self.shape = ShapeMsg.model_validate(shape) if isinstance(shape, dict) else shape
        self._shape_sent = False
        import zenoh

        # BLOCK: a congested link slows this robot's loop instead of silently dropping its samples
        self._pubs = {s: session.declare_publisher(keys.stream(self.fleet, self.robot_id, s),
                                                   congestion_control=zenoh.CongestionControl.BLOCK,
                                                   reliability=zenoh.Reliability.RELIABLE)
                      for s in keys.STREAMS}
        self._latched: dict[str, bytes] = {}
        self._seq = {"robot": 0, "humans": 0, "objects": 0}
        self._lock = threading.Lock()
        self._queryables = [session.declare_queryable(keys.stream(self.fleet, self.robot_id, s), self._answer)
                            for s in ("env", "task")]
        self._token = session.liveliness().declare_token(keys.alive("robot", self.fleet, self.robot_id))

    def _answer(self, query: Any) -> None:
        # runs on a Zenoh callback thread: only a dict lookup and a reply, nothing blocking
        with query:
            leaf = str(query.key_expr).rsplit("/", 1)[-1]
            with self._lock:
                payload = self._latched.get(leaf)
            if payload is not None:
                query.reply(keys.stream(self.fleet, self.robot_id, leaf), payload)

    def _send(self, stream: str, msg: Any) -> None:
        if stream in self._seq:
            msg.seq = self._seq[stream]
            self._seq[stream] += 1
        payload = encode(msg)
        if stream in ("env", "task"):
            with self._lock:
                self._latched[stream] = payload
        self._pubs[stream].put(payload)

    def publish_raw(self, stream: str, payload: bytes) -> None:
        """Send bytes unvalidated (for tests and bridges that already hold encoded samples)."""
        self._pubs[stream].put(payload)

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
        if shape is not None:
            self.shape = ShapeMsg.model_validate(shape) if isinstance(shape, dict) else shape
            self._shape_sent = False
        send_shape = self.shape if not self._shape_sent else None
        self._send("robot", self._build(RobotSample, t=self._now(t), x=float(x), y=float(y), angle=float(angle),
                                        speed_x=float(speed_x), speed_y=float(speed_y), speed_a=float(speed_a),
                                        shape=send_shape, drive=drive))
        self._shape_sent = self._shape_sent or send_shape is not None

    def humans(self, people: Iterable[PersonLike], *, t: float | None = None) -> None:
        self._send("humans", self._build(HumansSample, t=self._now(t), people=[_person(p) for p in people]))

    def objects(self, objects: Iterable[ObjectMsg | dict[str, Any]], *, t: float | None = None) -> None:
        objs = [o if isinstance(o, ObjectMsg) else ObjectMsg.model_validate(o) for o in objects]
        self._send("objects", self._build(ObjectsSample, t=self._now(t), objects=objs))

    def task(self, x: float, y: float, angle: float = 0.0, *, task_id: str | None = None, type: str = "go-to",
             pos_threshold: float = 0.3, angle_threshold: float = 3.2, context: str | None = None,
             context_values: Sequence[float] | None = None, human: int | None = None,
             t: float | None = None) -> None:
        self._send("task", self._build(Task, t=self._now(t), task_id=task_id, type=type, x=float(x), y=float(y),
                                       angle=float(angle), pos_threshold=float(pos_threshold),
                                       angle_threshold=float(angle_threshold), context=context,
                                       context_values=list(context_values) if context_values is not None else None,
                                       human=human))

    def environment(self, walls: Iterable[Sequence[float]] = (), *, grid: dict[str, Any] | None = None,
                    area_semantics: str | None = None, t: float | None = None) -> None:
        self._send("env", self._build(Environment, t=self._now(t), walls=[tuple(float(v) for v in w) for w in walls],
                                      grid=grid, area_semantics=area_semantics))

    def start(self, episode: str | None = None, *, t: float | None = None) -> None:
        self._shape_sent = False  # the first robot sample of an episode carries the shape
        self._send("episode", self._build(EpisodeControl, t=self._now(t), action="start", episode=episode))

    def end(self, reason: str = "end", *, t: float | None = None) -> None:
        self._send("episode", self._build(EpisodeControl, t=self._now(t), action="end", reason=reason))

    def abort(self, reason: str | None = None, *, t: float | None = None) -> None:
        self._send("episode", self._build(EpisodeControl, t=self._now(t), action="abort", reason=reason))

    def close(self) -> None:
        for q in self._queryables:
            q.undeclare()
        for p in self._pubs.values():
            p.undeclare()
        self._token.undeclare()

    def __enter__(self) -> Producer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
