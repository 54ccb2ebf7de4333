"""Tolerant reading of real SocNav files (SN26_SPEC §A.4–§A.7) and canonical writing.

Every variant seen in the wild is mapped onto the canonical model with a warning that says what was
read as what. Numbers are never changed, so reference-mode features are unaffected by the mapping.
"""

from __future__ import annotations

import contextlib
import gc
import json
import math
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from socnav_stream.errors import TrajectoryError, UnreadableFileError
from socnav_stream.spec.issues import Issue, aggregate, from_validation_error, location
from socnav_stream.spec.trajectory import Trajectory

PathLike = str | os.PathLike[str]


@contextlib.contextmanager
def paused_gc() -> Iterator[None]:
    """Building ~10^5 small objects at once makes the cyclic GC rescan the growing heap again and again
    (3x the parse time on a 3000-frame file); none of them form cycles, so pause it meanwhile."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def load_json(path: PathLike) -> Any:
    """Parse a JSON file, turning every way it can be unreadable into one `UnreadableFileError`."""
    name = os.fspath(path)
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise UnreadableFileError(f"{name}: cannot read: {exc.strerror or exc}") from None
    return parse_json_bytes(data, name)


def parse_json_bytes(data: bytes, name: str = "<input>") -> Any:
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise UnreadableFileError(f"{name}: not UTF-8 text (byte {exc.start})") from None
    if not text.strip():
        raise UnreadableFileError(f"{name}: empty file")
    try:
        with paused_gc():
            return json.loads(text)
    except json.JSONDecodeError as exc:
        raise UnreadableFileError(f"{name}: invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    except RecursionError:
        raise UnreadableFileError(f"{name}: JSON nested too deeply") from None
    except ValueError as exc:  # e.g. an integer literal with thousands of digits
        raise UnreadableFileError(f"{name}: invalid JSON: {exc}") from None


class _Fixer:
    """Applies the known variant fixes to a raw dict in place, recording a warning (or error) for each."""

    def __init__(self) -> None:
        self.issues: list[Issue] = []

    def warn(self, loc: list[str | int], msg: str) -> None:
        self.issues.append(Issue("warning", location(loc), msg))

    def error(self, loc: list[str | int], msg: str) -> None:
        self.issues.append(Issue("error", location(loc), msg))

    def root(self, raw: dict[str, Any]) -> None:
        seq = raw.get("sequence")
        if "walls" not in raw:
            first = seq[0] if isinstance(seq, list) and seq and isinstance(seq[0], dict) else {}
            if isinstance(first.get("walls"), list):
                raw["walls"] = first["walls"]
                self.warn(["walls"], "missing at the root; taken from sequence[0].walls (old layout)")
            else:
                raw["walls"] = []
                self.warn(["walls"], "missing; read as [] (no walls)")
        grid = raw.get("grid")
        if isinstance(grid, dict):
            self.grid(grid)
        if isinstance(seq, list):
            for i, frame in enumerate(seq):
                if isinstance(frame, dict):
                    self.frame(frame, ["sequence", i])

    def grid(self, grid: dict[str, Any]) -> None:
        if not grid:
            self.warn(["grid"], "empty object tolerated (the metric never reads the grid)")
            return
        origin = grid.get("origin")
        if "x_orig" not in grid and isinstance(origin, list) and len(origin) >= 3:
            grid["x_orig"], grid["y_orig"], grid["angle_orig"] = origin[1], origin[0], origin[2]
            self.warn(["grid", "origin"], "old origin array read as x_orig=origin[1], y_orig=origin[0]")
        data = grid.get("data")
        w, h = grid.get("width"), grid.get("height")
        if isinstance(data, list) and isinstance(w, int) and isinstance(h, int):
            if len(data) != h or any(not isinstance(r, list) or len(r) != w for r in data):
                self.warn(["grid", "data"], f"shape does not match width={w} x height={h}")

    def frame(self, frame: dict[str, Any], loc: list[str | int]) -> None:
        if "walls" in frame:
            frame.pop("walls")
            self.warn([*loc, "walls"], "per-frame walls dropped (walls are static and stored at the root)")
        robot = frame.get("robot")
        if isinstance(robot, dict):
            self.robot(robot, [*loc, "robot"], frame)
        goal = frame.get("goal")
        if isinstance(goal, dict):
            self.goal(goal, [*loc, "goal"])
        for key in ("people", "objects"):
            if key not in frame:
                frame[key] = []
                self.warn([*loc, key], "missing; read as []")
        objects = frame.get("objects")
        if isinstance(objects, list):
            for j, obj in enumerate(objects):
                if isinstance(obj, dict):
                    self.object(obj, [*loc, "objects", j])

    def robot(self, robot: dict[str, Any], loc: list[str | int], frame: dict[str, Any]) -> None:
        if "shape" not in robot and _is_number(robot.get("radius")):
            r = robot["radius"]
            robot["shape"] = {"type": "circle", "width": 2 * r, "length": 2 * r}
            self.warn([*loc, "radius"], "old robot radius read as a circle of diameter 2*radius")
        shape = robot.get("shape")
        if isinstance(shape, dict):
            self.shape(shape, [*loc, "shape"])
        for key in ("speed_x", "speed_y", "speed_a"):
            if key not in robot:
                robot[key] = 0.0
                self.warn([*loc, key], "missing; read as 0 (the metric recomputes speeds from poses)")
        if "goal" not in frame and "goal_x" in robot:
            frame["goal"] = {
                "type": "go-to",
                "human": None,
                "x": robot.pop("goal_x"),
                "y": robot.pop("goal_y", None),
                "angle": robot.pop("goal_angle", None),
                "pos_threshold": robot.pop("goal_pos_th", None),
                "angle_threshold": robot.pop("goal_angle_th", None),
            }
            frame["goal"] = {k: v for k, v in frame["goal"].items() if v is not None or k == "human"}
            self.warn([*loc, "goal_x"], "old goal inside the robot object read as a go-to goal")

    def goal(self, goal: dict[str, Any], loc: list[str | int]) -> None:
        if "human" not in goal:
            goal["human"] = None
            self.warn([*loc, "human"], "missing; read as null")
        elif goal["human"] == []:
            goal["human"] = None
            self.warn([*loc, "human"], "[] read as null")
        for name, alias in (("pos_threshold", "pos_th"), ("angle_threshold", "angle_th")):
            if goal.get(name) is None:
                if _is_number(goal.get(alias)):
                    goal[name] = goal[alias]
                    self.warn([*loc, name], f"missing; taken from the alias {alias!r}")
                else:
                    self.error([*loc, name], f"required field missing (no {name} and no {alias})")

    def object(self, obj: dict[str, Any], loc: list[str | int]) -> None:
        size = obj.get("size")
        if "shape" not in obj and isinstance(size, list) and len(size) == 2:
            w, ln = size
            obj["shape"] = {"type": "circle" if w == ln else "rectangle", "width": w, "length": ln}
            self.warn([*loc, "size"], "old size [w, l] read as a shape")
        shape = obj.get("shape")
        if isinstance(shape, dict):
            self.shape(shape, [*loc, "shape"])

    def shape(self, shape: dict[str, Any], loc: list[str | int]) -> None:
        kind = shape.get("type")
        if isinstance(kind, str) and kind != kind.lower() and kind.lower() in ("circle", "rectangle", "polygon"):
            shape["type"] = kind.lower()
            self.warn([*loc, "type"], f"{kind!r} read as {kind.lower()!r}")
        if "length" not in shape and "height" in shape:
            shape["length"] = shape.pop("height")
            self.warn([*loc, "height"], "read as 'length' (older name)")


def _copy_json(v: Any) -> Any:
    """Copy of a decoded JSON value (dicts and lists only): several times faster than copy.deepcopy."""
    if isinstance(v, dict):
        return {k: _copy_json(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_copy_json(x) for x in v]
    return v


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _sanity(traj: Trajectory) -> list[Issue]:
    """Warnings about data that is valid but suspicious for scoring."""
    out: list[Issue] = []
    seq = traj.sequence
    if len(seq) == 0:
        out.append(Issue("error", "sequence", "empty: an episode needs at least 2 frames"))
    elif len(seq) == 1:
        out.append(Issue("warning", "sequence", "only 1 frame: the metric needs at least 2"))
    prev_t = -math.inf
    for i, frame in enumerate(seq):
        t = frame.timestamp
        if t <= prev_t:
            out.append(Issue("warning", f"sequence[{i}].timestamp", f"not increasing ({t!r} after {prev_t!r})"))
        elif i > 0 and t - prev_t >= 0.5:
            out.append(Issue("warning", f"sequence[{i}].timestamp", f"gap of {t - prev_t:.3f} s (>= 0.5 s)"))
        prev_t = max(prev_t, t)
        seen: set[Any] = set()
        for j, person in enumerate(frame.people):
            if person.id in seen:
                out.append(Issue("warning", f"sequence[{i}].people[{j}].id", f"duplicate person id {person.id!r}"))
            seen.add(person.id)
        if frame.goal.angle_threshold is not None and frame.goal.angle_threshold <= 0:
            out.append(Issue("warning", f"sequence[{i}].goal.angle_threshold",
                             f"{frame.goal.angle_threshold!r} makes success impossible (strict < test)"))
        if frame.goal.pos_threshold is not None and frame.goal.pos_threshold <= 0:
            out.append(Issue("warning", f"sequence[{i}].goal.pos_threshold",
                             f"{frame.goal.pos_threshold!r}: only the undocumented +0.1 m offset lets it succeed"))
        shapes = [("robot.shape", frame.robot.shape)] + [
            (f"objects[{j}].shape", o.shape) for j, o in enumerate(frame.objects)
        ]
        for where, shape in shapes:
            if shape.type == "polygon":
                out.append(Issue("warning", f"sequence[{i}].{where}.type", "polygon shapes cannot be scored"))
    return out


def parse_trajectory(raw: Any, *, copy_input: bool = True) -> tuple[Trajectory | None, list[Issue]]:
    """Validate a decoded JSON value. Returns the model (None if invalid) and every issue found.

    Variant fixes edit the decoded dict; `copy_input=False` lets callers that own it (a freshly parsed
    file) skip the copy, which is a large share of the cost on big files."""
    if not isinstance(raw, dict):
        return None, [Issue("error", "(root)", f"expected a JSON object, got {type(raw).__name__}")]
    if copy_input:
        try:
            raw = _copy_json(raw)
        except RecursionError:
            return None, [Issue("error", "(root)", "nested too deeply")]
    fixer = _Fixer()
    try:
        fixer.root(raw)
        with paused_gc():
            traj = Trajectory.model_validate(raw)
    except ValidationError as exc:
        return None, fixer.issues + from_validation_error(exc)
    except RecursionError:
        return None, [*fixer.issues, Issue("error", "(root)", "nested too deeply")]
    issues = fixer.issues + _sanity(traj)
    if any(i.severity == "error" for i in issues):
        return None, issues
    return traj, issues


def summarise(issues: list[Issue]) -> list[Issue]:
    """Errors one by one (they need exact places); warnings folded across frames."""
    errors = [i for i in issues if i.severity == "error"]
    warnings = aggregate(i for i in issues if i.severity == "warning")
    return errors + warnings


def read_trajectory(
    source: PathLike | dict[str, Any], *, on_warning: Callable[[Issue], None] | None = None
) -> Trajectory:
    """Read a trajectory file (or decoded dict) tolerantly; raise `TrajectoryError` naming every problem."""
    name = "<dict>" if isinstance(source, dict) else os.fspath(source)
    raw = source if isinstance(source, dict) else load_json(source)
    return _checked(raw, name, isinstance(source, dict), on_warning)


def trajectory_from_bytes(
    data: bytes, name: str = "<input>", *, on_warning: Callable[[Issue], None] | None = None
) -> Trajectory:
    """`read_trajectory` of a file's bytes (e.g. a bus payload); `name` prefixes every error message."""
    return _checked(parse_json_bytes(data, name), name, False, on_warning)


def _checked(raw: Any, name: str, copy_input: bool, on_warning: Callable[[Issue], None] | None) -> Trajectory:
    traj, issues = parse_trajectory(raw, copy_input=copy_input)
    if traj is None:
        errors = [i for i in issues if i.severity == "error"]
        shown = "; ".join(i.format() for i in errors[:5])
        more = f"; and {len(errors) - 5} more" if len(errors) > 5 else ""
        raise TrajectoryError(f"{name}: {shown}{more}")
    if on_warning is not None:
        for issue in summarise(issues):
            on_warning(issue)
    return traj


def write_trajectory(traj: Trajectory, path: PathLike, *, indent: int | None = None) -> None:
    """Write the canonical form atomically (temp file + rename), so readers never see half a file."""
    target = Path(path)
    tmp = target.with_name(target.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(traj.to_json_dict(), fh, indent=indent, allow_nan=False)
    os.replace(tmp, target)
