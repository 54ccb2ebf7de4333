"""Foxglove scene channels of an episode: `/scene`, `/scene/trail`, `/scene/static`, `/scene/goal`
(foxglove.SceneUpdate), `/tf` (foxglove.FrameTransforms, world → robot), `/events` (foxglove.Log), `/grid`
(foxglove.Grid) and `/metrics` (socnav.SceneMetrics).

Messages are JSON (message encoding "json") with JSON Schemas (schema encoding "jsonschema") generated from
the pydantic models below, which follow Foxglove's documented field lists (every field present, times as
`{sec, nsec}`, enums as integers); the schema names are Foxglove's, so its 3D, Log and Plot panels
recognise the channels. `tests/test_scene.py` builds every message through the `foxglove-sdk` types.

Each `/scene` message is a complete snapshot of its frame (robot with heading arrow, people with heading and
id, moving objects, the trail since the last `/scene/trail` update), plus deletions of people/objects that
left; `/scene/trail` carries the whole (simplified) trail once a second of episode time, `/scene/static` the
walls and the objects that never move (objects in their real shape and angle) every 10 s, `/scene/goal` the
goal with its threshold circle and heading when it changes and every 10 s. A player that seeks shows the
latest message of each topic, so the scene is right at once, and nothing large is repeated in every frame.
"""

from __future__ import annotations

import base64
import json
import math
from collections.abc import Callable, Mapping, Sequence
from enum import IntEnum
from functools import cache
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from socnav_stream.scene.describe import Footprint, Goal, Point, Scene, SceneFrame, Thing, simplify, static_objects

Message = tuple[str, str, str, bytes, str, int, bytes]
"""(topic, schema_name, schema_encoding, schema_data, message_encoding, log_ns, data): one MCAP message, as
`archive.EpisodeWriter.close(extra_messages=...)` and `add_foreign(...)` take it."""

# ---------------------------------------------------------------------------------------------------------
# Foxglove message models (for the JSON Schemas; messages themselves are built as plain dicts, see below)


