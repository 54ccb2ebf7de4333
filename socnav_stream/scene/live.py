"""The live scene of a fleet, bus- and Foxglove-free: fed `(key, payload)` samples, it yields Foxglove JSON
messages (`/scene`, `/tf`, `/metrics`, `/scores`, `/events`) for `socnav view` (`scene.view`).

Every robot has its own entity namespace `<fleet>/<robot>/` (robot, trail, person/<id>, object/<id>, walls,
goal) and its own frame `<fleet>/<robot>` under `world`. Each `flush` sends, for every robot that changed,
a complete snapshot of its entities (plus deletions of people/objects that left), its transform and its
metrics; `/scores` carries the latest SN26 score and provisional score per robot; `/events` the episode
starts and ends, close announcements (reason, lost/late counts) and scores.
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from socnav_stream.scene import foxglove as fx
from socnav_stream.scene.describe import (
    Footprint,
    Goal,
    Person,
    Robot,
    SceneFrame,
    Thing,
    footprint,
    object_distance,
    segment_distance,
)
from socnav_stream.wire import keys

LiveMessage = tuple[str, int, dict[str, Any]]
"""(topic, log time ns, JSON message)."""
TRAIL_STEP = 0.05
"""A trail point is kept when the robot moved at least this far (m) from the previous one."""
TRAIL_LEN = 400
TRAIL_PERIOD_NS = 1_000_000_000


@dataclass
class _RobotState:
    fleet: str
    robot: str
    pose: tuple[float, float, float] | None = None
    t: float | None = None
    speed: float = 0.0
    angular: float = 0.0
    shape: Footprint = field(default_factory=lambda: Footprint("circle", 0.5, 0.5))
    trail: deque[tuple[float, float]] = field(default_factory=lambda: deque(maxlen=TRAIL_LEN))
    people: tuple[Person, ...] = ()
    objects: tuple[Thing, ...] = ()
    goal: Goal | None = None
    walls: tuple[tuple[float, float, float, float], ...] = ()
    episode: str | None = None
    score: float | None = None
    model: str | None = None
    scored_episode: str | None = None
    provisional: float | None = None
    provisional_episode: str | None = None
    shown: set[str] = field(default_factory=set)
    trail_sent: int = 0
    """Trail points already sent in the last `<ns>trail` entity (`trail_at`: when, ns)."""
    trail_at: int = 0
    dirty: bool = False
    scores_dirty: bool = False

    @property
    def ns(self) -> str:
        return f"{self.fleet}/{self.robot}"


def _f(v: Any, default: float = 0.0) -> float:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) else default


class LiveScene:
    """State of every robot seen; `handle` samples, `flush` messages. Not thread-safe: one thread."""

    def __init__(self, *, max_robots: int = 1000) -> None:
        self.robots: dict[tuple[str, str], _RobotState] = {}
        self.max_robots = max_robots
        self.counters = {"samples": 0, "ignored": 0, "robots_dropped": 0}
        self._events: list[LiveMessage] = []

    def _state(self, fleet: str, robot: str) -> _RobotState | None:
        st = self.robots.get((fleet, robot))
        if st is None:
            if not (keys.is_id(fleet) and keys.is_id(robot)):
                return None
            if len(self.robots) >= self.max_robots:
                self.counters["robots_dropped"] += 1
                return None
            st = self.robots[(fleet, robot)] = _RobotState(fleet, robot)
        return st

    def _event(self, now_ns: int, level: fx.LogLevel, text: str, name: str) -> None:
        self._events.append(("/events", now_ns, fx.log(fx.stamp(now_ns), level, text, name)))

    def handle(self, key: str, payload: bytes, now_ns: int) -> bool:
        """Take one sample (any `socnav/...` key); False when it was not usable (counted, never raised)."""
        parsed = keys.parse(key)
        leaf = key.rsplit("/", 1)[-1]
        kind = parsed.kind if parsed is not None else ""
        if parsed is not None and parsed.episode is not None and leaf == "provisional":
            kind = "provisional"  # .../episodes/<id>/provisional: the worker's provisional score
        st = self._state(parsed.fleet, parsed.robot) if parsed is not None and kind else None
        if st is None:
            self.counters["ignored"] += 1
            return False
        try:
            msg = json.loads(payload)
        except ValueError:
            self.counters["ignored"] += 1
            return False
        if not isinstance(msg, dict):
            self.counters["ignored"] += 1
            return False
        self.counters["samples"] += 1
        episode = parsed.episode
        getattr(self, f"_on_{kind}", self._on_other)(st, msg, now_ns, episode)
        return True

    # ------------------------------------------------------------------ per stream

    def _on_other(self, st: _RobotState, msg: dict[str, Any], now_ns: int, episode: str | None) -> None:
        return None

    def _on_robot(self, st: _RobotState, msg: dict[str, Any], now_ns: int, episode: str | None) -> None:
        x, y, a, t = _f(msg.get("x")), _f(msg.get("y")), _f(msg.get("angle")), _f(msg.get("t"))
        if st.pose is not None and st.t is not None and t > st.t:
            dt = t - st.t
            st.speed = math.hypot(x - st.pose[0], y - st.pose[1]) / dt
            st.angular = math.atan2(math.sin(a - st.pose[2]), math.cos(a - st.pose[2])) / dt
        if isinstance(msg.get("shape"), dict):
            st.shape = footprint(msg["shape"])
        st.pose, st.t = (x, y, a), t
        if not st.trail or math.hypot(x - st.trail[-1][0], y - st.trail[-1][1]) >= TRAIL_STEP:
            st.trail.append((x, y))
        st.dirty = True

    def _on_humans(self, st: _RobotState, msg: dict[str, Any], now_ns: int, episode: str | None) -> None:
        st.people = tuple(Person(p.get("id", i), _f(p.get("x")), _f(p.get("y")), _f(p.get("angle")))
                          for i, p in enumerate(msg.get("people") or ()) if isinstance(p, dict))
        st.dirty = True

    def _on_objects(self, st: _RobotState, msg: dict[str, Any], now_ns: int, episode: str | None) -> None:
        st.objects = tuple(Thing(o.get("id", i), str(o.get("type", "object")), _f(o.get("x")), _f(o.get("y")),
                                 _f(o.get("angle")), footprint(o.get("shape")))
                           for i, o in enumerate(msg.get("objects") or ()) if isinstance(o, dict))
        st.dirty = True

    def _on_task(self, st: _RobotState, msg: dict[str, Any], now_ns: int, episode: str | None) -> None:
        st.goal = Goal(str(msg.get("type", "go-to")), _f(msg.get("x")), _f(msg.get("y")), _f(msg.get("angle")),
                       _f(msg.get("pos_threshold"), 0.3), _f(msg.get("angle_threshold"), math.pi), msg.get("human"))
        ctx = msg.get("context")
        self._event(now_ns, fx.LogLevel.INFO, f"task {msg.get('task_id') or ''}: {st.goal.type} to "
                    f"({st.goal.x:.2f}, {st.goal.y:.2f})" + (f"; context: {ctx}" if ctx else ""), st.ns)
        st.dirty = True

    def _on_env(self, st: _RobotState, msg: dict[str, Any], now_ns: int, episode: str | None) -> None:
        st.walls = tuple((_f(w[0]), _f(w[1]), _f(w[2]), _f(w[3])) for w in msg.get("walls") or ()
                         if isinstance(w, list) and len(w) == 4)
        st.dirty = True

    def _on_episode(self, st: _RobotState, msg: dict[str, Any], now_ns: int, episode: str | None) -> None:
        action = msg.get("action")
        if action == "start":
            st.trail.clear()
            st.trail_sent = 0
            st.episode = msg.get("episode") if isinstance(msg.get("episode"), str) else None
            self._event(now_ns, fx.LogLevel.INFO, f"episode {st.episode or ''} start".replace("  ", " "), st.ns)
        elif action in ("end", "abort"):
            level = fx.LogLevel.WARNING if action == "abort" else fx.LogLevel.INFO
            self._event(now_ns, level, f"episode {action}: {msg.get('reason') or ''}".rstrip(": "), st.ns)
        st.dirty = True

    def _on_closed(self, st: _RobotState, msg: dict[str, Any], now_ns: int, episode: str | None) -> None:
        st.episode = episode
        counts = {k: msg.get(f"{k}_samples", 0) for k in ("lost", "late", "rejected")}
        level = fx.LogLevel.WARNING if any(counts.values()) else fx.LogLevel.INFO
        self._event(now_ns, level, f"episode {episode} closed: {msg.get('reason', '')}; {msg.get('frames', 0)} "
                    "frames; samples " + ", ".join(f"{k} {v}" for k, v in counts.items()), st.ns)

    def _on_score(self, st: _RobotState, msg: dict[str, Any], now_ns: int, episode: str | None) -> None:
        score = msg.get("score")
        st.score = _f(score) if isinstance(score, int | float) else None
        st.model, st.scored_episode = msg.get("model_id"), episode
        st.scores_dirty = True
        text = (f"episode {episode} score {st.score:.3f} ({st.model})" if st.score is not None
                else f"episode {episode} not scored ({st.model}): {msg.get('error') or ''}")
        self._event(now_ns, fx.LogLevel.INFO if st.score is not None else fx.LogLevel.WARNING, text, st.ns)

    def _on_provisional(self, st: _RobotState, msg: dict[str, Any], now_ns: int, episode: str | None) -> None:
        score = msg.get("score")
        st.provisional = _f(score) if isinstance(score, int | float) else None
        st.provisional_episode = episode
        st.scores_dirty = True

    # ------------------------------------------------------------------ output

    def _frame(self, st: _RobotState) -> SceneFrame:
        assert st.pose is not None
        x, y, a = st.pose
        robot = Robot(x, y, a, st.shape, st.speed, st.angular)
        goal = st.goal or Goal("go-to", x, y, a, 0.0, math.pi)
        rad = st.shape.radius
        dp = min((math.hypot(p.x - x, p.y - y) - rad for p in st.people), default=None)
        do = min((object_distance(x, y, o) - rad for o in st.objects), default=None)
        dw = min((segment_distance(x, y, *w) - rad for w in st.walls), default=None)
        dg = math.hypot(goal.x - x, goal.y - y)
        return SceneFrame(0, 0.0, st.t or 0.0, robot, goal, st.people, st.objects, dg, dp, do, dw,
                          dg <= goal.pos_threshold)

    def flush(self, now_ns: int) -> list[LiveMessage]:
        """Messages for everything that changed since the last flush (events first)."""
        out, self._events = self._events, []
        ts = fx.stamp(now_ns)
        for st in self.robots.values():
            if st.dirty and st.pose is not None:
                st.dirty = False
                f = self._frame(st)
                pts = list(st.trail)
                if now_ns - st.trail_at >= TRAIL_PERIOD_NS or st.trail_sent > len(pts):
                    st.trail_at, st.trail_sent = now_ns, len(pts)
                    if len(pts) >= 2:  # the whole trail once a second; it stays until replaced
                        out.append(("/scene", now_ns, fx.scene_update([fx.trail_entity(pts, ts, ns=f"{st.ns}/")])))
                recent = [*pts[max(0, st.trail_sent - 1):], st.pose[:2]]
                ents = fx.frame_entities(st.walls, f, recent, ts, ns=f"{st.ns}/", label=st.ns)
                ids = {e["id"] for e in ents}
                out.append(("/scene", now_ns, fx.scene_update(ents, sorted(st.shown - ids), ts)))
                st.shown = ids
                out.append(("/tf", now_ns, fx.frame_transforms(ts, *st.pose, child=st.ns)))
                out.append(("/metrics", now_ns, fx.metrics(ts, f, st.ns)))
            if st.scores_dirty:
                st.scores_dirty = False
                out.append(("/scores", now_ns, {"timestamp": ts, "fleet": st.fleet, "robot": st.robot,
                                                "episode": st.episode, "score": st.score, "model_id": st.model,
                                                "scored_episode": st.scored_episode,
                                                "provisional": st.provisional,
                                                "provisional_episode": st.provisional_episode}))
        return out
