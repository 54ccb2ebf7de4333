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

from socnav_stream.scene.describe import Scene, Thing, describe, static_objects

CELL_SIZE = 0.1
PADDING = 2.0
MAX_CELLS = 4_000_000


def _extent(scene: Scene, padding: float) -> tuple[float, float, float, float]:
    xmin, ymin, xmax, ymax = scene.bounds(margin=0.0)
    return xmin - padding, ymin - padding, xmax + padding, ymax + padding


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
    """The §A.2 `grid` dict of a trajectory dict (or of its `Scene`), by the rules in the module docstring."""
    scene = trajectory if isinstance(trajectory, Scene) else describe(trajectory)
    xmin, ymin, xmax, ymax = _extent(scene, padding)
    cell = cell_size
    while True:
        width = max(1, math.ceil((xmax - xmin) / cell - 1e-9))
        height = max(1, math.ceil((ymax - ymin) / cell - 1e-9))
        if width * height <= max_cells:
            break
        cell *= 2
    occ = np.zeros((height, width), dtype=np.int8)  # row 0 = lowest y here; flipped on output
    for w in scene.walls:
        _mark_segment(occ, *w, xmin, ymin, cell)
    for o in static_objects(scene):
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
