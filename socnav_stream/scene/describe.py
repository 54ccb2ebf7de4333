"""One scene description per frame, shared by the Foxglove channels, the live view, the renderer and the
rating app's canvas (ARCHITECTURE §6).

`describe(trajectory)` reads a SocNav trajectory dict (canonical or the usual real-file variants: upper-case
shape types, `height` for `length`, a robot `radius`) and returns a `Scene`: the static walls, and per frame
the robot (pose, footprint, speed from the poses), people, objects, goal, plus the distances a viewer plots.
Distances follow the metric's geometry (SN26_SPEC §A.5): the robot is a disc of radius `length / 2`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

Point = tuple[float, float]
Wall = tuple[float, float, float, float]
EPOCH_LIKE = 1e8
"""Frame timestamps at least this large are taken as seconds since the epoch (else: relative seconds)."""


@dataclass(frozen=True, slots=True)
class Footprint:
    """A footprint in its local frame: `length` along local x (the heading), `width` along y; circles use
    `length` as the diameter; polygons list their vertices."""

    kind: str
    width: float
    length: float
    points: tuple[Point, ...] = ()

    @property
    def radius(self) -> float:
        """Radius of the disc the metric uses for distances (`length / 2`)."""
        return self.length / 2.0

    def outline(self, x: float, y: float, angle: float, segments: int = 32) -> list[Point]:
        """World-frame vertices of the footprint placed at pose (x, y, angle)."""
        if self.kind == "circle":
            r = self.length / 2.0
            return [(x + r * math.cos(2 * math.pi * i / segments), y + r * math.sin(2 * math.pi * i / segments))
                    for i in range(segments)]
        if self.kind == "polygon" and self.points:
            local = list(self.points)
        else:
            hl, hw = self.length / 2.0, self.width / 2.0
            local = [(hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)]
        c, s = math.cos(angle), math.sin(angle)
        return [(x + c * px - s * py, y + s * px + c * py) for px, py in local]


@dataclass(frozen=True, slots=True)
class Robot:
    x: float
    y: float
    angle: float
    shape: Footprint
    speed: float
    """Linear speed (m/s) from consecutive poses."""
    angular_speed: float
    """Angular speed (rad/s) from consecutive headings."""


@dataclass(frozen=True, slots=True)
class Person:
    id: int | float
    x: float
    y: float
    angle: float


@dataclass(frozen=True, slots=True)
class Thing:
    """An object of the scene (chair, table, ...) with its real footprint and angle."""

    id: int | float
    type: str
    x: float
    y: float
    angle: float
    shape: Footprint


@dataclass(frozen=True, slots=True)
class Goal:
    type: str
    x: float
    y: float
    angle: float
    pos_threshold: float
    angle_threshold: float
    human: Any = None

    @property
    def heading_matters(self) -> bool:
        """False when `angle_threshold` ≥ π (any final heading is accepted)."""
        return self.angle_threshold < math.pi


@dataclass(frozen=True, slots=True)
class SceneFrame:
    index: int
    t: float
    """Seconds since the first frame."""
    timestamp: float
    """The frame's timestamp as in the file."""
    robot: Robot
    goal: Goal
    people: tuple[Person, ...]
    objects: tuple[Thing, ...]
    goal_distance: float
    """Robot centre to goal position (m)."""
    person_distance: float | None
    """Robot disc to the nearest person's centre (m), None without people."""
    object_distance: float | None
    """Robot disc to the nearest object footprint (m), None without objects."""
    wall_distance: float | None
    """Robot disc to the nearest wall segment (m), None without walls."""
    at_goal: bool
    """Inside the goal's position threshold (and heading threshold, when it matters)."""


