"""The occupancy grid of a trajectory (SN26_SPEC §A.2), rasterised from its walls and static objects.

Documented rules (archived files get exactly this):
* cells of `CELL_SIZE` = 0.1 m, axis-aligned (`angle_orig` 0), the origin (`x_orig`, `y_orig`) at the lower
  left corner; the grid spans every position in the file (robot footprints, people, objects, goals, wall
  end points) plus `PADDING` = 2 m on every side — the convention of the SiT converter;
* a grid larger than `MAX_CELLS` cells doubles its cell size until it fits (a very long episode still gets
  a grid of bounded size);
* values: 1 (occupied) for every cell a wall segment passes through or whose centre lies inside the
  footprint of a static object (one whose pose never moves, `describe.static_objects`), and for the cell
  holding such an object's centre; 0 (free) elsewhere. −1 (unknown) is not written: the archive holds no
  sensor map;
* `data[row][col]`, row 0 at the top (largest y), as the dataset viewer reads it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from socnav_stream.scene.describe import (
    Footprint,
    Scene,
    Thing,
    Wall,
    _num,
    _robot_shape,
    _walls,
    _wrap,
    footprint,
    static_objects,
)

CELL_SIZE = 0.1
PADDING = 2.0
MAX_CELLS = 4_000_000


def _extent(scene: Scene, padding: float) -> tuple[float, float, float, float]:
    xmin, ymin, xmax, ymax = scene.bounds(margin=0.0)
    return xmin - padding, ymin - padding, xmax + padding, ymax + padding


def _outline(trajectory: Mapping[str, Any], tolerance: float = 0.05) -> tuple[tuple[float, float, float, float],
                                                                             tuple[Wall, ...], list[Thing]]:
    """What the grid needs of a trajectory dict, read as `describe` reads it but without the per-frame scene
    (distances, speeds, frame objects): `Scene.bounds(margin=0)`, the walls and `static_objects(scene)`."""
    walls = _walls(trajectory.get("walls"))
    xs: list[float] = []
    ys: list[float] = []
    for x1, y1, x2, y2 in walls:
        xs += [x1, x2]
        ys += [y1, y2]
    radius = 0.25  # describe's default robot footprint: a circle of 0.5 m
    first: dict[Any, Thing] = {}
    moving: set[Any] = set()
    fps: dict[tuple[Any, float, float], Footprint] = {}

    def num(v: Any) -> float:  # _num, with the common case (a finite float) first
        return v if type(v) is float and v - v == 0.0 else _num(v)

    for f in trajectory.get("sequence") or ():
        if not isinstance(f, Mapping) or not isinstance(f.get("robot"), Mapping):
            continue
        r = f["robot"]
        x, y = num(r.get("x")), num(r.get("y"))
        if "shape" in r or "radius" in r:
            sh = r.get("shape")
            if "radius" not in r and type(sh) is dict and len(sh) == 3 and type(sh.get("width")) is float \
                    and type(sh.get("length")) is float and type(sh.get("type")) is str:
                sk = (sh["type"], sh["width"], sh["length"])  # the aggregator's own shapes: cached
                fp = fps.get(sk)
                if fp is None:
                    fp = fps[sk] = footprint(sh)
                radius = fp.radius
            else:
                radius = _robot_shape(r).radius
        g = f.get("goal")
        if isinstance(g, Mapping):  # as `_goal`: a missing coordinate is the robot's
            gx, gy = _num(g.get("x"), x), _num(g.get("y"), y)
        else:
            gx, gy = x, y
        xs += [x - radius, x + radius, gx]
        ys += [y - radius, y + radius, gy]
        for p in f.get("people") or ():
            if isinstance(p, Mapping):
                xs.append(num(p.get("x")))
                ys.append(num(p.get("y")))
        for i, o in enumerate(f.get("objects") or ()):
            if not isinstance(o, Mapping):
                continue
            raw = o.get("shape", o.get("size"))
            fp = None
            if type(raw) is dict and len(raw) == 3 and type(raw.get("width")) is float \
                    and type(raw.get("length")) is float and type(raw.get("type")) is str:
                sk = (raw["type"], raw["width"], raw["length"])  # the aggregator's own shapes: cached
                fp = fps.get(sk)
                if fp is None:
                    fp = fps[sk] = footprint(raw)
            else:
                fp = footprint(raw)
            ox, oy, oa = num(o.get("x")), num(o.get("y")), num(o.get("angle"))
            ext = max(fp.length, fp.width) / 2
            xs += [ox - ext, ox + ext]
            ys += [oy - ext, oy + ext]
            key = (o.get("id", i), str(o.get("type", "object")))
            ref = first.get(key)
            if ref is None:
                first[key] = Thing(key[0], key[1], ox, oy, oa, fp)
            elif key not in moving and (abs(ox - ref.x) > tolerance or abs(oy - ref.y) > tolerance
                                        or abs(_wrap(oa - ref.angle)) > tolerance):
                moving.add(key)
    bounds = (min(xs), min(ys), max(xs), max(ys)) if xs else (-1.0, -1.0, 1.0, 1.0)
    return bounds, walls, [o for key, o in first.items() if key not in moving]


def _mark_segment(occ: np.ndarray, x1: float, y1: float, x2: float, y2: float, x0: float, y0: float,
                  cell: float) -> None:
    n = max(2, math.ceil(math.hypot(x2 - x1, y2 - y1) / (cell / 4)) + 1)
    xs = np.linspace(x1, x2, n)
    ys = np.linspace(y1, y2, n)
    cols = np.floor((xs - x0) / cell).astype(int)
    rows = np.floor((ys - y0) / cell).astype(int)
    ok = (cols >= 0) & (cols < occ.shape[1]) & (rows >= 0) & (rows < occ.shape[0])
    occ[rows[ok], cols[ok]] = 1


def _mark_object(occ: np.ndarray, o: Thing, x0: float, y0: float, cell: float) -> None:
    ext = max(o.shape.length, o.shape.width) / 2 + cell
    if o.shape.kind == "polygon" and o.shape.points:
        ext = max(math.hypot(px, py) for px, py in o.shape.points) + cell
    c0, c1 = math.floor((o.x - ext - x0) / cell), math.ceil((o.x + ext - x0) / cell)
    r0, r1 = math.floor((o.y - ext - y0) / cell), math.ceil((o.y + ext - y0) / cell)
    c0, r0 = max(c0, 0), max(r0, 0)
    c1, r1 = min(c1, occ.shape[1]), min(r1, occ.shape[0])
    if c0 >= c1 or r0 >= r1:
        return
    cx = x0 + (np.arange(c0, c1) + 0.5) * cell
    cy = y0 + (np.arange(r0, r1) + 0.5) * cell
    gx, gy = np.meshgrid(cx - o.x, cy - o.y)
    c, s = math.cos(o.angle), math.sin(o.angle)
    lx, ly = c * gx + s * gy, -s * gx + c * gy  # cell centres in the object's frame
    if o.shape.kind == "circle":
        inside = lx * lx + ly * ly <= (o.shape.length / 2) ** 2
    elif o.shape.kind == "polygon" and len(o.shape.points) >= 3:
        inside = np.zeros(lx.shape, dtype=bool)
        pts = o.shape.points
        for i in range(len(pts)):
            (ax, ay), (bx, by) = pts[i], pts[(i + 1) % len(pts)]
            if ay == by:
                continue
            crosses = (ay > ly) != (by > ly)
            inside ^= crosses & (lx < (bx - ax) * (ly - ay) / (by - ay) + ax)
    else:
        inside = (np.abs(lx) <= o.shape.length / 2) & (np.abs(ly) <= o.shape.width / 2)
    occ[r0:r1, c0:c1][inside] = 1
    rc, cc = int((o.y - y0) // cell), int((o.x - x0) // cell)
    if 0 <= rc < occ.shape[0] and 0 <= cc < occ.shape[1]:
        occ[rc, cc] = 1


def occupancy_grid(trajectory: Mapping[str, Any] | Scene, *, cell_size: float = CELL_SIZE,
                   padding: float = PADDING, max_cells: int = MAX_CELLS) -> dict[str, Any]:
    """The §A.2 `grid` dict of a trajectory dict (or of its `Scene`), by the rules in the module docstring.
    A dict is read without building its scene description (the same cells, a fraction of the cost)."""
    if isinstance(trajectory, Scene):
        walls, fixed = trajectory.walls, static_objects(trajectory)
        xmin, ymin, xmax, ymax = _extent(trajectory, padding)
    else:
        (xmin, ymin, xmax, ymax), walls, fixed = _outline(trajectory)
        xmin, ymin, xmax, ymax = xmin - padding, ymin - padding, xmax + padding, ymax + padding
    cell = cell_size
    while True:
        width = max(1, math.ceil((xmax - xmin) / cell - 1e-9))
        height = max(1, math.ceil((ymax - ymin) / cell - 1e-9))
        if width * height <= max_cells:
            break
        cell *= 2
    occ = np.zeros((height, width), dtype=np.int8)  # row 0 = lowest y here; flipped on output
    for w in walls:
        _mark_segment(occ, *w, xmin, ymin, cell)
    for o in fixed:
        _mark_object(occ, o, xmin, ymin, cell)
    return {"width": width, "height": height, "cell_size": cell, "x_orig": round(xmin, 6),
            "y_orig": round(ymin, 6), "angle_orig": 0.0, "data": occ[::-1].tolist()}


def with_grid(trajectory: dict[str, Any]) -> dict[str, Any]:
    """`trajectory` with a `grid` added when it has none (or an empty `{}`); the dict is changed in place."""
    if not trajectory.get("grid"):
        trajectory["grid"] = occupancy_grid(trajectory)
    return trajectory


def cell_of(grid: Mapping[str, Any], x: float, y: float) -> tuple[int, int] | None:
    """(row, col) of world point (x, y) in a §A.2 grid (row 0 at the top), None outside it."""
    cell = float(grid["cell_size"])
    dx, dy = x - float(grid["x_orig"]), y - float(grid["y_orig"])
    a = -float(grid.get("angle_orig", 0.0))
    gx = (math.cos(a) * dx - math.sin(a) * dy) / cell
    gy = (math.sin(a) * dx + math.cos(a) * dy) / cell
    col, row_up = math.floor(gx), math.floor(gy)
    if not (0 <= col < int(grid["width"]) and 0 <= row_up < int(grid["height"])):
        return None
    return int(grid["height"]) - 1 - row_up, col