class _F(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Time(_F):
    """A timestamp: seconds and nanoseconds since the epoch."""

    sec: int = Field(ge=0, le=2**32 - 1)
    nsec: int = Field(ge=0, le=999_999_999)


class Duration(_F):
    sec: int = Field(ge=-(2**31), le=2**31 - 1)
    nsec: int = Field(ge=0, le=999_999_999)


class Vector2(_F):
    x: float
    y: float


class Vector3(_F):
    x: float
    y: float
    z: float


class Point3(_F):
    x: float
    y: float
    z: float


class Quaternion(_F):
    x: float
    y: float
    z: float
    w: float


class Pose(_F):
    position: Vector3
    orientation: Quaternion


class Color(_F):
    r: float = Field(ge=0, le=1)
    g: float = Field(ge=0, le=1)
    b: float = Field(ge=0, le=1)
    a: float = Field(ge=0, le=1)


class KeyValuePair(_F):
    key: str
    value: str


class ArrowPrimitive(_F):
    pose: Pose
    shaft_length: float
    shaft_diameter: float
    head_length: float
    head_diameter: float
    color: Color


class CubePrimitive(_F):
    pose: Pose
    size: Vector3
    color: Color


class SpherePrimitive(_F):
    pose: Pose
    size: Vector3
    color: Color


class CylinderPrimitive(_F):
    pose: Pose
    size: Vector3
    bottom_scale: float
    top_scale: float
    color: Color


class LineType(IntEnum):
    LINE_STRIP = 0
    LINE_LOOP = 1
    LINE_LIST = 2


class LinePrimitive(_F):
    type: LineType
    pose: Pose
    thickness: float
    scale_invariant: bool
    points: list[Point3]
    color: Color
    colors: list[Color]
    indices: list[int]


class TriangleListPrimitive(_F):
    pose: Pose
    points: list[Point3]
    color: Color
    colors: list[Color]
    indices: list[int]


class TextPrimitive(_F):
    pose: Pose
    billboard: bool
    font_size: float
    scale_invariant: bool
    color: Color
    text: str


class ModelPrimitive(_F):
    pose: Pose
    scale: Vector3
    color: Color
    override_color: bool
    url: str
    media_type: str
    data: str = Field(json_schema_extra={"contentEncoding": "base64"})


class SceneEntity(_F):
    timestamp: Time
    frame_id: str
    id: str
    lifetime: Duration
    frame_locked: bool
    metadata: list[KeyValuePair]
    arrows: list[ArrowPrimitive]
    cubes: list[CubePrimitive]
    spheres: list[SpherePrimitive]
    cylinders: list[CylinderPrimitive]
    lines: list[LinePrimitive]
    triangles: list[TriangleListPrimitive]
    texts: list[TextPrimitive]
    models: list[ModelPrimitive]


class DeletionType(IntEnum):
    MATCHING_ID = 0
    ALL = 1


class SceneEntityDeletion(_F):
    timestamp: Time
    type: DeletionType
    id: str


class SceneUpdate(_F):
    """An update to the entities displayed in a 3D scene."""

    deletions: list[SceneEntityDeletion]
    entities: list[SceneEntity]


class FrameTransform(_F):
    timestamp: Time
    parent_frame_id: str
    child_frame_id: str
    translation: Vector3
    rotation: Quaternion


class FrameTransforms(_F):
    """An array of FrameTransform messages."""

    transforms: list[FrameTransform]


class LogLevel(IntEnum):
    UNKNOWN = 0
    DEBUG = 1
    INFO = 2
    WARNING = 3
    ERROR = 4
    FATAL = 5


class Log(_F):
    """A log message."""

    timestamp: Time
    level: LogLevel
    message: str
    name: str
    file: str
    line: int = Field(ge=0, le=2**32 - 1)


class NumericType(IntEnum):
    UNKNOWN = 0
    UINT8 = 1
    INT8 = 2
    UINT16 = 3
    INT16 = 4
    UINT32 = 5
    INT32 = 6
    FLOAT32 = 7
    FLOAT64 = 8


class PackedElementField(_F):
    name: str
    offset: int = Field(ge=0)
    type: NumericType


class Grid(_F):
    """A 2D grid of data."""

    timestamp: Time
    frame_id: str
    pose: Pose
    column_count: int = Field(ge=0)
    cell_size: Vector2
    row_stride: int = Field(ge=0)
    cell_stride: int = Field(ge=0)
    fields: list[PackedElementField]
    data: str = Field(json_schema_extra={"contentEncoding": "base64"})


class SceneMetrics(_F):
    """Per-frame quantities of an episode for plots (socnav-stream's own schema)."""

    timestamp: Time
    robot: str
    t: float = Field(description="seconds since the episode's first frame")
    speed: float = Field(description="robot speed from consecutive poses (m/s)")
    angular_speed: float = Field(description="rad/s")
    goal_distance: float = Field(description="robot centre to goal (m)")
    person_distance: float | None = Field(description="robot disc to the nearest person (m)")
    object_distance: float | None = Field(description="robot disc to the nearest object (m)")
    wall_distance: float | None = Field(description="robot disc to the nearest wall (m)")
    people: int


class ScoreUpdate(_F):
    """Latest SN26 score and provisional score of one robot (socnav-stream's own schema, live view)."""

    timestamp: Time
    fleet: str
    robot: str
    episode: str | None
    score: float | None
    model_id: str | None
    scored_episode: str | None
    provisional: float | None
    provisional_episode: str | None


SCHEMA_MODELS: dict[str, type[BaseModel]] = {
    "foxglove.SceneUpdate": SceneUpdate,
    "foxglove.FrameTransforms": FrameTransforms,
    "foxglove.Log": Log,
    "foxglove.Grid": Grid,
    "socnav.SceneMetrics": SceneMetrics,
    "socnav.ScoreUpdate": ScoreUpdate,
}
TOPICS = {"/scene": "foxglove.SceneUpdate", "/scene/trail": "foxglove.SceneUpdate",
          "/scene/static": "foxglove.SceneUpdate", "/scene/goal": "foxglove.SceneUpdate",
          "/tf": "foxglove.FrameTransforms",
          "/events": "foxglove.Log", "/grid": "foxglove.Grid", "/metrics": "socnav.SceneMetrics",
          "/scores": "socnav.ScoreUpdate"}


def _inline(node: Any, defs: Mapping[str, Any]) -> Any:
    if isinstance(node, dict):
        if "$ref" in node:
            target = _inline(defs[node["$ref"].rsplit("/", 1)[-1]], defs)
            extra = {k: _inline(v, defs) for k, v in node.items() if k != "$ref"}
            return {**target, **extra}
        return {k: _inline(v, defs) for k, v in node.items() if k != "$defs"}
    if isinstance(node, list):
        return [_inline(v, defs) for v in node]
    return node


@cache
def json_schema(name: str) -> dict[str, Any]:
    """The JSON Schema of a message type, all references inlined (Foxglove reads self-contained schemas)."""
    model = SCHEMA_MODELS[name]
    raw = model.model_json_schema()
    schema = _inline(raw, raw.get("$defs", {}))
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", **schema, "title": name}


@cache
def schema_bytes(name: str) -> bytes:
    return json.dumps(json_schema(name), separators=(",", ":")).encode()


# ---------------------------------------------------------------------------------------------------------
# message builders (plain dicts: fast at episode close; `tests/test_scene.py` proves them against the SDK)

RGBA = tuple[float, float, float, float]
ROBOT: RGBA = (0.12, 0.39, 0.85, 0.9)
TRAIL: RGBA = (0.12, 0.39, 0.85, 0.6)
PERSON: RGBA = (0.93, 0.49, 0.13, 0.9)
OBJECT: RGBA = (0.55, 0.42, 0.30, 0.9)
WALL: RGBA = (0.15, 0.15, 0.15, 1.0)
GOAL: RGBA = (0.13, 0.65, 0.30, 0.9)
GOAL_AREA: RGBA = (0.13, 0.65, 0.30, 0.3)
TEXT: RGBA = (1.0, 1.0, 1.0, 1.0)
TRAIL_POINTS = 500
"""Most recent points of the simplified trail (2 cm tolerance) sent in each `/trail` update."""
TRAIL_PERIOD = 1.0
"""Seconds of episode time between `/scene/trail` updates (each `/scene` carries the part since the last)."""
STATIC_PERIOD = 10.0
"""Seconds of episode time between `/scene/static` and `/scene/goal` repeats (the goal is also sent when it
changes)."""


def stamp(ns: int) -> dict[str, int]:
    """{sec, nsec} of a time in nanoseconds (clamped at 0)."""
    ns = max(0, int(ns))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _r(v: float) -> float:
    return round(v, 4) if type(v) is float else round(float(v), 4)


@cache
def _color(c: RGBA) -> dict[str, float]:
    """The color dict of `c`, built once (messages only read it: they are encoded as they are made)."""
    return {"r": c[0], "g": c[1], "b": c[2], "a": c[3]}


_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_sin, _cos = math.sin, math.cos


def quaternion(yaw: float) -> dict[str, float]:
    """Rotation about +z by `yaw` radians."""
    if yaw == 0.0 and math.copysign(1.0, yaw) > 0.0:  # the common pose(x, y): as computed, but cheaper
        return dict(_IDENTITY)
    h = yaw / 2
    return {"x": 0.0, "y": 0.0, "z": round(_sin(h), 4), "w": round(_cos(h), 4)}


def pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> dict[str, Any]:
    return {"position": {"x": _r(x), "y": _r(y), "z": _r(z)}, "orientation": quaternion(yaw)}


def _pt(x: float, y: float, z: float = 0.0) -> dict[str, float]:
    return {"x": _r(x), "y": _r(y), "z": z}


def entity(ts: dict[str, int], frame_id: str, ident: str, *, metadata: Mapping[str, Any] | None = None,
           **primitives: list[dict[str, Any]]) -> dict[str, Any]:
    """A foxglove.SceneEntity with every field present (lifetime 0: until replaced)."""
    e: dict[str, Any] = {"timestamp": ts, "frame_id": frame_id, "id": ident, "lifetime": {"sec": 0, "nsec": 0},
                         "frame_locked": False,
                         "metadata": [{"key": str(k), "value": str(v)} for k, v in (metadata or {}).items()]}
    for name in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        e[name] = primitives.pop(name, [])
    if primitives:
        raise TypeError(f"unknown primitive lists: {sorted(primitives)}")
    return e


def arrow(x: float, y: float, yaw: float, length: float, color: RGBA, z: float = 0.0) -> dict[str, Any]:
    head = min(0.25, 0.4 * length)
    return {"pose": pose(x, y, z, yaw), "shaft_length": _r(max(length - head, 0.01)),
            "shaft_diameter": _r(max(0.03, 0.12 * length)), "head_length": _r(head),
            "head_diameter": _r(max(0.08, 0.3 * length)), "color": _color(color)}


def cylinder(x: float, y: float, yaw: float, dx: float, dy: float, height: float, color: RGBA,
             z0: float = 0.0) -> dict[str, Any]:
    return {"pose": pose(x, y, z0 + height / 2, yaw), "size": {"x": _r(dx), "y": _r(dy), "z": _r(height)},
            "bottom_scale": 1.0, "top_scale": 1.0, "color": _color(color)}


def cube(x: float, y: float, yaw: float, dx: float, dy: float, height: float, color: RGBA,
         z0: float = 0.0) -> dict[str, Any]:
    return {"pose": pose(x, y, z0 + height / 2, yaw), "size": {"x": _r(dx), "y": _r(dy), "z": _r(height)},
            "color": _color(color)}


def line(points: Sequence[Point], color: RGBA, kind: LineType = LineType.LINE_STRIP, thickness: float = 0.04,
         z: float = 0.0) -> dict[str, Any]:
    return {"type": int(kind), "pose": pose(0.0, 0.0), "thickness": thickness, "scale_invariant": False,
            "points": [_pt(x, y, z) for x, y in points], "color": _color(color), "colors": [], "indices": []}


def text(x: float, y: float, z: float, label: str, size: float = 0.25, color: RGBA = TEXT) -> dict[str, Any]:
    return {"pose": pose(x, y, z), "billboard": True, "font_size": size, "scale_invariant": False,
            "color": _color(color), "text": label}


def footprint_primitives(shape: Footprint, x: float, y: float, angle: float, height: float,
                         color: RGBA) -> dict[str, list[dict[str, Any]]]:
    """The shape as Foxglove primitives: circle → cylinder, rectangle → cube, polygon → line loop."""
    if shape.kind == "circle":
        return {"cylinders": [cylinder(x, y, angle, shape.length, shape.length, height, color)]}
    if shape.kind == "polygon" and shape.points:
        return {"lines": [line(shape.outline(x, y, angle), color, LineType.LINE_LOOP, 0.05, height)]}
    return {"cubes": [cube(x, y, angle, shape.length, shape.width, height, color)]}


def circle_points(x: float, y: float, r: float, n: int = 48) -> list[Point]:
    return [(x + r * math.cos(2 * math.pi * i / n), y + r * math.sin(2 * math.pi * i / n)) for i in range(n)]


def _ident(v: Any) -> str:
    return str(int(v)) if isinstance(v, float) and v.is_integer() else str(v)


def frame_entities(scene_walls: Sequence[tuple[float, float, float, float]], f: SceneFrame, recent: Sequence[Point],
                   ts: dict[str, int], *, ns: str = "", frame_id: str = "world", label: str = "robot",
                   objects: Sequence[Thing] | None = None, with_goal: bool = True) -> list[dict[str, Any]]:
    """The entities of one frame; ids are prefixed by `ns` (e.g. "fleetA/r1/") in the live view.

    recent: the robot's positions since the last `trail_entity` update, ending at the frame's
    (the `trail/recent` entity joins the periodically sent full trail to the robot); objects: the objects
    to include (default: all of the frame's); with_goal: include the goal. Pass no walls, only moving objects
    and no goal when `static_entities` and `goal_entity` go on their own topics."""
    r = f.robot
    sh = r.shape
    size = max(sh.length, sh.width)
    robot = footprint_primitives(sh, r.x, r.y, r.angle, 0.3, ROBOT)
    robot.setdefault("cylinders", [])
    robot["arrows"] = [arrow(r.x, r.y, r.angle, max(0.5, size), ROBOT, z=0.32)]
    robot["texts"] = [text(r.x, r.y, 0.8, label)]
    out = [entity(ts, frame_id, f"{ns}robot", metadata={"speed": f"{r.speed:.2f}", "t": f"{f.t:.2f}"}, **robot)]
    if len(recent) >= 2:
        out.append(entity(ts, frame_id, f"{ns}trail/recent", lines=[line(recent, TRAIL, thickness=0.05, z=0.01)]))
    for p in f.people:
        pid = _ident(p.id)
        out.append(entity(ts, frame_id, f"{ns}person/{pid}", metadata={"id": pid},
                          cylinders=[cylinder(p.x, p.y, p.angle, 0.45, 0.45, 1.0, PERSON)],
                          arrows=[arrow(p.x, p.y, p.angle, 0.6, PERSON, z=1.02)],
                          texts=[text(p.x, p.y, 1.4, pid)]))
    out += static_entities(scene_walls, f.objects if objects is None else objects, ts, ns=ns, frame_id=frame_id)
    if with_goal:
        out.append(goal_entity(f.goal, ts, ns=ns, frame_id=frame_id))
    return out


def goal_entity(g: Goal, ts: dict[str, int], *, ns: str = "", frame_id: str = "world") -> dict[str, Any]:
    """The goal (`<ns>goal`): position, threshold circle (a flat disc) and heading arrow when it matters."""
    goal: dict[str, list[dict[str, Any]]] = {
        # the threshold circle as a flat translucent disc (one primitive, not a polyline of 48 points)
        "cylinders": [cylinder(g.x, g.y, 0.0, 2 * max(g.pos_threshold, 0.05), 2 * max(g.pos_threshold, 0.05), 0.01,
                               GOAL_AREA),
                      cylinder(g.x, g.y, g.angle, 0.12, 0.12, 0.05, GOAL)],
    }
    if g.heading_matters:
        goal["arrows"] = [arrow(g.x, g.y, g.angle, 0.6, GOAL, z=0.05)]
    return entity(ts, frame_id, f"{ns}goal", metadata={"type": g.type, "pos_threshold": g.pos_threshold,
                                                       "angle_threshold": g.angle_threshold}, **goal)


def static_entities(walls: Sequence[tuple[float, float, float, float]], objects: Sequence[Thing],
                    ts: dict[str, int], *, ns: str = "", frame_id: str = "world") -> list[dict[str, Any]]:
    """Objects (`<ns>object/<id>`, real shape and angle, type label) and walls (`<ns>walls`, a line list)."""
    out = []
    for o in objects:
        oid = _ident(o.id)
        prims = footprint_primitives(o.shape, o.x, o.y, o.angle, 0.75, OBJECT)
        prims["texts"] = [text(o.x, o.y, 1.0, o.type, 0.2)]
        out.append(entity(ts, frame_id, f"{ns}object/{oid}", metadata={"id": oid, "type": o.type}, **prims))
    if walls:
        pts: list[Point] = []
        for x1, y1, x2, y2 in walls:
            pts += [(x1, y1), (x2, y2)]
        out.append(entity(ts, frame_id, f"{ns}walls", lines=[line(pts, WALL, LineType.LINE_LIST, 0.08)]))
    return out


def trail_entity(points: Sequence[Point], ts: dict[str, int], *, ns: str = "",
                 frame_id: str = "world") -> dict[str, Any]:
    """The robot's trail so far as one line strip entity `<ns>trail`."""
    return entity(ts, frame_id, f"{ns}trail", lines=[line(points, TRAIL, thickness=0.05, z=0.01)])


def scene_update(entities: list[dict[str, Any]], deleted: Sequence[str] = (),
                 ts: dict[str, int] | None = None) -> dict[str, Any]:
    ts = ts or stamp(0)
    return {"deletions": [{"timestamp": ts, "type": int(DeletionType.MATCHING_ID), "id": i} for i in deleted],
            "entities": entities}


def frame_transforms(ts: dict[str, int], x: float, y: float, angle: float, child: str = "robot",
                     parent: str = "world") -> dict[str, Any]:
    return {"transforms": [{"timestamp": ts, "parent_frame_id": parent, "child_frame_id": child,
                            "translation": {"x": _r(x), "y": _r(y), "z": 0.0}, "rotation": quaternion(angle)}]}


def log(ts: dict[str, int], level: LogLevel, message: str, name: str = "socnav") -> dict[str, Any]:
    return {"timestamp": ts, "level": int(level), "message": message, "name": name, "file": "", "line": 0}


def metrics(ts: dict[str, int], f: SceneFrame, robot: str = "robot") -> dict[str, Any]:
    def opt(v: float | None) -> float | None:
        return None if v is None else _r(v)
    return {"timestamp": ts, "robot": robot, "t": _r(f.t), "speed": _r(f.robot.speed),
            "angular_speed": _r(f.robot.angular_speed), "goal_distance": _r(f.goal_distance),
            "person_distance": opt(f.person_distance), "object_distance": opt(f.object_distance),
            "wall_distance": opt(f.wall_distance), "people": len(f.people)}


def grid_message(grid: Mapping[str, Any], ts: dict[str, int], frame_id: str = "world") -> dict[str, Any]:
    """A §A.2 grid as foxglove.Grid: int8 cells, row 0 at the origin (the §A.2 rows flipped)."""
    rows = grid["data"]
    width = int(grid["width"])
    try:  # as bytes(v & 0xFF for row in reversed(rows) for v in row), ~10x faster
        cells = np.asarray(rows, dtype=np.int64)[::-1] if rows else np.zeros(0, dtype=np.int64)
        data = (cells & 0xFF).astype(np.uint8).tobytes()
    except (ValueError, TypeError, OverflowError):  # ragged rows
        data = bytes(int(v) & 0xFF for row in reversed(rows) for v in row)
    cell = float(grid["cell_size"])
    return {"timestamp": ts, "frame_id": frame_id,
            "pose": pose(float(grid["x_orig"]), float(grid["y_orig"]), -0.01, float(grid.get("angle_orig", 0.0))),
            "column_count": width, "cell_size": {"x": cell, "y": cell}, "row_stride": width, "cell_stride": 1,
            "fields": [{"name": "occupancy", "offset": 0, "type": int(NumericType.INT8)}],
            "data": base64.b64encode(data).decode()}


# ---------------------------------------------------------------------------------------------------------
# the archive channels of one episode


try:  # msgspec (a dependency) encodes these dicts ~5x faster than json; same compact output
    from msgspec.json import encode as _dumps
except ImportError:  # pragma: no cover
    def _dumps(obj: Any) -> bytes:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def _trail_indices(scene: Scene) -> list[int]:
    return simplify(scene.path(), tolerance=0.02)


def messages(scene: Scene, *, time_base_ns: int | None = None, relative_start_ns: int = 0, reason: str | None = None,
             counts: Mapping[str, int] | None = None, closed_ns: int | None = None, max_rate: float = 10.0,
             frame_id: str = "world", robot_frame: str = "robot", name: str | None = None) -> list[Message]:
    """Every Foxglove message of an episode, for `EpisodeWriter.close(extra_messages=...)`.

    scene: from `describe(trajectory)`.
    time_base_ns: log time of the first frame; default: the frame timestamps themselves when they are epoch
        seconds, else `relative_start_ns` (e.g. the episode's opening wall time, so the scene lines up with
        the raw channels). Later frames add their time since the first frame.
    reason: close reason for the closing event (default: `close_reason` of the trajectory metadata).
    counts: e.g. {"late": 2, "lost": 0, "rejected": 1}, reported in the closing event.
    closed_ns: log time of the closing event (default: the last frame's).
    max_rate: at most this many `/scene`, `/tf` and `/metrics` messages per second of episode time
        (frames closer than 1/max_rate are skipped; the last frame is always sent). 0: every frame.
    """
    if not scene.frames:
        return []
    t0 = scene.frames[0].timestamp
    base = time_base_ns if time_base_ns is not None else (round(t0 * 1e9) if scene.epoch_time else relative_start_ns)
    info = scene.info
    who = name or "/".join(str(info[k]) for k in ("fleet", "robot") if info.get(k)) or "socnav"
    out: list[Message] = []

    def add(topic: str, log_ns: int, payload: dict[str, Any]) -> None:
        schema = TOPICS[topic]
        out.append((topic, schema, "jsonschema", schema_bytes(schema), "json", log_ns, _dumps(payload)))

    def at(f: SceneFrame) -> int:
        return base + round(f.t * 1e9)

    first, last = scene.frames[0], scene.frames[-1]
    ts0 = stamp(at(first))
    episode = info.get("episode")
    ctx = f"; context: {scene.context}" if scene.context else ""
    g = first.goal
    add("/events", at(first), log(ts0, LogLevel.INFO, f"episode {episode or ''} start: {g.type} to "
                                  f"({g.x:.2f}, {g.y:.2f}) within {g.pos_threshold:.2f} m{ctx}".replace("  ", " "),
                                  who))
    if scene.grid:
        add("/grid", at(first), grid_message(scene.grid, ts0, frame_id))
    trail_idx = _trail_indices(scene)
    j = 0
    prev_ids: set[str] = set()
    min_dt = 1.0 / max_rate if max_rate > 0 else 0.0
    last_t = -math.inf
    trail_t, trail_from = -math.inf, 0
    fixed = static_objects(scene)
    fixed_ids = {(o.id, o.type) for o in fixed}
    static_t, static_ents = -math.inf, None
    goal_t, goal_sent = -math.inf, None
    reached = False
    goal_key = (g.x, g.y, g.angle)
    for f in scene.frames:
        ns_f = at(f)
        ts = stamp(ns_f)
        key = (f.goal.x, f.goal.y, f.goal.angle)
        if key != goal_key:
            goal_key, reached = key, False
            add("/events", ns_f, log(ts, LogLevel.INFO, f"new goal ({f.goal.x:.2f}, {f.goal.y:.2f})", who))
        if f.at_goal and not reached:
            reached = True
            add("/events", ns_f, log(ts, LogLevel.INFO, f"goal reached at t={f.t:.1f} s", who))
        while j < len(trail_idx) and trail_idx[j] <= f.index:
            j += 1
        if f is not last and f.t - last_t < min_dt - 1e-9:
            continue
        last_t = f.t
        if f is first or f is last or f.t - trail_t >= TRAIL_PERIOD - 1e-9:
            kept = [(k.robot.x, k.robot.y) for k in (scene.frames[i] for i in trail_idx[max(0, j - TRAIL_POINTS):j])]
            if not kept or kept[-1] != (f.robot.x, f.robot.y):
                kept.append((f.robot.x, f.robot.y))
            add("/scene/trail", ns_f, scene_update([trail_entity(kept, ts, frame_id=frame_id)], (), ts))
            trail_t, trail_from = f.t, f.index
        if static_ents is None or f.t - static_t >= STATIC_PERIOD - 1e-9:
            static_t = f.t
            static_ents = static_entities(scene.walls, fixed, ts, frame_id=frame_id)
            if static_ents:
                add("/scene/static", ns_f, scene_update(static_ents, (), ts))
        if f.goal != goal_sent or f.t - goal_t >= STATIC_PERIOD - 1e-9:
            goal_sent, goal_t = f.goal, f.t
            add("/scene/goal", ns_f, scene_update([goal_entity(f.goal, ts, frame_id=frame_id)], (), ts))
        recent = [(k.robot.x, k.robot.y) for k in scene.frames[trail_from:f.index + 1]]
        moving = [o for o in f.objects if (o.id, o.type) not in fixed_ids]
        ents = frame_entities((), f, recent, ts, frame_id=frame_id, label=str(info.get("robot", "robot")),
                              objects=moving, with_goal=False)
        ids = {e["id"] for e in ents}
        add("/scene", ns_f, scene_update(ents, sorted(prev_ids - ids), ts))
        prev_ids = ids
        add("/tf", ns_f, frame_transforms(ts, f.robot.x, f.robot.y, f.robot.angle, robot_frame, frame_id))
        add("/metrics", ns_f, metrics(ts, f, str(info.get("robot", "robot"))))
    end_ns = closed_ns if closed_ns is not None else at(last)
    why = reason or info.get("close_reason") or "end"
    c = dict(counts or {})
    level = LogLevel.WARNING if any(c.get(k) for k in ("lost", "late", "rejected")) else LogLevel.INFO
    detail = ", ".join(f"{k} {v}" for k, v in c.items())
    text_ = f"episode {episode or ''} closed: {why}; {len(scene.frames)} frames, {scene.duration:.1f} s"
    if detail:
        text_ += f"; samples {detail}"
    add("/events", end_ns, log(stamp(end_ns), level, text_.replace("  ", " "), who))
    out.sort(key=lambda m: m[5])  # stable: events before the frame they describe
    return out


def validators() -> dict[str, Callable[[dict[str, Any]], Any]]:
    """Pydantic validators of every schema (tests and `socnav info`)."""
    return {name: model.model_validate for name, model in SCHEMA_MODELS.items()}