@dataclass(frozen=True)
class Scene:
    frames: tuple[SceneFrame, ...]
    walls: tuple[Wall, ...]
    context: str | None = None
    info: dict[str, Any] = field(default_factory=dict)
    """Episode facts from the trajectory's `metadata` JSON (fleet, robot, episode, close_reason, ...)."""
    area_semantics: str | None = None
    grid: dict[str, Any] | None = None

    @property
    def duration(self) -> float:
        return self.frames[-1].t if self.frames else 0.0

    @property
    def epoch_time(self) -> bool:
        """Whether frame timestamps are seconds since the epoch."""
        return bool(self.frames) and self.frames[0].timestamp >= EPOCH_LIKE

    def path(self, upto: int | None = None) -> list[Point]:
        """Robot positions of frames 0..upto (all frames when None): the trail."""
        frames = self.frames if upto is None else self.frames[: upto + 1]
        return [(f.robot.x, f.robot.y) for f in frames]

    def as_dict(self) -> dict[str, Any]:
        """The scene as compact JSON-ready data for a browser canvas (the rating app): walls, bounds, context
        and per frame t, robot [x, y, angle, speed], people [[id, x, y, angle]], objects [[id, type, x, y,
        angle, kind, width, length]], goal [x, y, angle, pos_threshold, angle_threshold]; shapes as
        [kind, width, length] (robot: from the first frame; objects inline)."""
        first = self.frames[0].robot.shape if self.frames else Footprint("circle", 0.5, 0.5)

        def r(v: float) -> float:
            return round(v, 4)

        return {
            "walls": [[r(v) for v in w] for w in self.walls], "bounds": [r(v) for v in self.bounds()],
            "context": self.context, "info": self.info, "robot_shape": [first.kind, first.width, first.length],
            "frames": [{"t": r(f.t), "robot": [r(f.robot.x), r(f.robot.y), r(f.robot.angle), r(f.robot.speed)],
                        "people": [[p.id, r(p.x), r(p.y), r(p.angle)] for p in f.people],
                        "objects": [[o.id, o.type, r(o.x), r(o.y), r(o.angle), o.shape.kind, o.shape.width,
                                     o.shape.length] for o in f.objects],
                        "goal": [r(f.goal.x), r(f.goal.y), r(f.goal.angle), f.goal.pos_threshold,
                                 f.goal.angle_threshold]} for f in self.frames],
        }

    def bounds(self, margin: float = 0.5) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of everything in the scene, plus `margin` metres."""
        xs: list[float] = []
        ys: list[float] = []
        for x1, y1, x2, y2 in self.walls:
            xs += [x1, x2]
            ys += [y1, y2]
        for f in self.frames:
            r = f.robot.shape.radius
            xs += [f.robot.x - r, f.robot.x + r, f.goal.x]
            ys += [f.robot.y - r, f.robot.y + r, f.goal.y]
            for p in f.people:
                xs.append(p.x)
                ys.append(p.y)
            for o in f.objects:
                ext = max(o.shape.length, o.shape.width) / 2
                xs += [o.x - ext, o.x + ext]
                ys += [o.y - ext, o.y + ext]
        if not xs:
            return (-1.0, -1.0, 1.0, 1.0)
        return (min(xs) - margin, min(ys) - margin, max(xs) + margin, max(ys) + margin)


def _num(value: Any, default: float = 0.0) -> float:
    if type(value) is float and value - value == 0.0:  # the common case first: a finite float
        return value
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return default
    return float(value)


def footprint(shape: Mapping[str, Any] | None, default: float = 0.5) -> Footprint:
    """A `Footprint` from a shape dict, tolerating `Circle`, `height` for `length` and missing sizes."""
    if not isinstance(shape, Mapping):
        return Footprint("circle", default, default)
    kind = str(shape.get("type", "circle")).lower()
    length = _num(shape.get("length", shape.get("height")), 0.0)
    width = _num(shape.get("width"), 0.0)
    if length <= 0:
        length = width if width > 0 else default
    if width <= 0:
        width = length
    points: tuple[Point, ...] = ()
    if kind == "polygon":
        points = tuple((_num(p[0]), _num(p[1])) for p in shape.get("points") or () if len(p) >= 2)
    elif kind not in ("circle", "rectangle"):
        kind = "rectangle"
    return Footprint(kind, width, length, points)


def _robot_shape(robot: Mapping[str, Any]) -> Footprint:
    if "shape" not in robot and "radius" in robot:
        d = 2 * _num(robot.get("radius"), 0.25)
        return Footprint("circle", d, d)
    return footprint(robot.get("shape"))


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def segment_distance(px: float, py: float, x1: float, y1: float, x2: float, y2: float) -> float:
    """Distance from point (px, py) to the segment (x1, y1)–(x2, y2)."""
    dx, dy = x2 - x1, y2 - y1
    n = dx * dx + dy * dy
    u = 0.0 if n == 0 else max(0.0, min(1.0, ((px - x1) * dx + (py - y1) * dy) / n))
    return math.hypot(px - x1 - u * dx, py - y1 - u * dy)


def _inside(px: float, py: float, poly: Sequence[Point]) -> bool:
    inside = False
    n = len(poly)
    for i in range(n):
        x1, y1 = poly[i]
        x2, y2 = poly[(i + 1) % n]
        if (y1 > py) != (y2 > py) and px < (x2 - x1) * (py - y1) / (y2 - y1) + x1:
            inside = not inside
    return inside


def object_distance(px: float, py: float, o: Thing) -> float:
    """Distance from a point to an object's footprint (0 inside)."""
    if o.shape.kind == "circle":
        return max(0.0, math.hypot(px - o.x, py - o.y) - o.shape.length / 2)
    poly = o.shape.outline(o.x, o.y, o.angle)
    if _inside(px, py, poly):
        return 0.0
    return min(segment_distance(px, py, *poly[i], *poly[(i + 1) % len(poly)]) for i in range(len(poly)))


def _info(metadata: Any) -> dict[str, Any]:
    if isinstance(metadata, str) and metadata.startswith("{"):
        try:
            value = json.loads(metadata)
        except ValueError:
            return {}
        return value if isinstance(value, dict) else {}
    return {}


def _goal(goal: Mapping[str, Any] | None, rx: float, ry: float, ra: float) -> Goal:
    g = goal if isinstance(goal, Mapping) else {}
    return Goal(type=str(g.get("type", "go-to")), x=_num(g.get("x"), rx), y=_num(g.get("y"), ry),
                angle=_num(g.get("angle"), ra),
                pos_threshold=_num(g.get("pos_threshold", g.get("pos_th")), 0.0),
                angle_threshold=_num(g.get("angle_threshold", g.get("angle_th")), math.pi),
                human=g.get("human"))


def _walls(raw: Any) -> tuple[Wall, ...]:
    out = []
    for w in raw or ():
        if isinstance(w, list | tuple) and len(w) == 4:
            out.append((_num(w[0]), _num(w[1]), _num(w[2]), _num(w[3])))
    return tuple(out)


def describe(trajectory: Mapping[str, Any] | Any) -> Scene:
    """The scene of a trajectory (a dict in the SocNav format, or a `spec.trajectory.Trajectory`)."""
    if not isinstance(trajectory, Mapping):
        trajectory = trajectory.to_json_dict()
    raw_frames = [f for f in trajectory.get("sequence") or () if isinstance(f, Mapping)
                  and isinstance(f.get("robot"), Mapping)]
    walls = _walls(trajectory.get("walls"))
    frames: list[SceneFrame] = []
    t0 = _num(raw_frames[0].get("timestamp")) if raw_frames else 0.0
    prev: tuple[float, float, float, float] | None = None
    shape = Footprint("circle", 0.5, 0.5)
    for k, f in enumerate(raw_frames):
        r = f["robot"]
        ts = _num(f.get("timestamp"), t0)
        x, y, a = _num(r.get("x")), _num(r.get("y")), _num(r.get("angle"))
        if "shape" in r or "radius" in r:
            shape = _robot_shape(r)
        speed = angular = 0.0
        if prev is not None and ts > prev[0]:
            dt = ts - prev[0]
            speed = math.hypot(x - prev[1], y - prev[2]) / dt
            angular = _wrap(a - prev[3]) / dt
        prev = (ts, x, y, a)
        robot = Robot(x, y, a, shape, speed, angular)
        goal = _goal(f.get("goal"), x, y, a)
        people = tuple(Person(p.get("id", i), _num(p.get("x")), _num(p.get("y")), _num(p.get("angle")))
                       for i, p in enumerate(f.get("people") or ()) if isinstance(p, Mapping))
        objects = tuple(Thing(o.get("id", i), str(o.get("type", "object")), _num(o.get("x")), _num(o.get("y")),
                              _num(o.get("angle")), footprint(o.get("shape", o.get("size"))))
                        for i, o in enumerate(f.get("objects") or ()) if isinstance(o, Mapping))
        rad = shape.radius
        dg = math.hypot(goal.x - x, goal.y - y)
        dp = min((math.hypot(p.x - x, p.y - y) - rad for p in people), default=None)
        do = min((object_distance(x, y, o) - rad for o in objects), default=None)
        dw = min((segment_distance(x, y, *w) - rad for w in walls), default=None)
        at_goal = dg <= goal.pos_threshold and (not goal.heading_matters
                                                or abs(_wrap(a - goal.angle)) <= goal.angle_threshold)
        frames.append(SceneFrame(k, ts - t0, ts, robot, goal, people, objects, dg, dp, do, dw, at_goal))
    # the first frame has no previous pose: give it the second frame's speeds
    if len(frames) >= 2:
        f0, f1 = frames[0], frames[1]
        r0 = f0.robot
        frames[0] = SceneFrame(0, f0.t, f0.timestamp, Robot(r0.x, r0.y, r0.angle, r0.shape, f1.robot.speed,
                                                            f1.robot.angular_speed),
                               f0.goal, f0.people, f0.objects, f0.goal_distance, f0.person_distance,
                               f0.object_distance, f0.wall_distance, f0.at_goal)
    context = trajectory.get("context_description")
    grid = trajectory.get("grid")
    area = trajectory.get("area_semantics")
    return Scene(tuple(frames), walls, context.rstrip() if isinstance(context, str) else None,
                 _info(trajectory.get("metadata")), area if isinstance(area, str) else None,
                 grid if isinstance(grid, dict) and grid else None)


def static_objects(scene: Scene, tolerance: float = 0.05) -> list[Thing]:
    """Objects (by id) whose pose never moves more than `tolerance` (m, rad) during the episode."""
    first: dict[Any, Thing] = {}
    moving: set[Any] = set()
    for f in scene.frames:
        for o in f.objects:
            key = (o.id, o.type)
            ref = first.setdefault(key, o)
            if (abs(o.x - ref.x) > tolerance or abs(o.y - ref.y) > tolerance
                    or abs(_wrap(o.angle - ref.angle)) > tolerance):
                moving.add(key)
    return [o for key, o in first.items() if key not in moving]


def simplify(points: Iterable[Point], tolerance: float = 0.02) -> list[int]:
    """Indices of a polyline kept by Ramer–Douglas–Peucker with `tolerance` metres (first and last kept)."""
    pts = list(points)
    n = len(pts)
    if n <= 2:
        return list(range(n))
    keep = [False] * n
    keep[0] = keep[-1] = True
    stack = [(0, n - 1)]
    while stack:
        i, j = stack.pop()
        best, best_d = -1, tolerance
        x1, y1 = pts[i]
        x2, y2 = pts[j]
        for m in range(i + 1, j):
            d = segment_distance(pts[m][0], pts[m][1], x1, y1, x2, y2)
            if d > best_d:
                best, best_d = m, d
        if best >= 0:
            keep[best] = True
            stack += [(i, best), (best, j)]
    return [i for i in range(n) if keep[i]]
