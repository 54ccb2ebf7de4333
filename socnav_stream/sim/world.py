"""Static world of a scenario: a rectangular room with wall segments, an optional partition with a door,
entrances in the outer walls, and furniture (discs and rotated rectangles).

The room is axis-aligned and centred on the origin. `World` packs walls and furniture into arrays once so
that people (social forces), robot collisions and the robot's planner share one set of distance queries.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from socnav_stream.sim._geometry import Shapes, circle_distance

Segment = tuple[float, float, float, float]
FURNITURE_TYPES = ("table", "chair", "plant", "shelf")
_SQRT2 = math.sqrt(2.0)


@dataclass(frozen=True)
class SimGoal:
    """A go-to goal pose with its success tolerances (angle_threshold >= pi: orientation does not matter)."""

    x: float
    y: float
    angle: float
    pos_threshold: float = 0.3
    angle_threshold: float = math.pi

    def to_json(self) -> dict[str, Any]:
        return {"type": "go-to", "human": None, "x": round(self.x, 4), "y": round(self.y, 4),
                "angle": round(self.angle, 4), "pos_threshold": self.pos_threshold,
                "angle_threshold": self.angle_threshold}


@dataclass(frozen=True)
class Door:
    """A gap in a wall: its centre, width and the wall's unit normal (into the room, or towards side 1)."""

    x: float
    y: float
    width: float
    nx: float
    ny: float

    def approach(self, depth: float, sign: float = 1.0) -> tuple[float, float]:
        """A point `depth` metres from the gap along the normal (sign -1: the other side)."""
        return self.x + sign * depth * self.nx, self.y + sign * depth * self.ny


@dataclass(frozen=True)
class Partition:
    """An interior wall across the room at x = offset (axis 0) or y = offset (axis 1), with one door."""

    axis: int
    offset: float
    door: Door


@dataclass(frozen=True)
class Room:
    """A width × height room centred on the origin; `walls` are the SocNav wall segments (gaps are doors)."""

    width: float
    height: float
    walls: tuple[Segment, ...]
    partition: Partition | None = None
    entrances: tuple[Door, ...] = ()

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return -self.width / 2, -self.height / 2, self.width / 2, self.height / 2

    def side(self, x: float, y: float) -> int:
        """Which side of the partition a point is on (always 0 without a partition)."""
        if self.partition is None:
            return 0
        return int((x if self.partition.axis == 0 else y) >= self.partition.offset)

    def walls_json(self) -> list[list[float]]:
        return [[round(v, 4) for v in w] for w in self.walls]

    @classmethod
    def random(cls, rng: np.random.Generator) -> Room:
        """A 6–14 m room; half of the larger ones get a partition with a door; 1–2 entrances outside."""
        w, h = (round(float(v), 1) for v in rng.uniform(6.0, 14.0, size=2))
        hw, hh = w / 2, h / 2
        partition = None
        if max(w, h) >= 7.0 and rng.random() < 0.5:
            axis = 0 if w >= h else 1
            span, across = (w, h) if axis == 0 else (h, w)
            offset = round(float(rng.uniform(0.35, 0.65) * span - span / 2), 2)
            dw = round(float(rng.uniform(1.3, 1.8)), 2)
            lim = across / 2 - 0.4 - dw / 2
            dc = round(float(rng.uniform(-lim, lim)), 2)
            door = Door(offset, dc, dw, 1.0, 0.0) if axis == 0 else Door(dc, offset, dw, 0.0, 1.0)
            partition = Partition(axis, offset, door)
        # sides: 0 bottom (y=-hh), 1 right (x=hw), 2 top (y=hh), 3 left (x=-hw); run along x for 0/2
        n_ent = int(rng.integers(1, 3))
        sides = sorted(int(s) for s in rng.choice(4, size=n_ent, replace=False))
        gaps: dict[int, tuple[float, float]] = {}
        entrances = []
        for s in sides:
            length = w if s in (0, 2) else h
            ew = round(float(rng.uniform(0.9, 1.4)), 2)
            junction = None
            if partition is not None and (partition.axis == 0) == (s in (0, 2)):
                junction = partition.offset
            for _ in range(20):
                c = float(rng.uniform(-length / 2 + 0.6 + ew / 2, length / 2 - 0.6 - ew / 2))
                if junction is None or abs(c - junction) > ew / 2 + 0.8:
                    break
            else:
                continue
            c = round(c, 2)
            gaps[s] = (c - ew / 2, c + ew / 2)
            pos = {0: (c, -hh, 0.0, 1.0), 1: (hw, c, -1.0, 0.0), 2: (c, hh, 0.0, -1.0), 3: (-hw, c, 1.0, 0.0)}[s]
            entrances.append(Door(pos[0], pos[1], ew, pos[2], pos[3]))
        corners = [(-hw, -hh), (hw, -hh), (hw, hh), (-hw, hh)]
        walls: list[Segment] = []
        for s in range(4):
            (x1, y1), (x2, y2) = corners[s], corners[(s + 1) % 4]
            if s not in gaps:
                walls.append((x1, y1, x2, y2))
                continue
            lo, hi = gaps[s]
            if s == 0:
                walls += [(x1, y1, lo, y1), (hi, y1, x2, y2)]
            elif s == 1:
                walls += [(x1, y1, x1, lo), (x1, hi, x2, y2)]
            elif s == 2:
                walls += [(x1, y1, hi, y1), (lo, y1, x2, y2)]
            else:
                walls += [(x1, y1, x1, hi), (x1, lo, x2, y2)]
        if partition is not None:
            d, o = partition.door, partition.offset
            if partition.axis == 0:
                walls += [(o, -hh, o, d.y - d.width / 2), (o, d.y + d.width / 2, o, hh)]
            else:
                walls += [(-hw, o, d.x - d.width / 2, o), (d.x + d.width / 2, o, hw, o)]
        return cls(w, h, tuple(tuple(round(v, 4) for v in seg) for seg in walls), partition, tuple(entrances))


@dataclass(frozen=True)
class Furniture:
    """One piece of furniture. `length` runs along its heading; a circle's `length` is its diameter."""

    id: int
    type: str
    x: float
    y: float
    angle: float
    shape: str  # "circle" | "rectangle"
    width: float
    length: float

    @property
    def radius(self) -> float:
        """Bounding-circle radius, used to keep pieces apart when placing them."""
        return self.length / 2 if self.shape == "circle" else math.hypot(self.length, self.width) / 2

    def to_json(self) -> dict[str, Any]:
        return {"id": self.id, "type": self.type, "x": round(self.x, 4), "y": round(self.y, 4),
                "angle": round(self.angle, 4),
                "shape": {"type": self.shape, "width": round(self.width, 4), "length": round(self.length, 4)}}


def _furniture_piece(rng: np.random.Generator, kind: str) -> tuple[str, float, float]:
    """(shape, length, width) for one piece of the given kind."""
    if kind == "table":
        if rng.random() < 0.3:
            d = float(rng.uniform(0.7, 1.2))
            return "circle", d, d
        return "rectangle", float(rng.uniform(0.9, 1.8)), float(rng.uniform(0.6, 1.0))
    if kind == "chair":
        if rng.random() < 0.3:
            return "circle", 0.5, 0.5
        s = float(rng.uniform(0.45, 0.55))
        return "rectangle", s, s
    if kind == "plant":
        d = float(rng.uniform(0.3, 0.7))
        return "circle", d, d
    return "rectangle", float(rng.uniform(0.8, 2.0)), float(rng.uniform(0.3, 0.5))


def random_furniture(rng: np.random.Generator, room: Room, n: int | None = None) -> list[Furniture]:
    """0–6 non-overlapping pieces with at least 1 m of passage between pieces, walls and doors.

    Shelves stand against an outer wall; the rest stand free. Pieces that cannot be placed are dropped.
    """
    n = int(rng.integers(0, 7)) if n is None else n
    walls_only = World(room, [])
    doors = [*room.entrances, *([room.partition.door] if room.partition else [])]
    xmin, ymin, xmax, ymax = room.bounds
    placed: list[Furniture] = []
    for _ in range(n):
        kind = str(rng.choice(FURNITURE_TYPES, p=[0.3, 0.25, 0.2, 0.25]))
        shape, length, width = _furniture_piece(rng, kind)
        length, width = round(length, 2), round(width, 2)
        for _try in range(30):
            if kind == "shelf":
                s = int(rng.integers(4))
                along = float(rng.uniform(-0.5, 0.5)) * ((xmax - xmin if s in (0, 2) else ymax - ymin) - length - 0.4)
                inset = width / 2 + 0.02
                x, y, a = {0: (along, ymin + inset, 0.0), 1: (xmax - inset, along, math.pi / 2),
                           2: (along, ymax - inset, math.pi), 3: (xmin + inset, along, -math.pi / 2)}[s]
            else:
                x = float(rng.uniform(xmin + 1.0, xmax - 1.0))
                y = float(rng.uniform(ymin + 1.0, ymax - 1.0))
                a = float(rng.uniform(-math.pi, math.pi)) if shape == "rectangle" else 0.0
            piece = Furniture(len(placed) + 1, kind, round(x, 3), round(y, 3), round(a, 4), shape, width, length)
            r = piece.radius
            if kind != "shelf":
                if walls_only.clearance(np.array([[x, y]]))[0] < r + 1.0:
                    continue
            elif room.partition is not None and abs(
                (x if room.partition.axis == 0 else y) - room.partition.offset
            ) < r + 1.0:
                continue
            if any(math.hypot(x - d.x, y - d.y) < r + d.width / 2 + 1.0 for d in doors):
                continue
            if any(math.hypot(x - o.x, y - o.y) < r + o.radius + 1.0 for o in placed):
                continue
            placed.append(piece)
            break
    return placed


@dataclass
class World:
    """Room plus furniture, with packed arrays for distance queries and a grid planner for the robot."""

    room: Room
    furniture: list[Furniture]
    resolution: float = 0.15
    segs: np.ndarray = field(init=False, repr=False)
    circles: np.ndarray = field(init=False, repr=False)
    rects: np.ndarray = field(init=False, repr=False)
    shapes: Shapes = field(init=False, repr=False)
    _field: np.ndarray | None = field(init=False, repr=False, default=None)
    _xs: np.ndarray = field(init=False, repr=False)
    _ys: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.segs = np.asarray(self.room.walls, dtype=float).reshape(-1, 4)
        self.circles = np.array([[f.x, f.y, f.length / 2] for f in self.furniture if f.shape == "circle"],
                                dtype=float).reshape(-1, 3)
        self.rects = np.array([[f.x, f.y, f.angle, f.length, f.width] for f in self.furniture
                               if f.shape != "circle"], dtype=float).reshape(-1, 5)
        self.shapes = Shapes(self.segs, self.circles, self.rects)

    # -- distance queries -------------------------------------------------------------------------------
    def distances(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distances (N, M) and outward normals (N, M, 2) to every wall segment and furniture piece."""
        return self.shapes.distance_normal(p)

    def clearance(self, p: np.ndarray) -> np.ndarray:
        """(N,) distance from each point to the nearest wall or furniture surface (negative inside furniture)."""
        if not self.shapes.size:
            return np.full(len(p), np.inf)
        return self.shapes.distance(p).min(axis=1)

    def bounds_clearance(self, p: np.ndarray) -> np.ndarray:
        """(N,) distance to the room's outline, counting entrances as closed (negative outside)."""
        xmin, ymin, xmax, ymax = self.room.bounds
        return np.minimum(np.minimum(p[:, 0] - xmin, xmax - p[:, 0]), np.minimum(p[:, 1] - ymin, ymax - p[:, 1]))

    def free_clearance(self, p: np.ndarray) -> np.ndarray:
        """Clearance with entrances closed: what a robot that must stay in the room can use."""
        return np.minimum(self.clearance(p), self.bounds_clearance(p))

    def sample_free(self, rng: np.random.Generator, margin: float, avoid: Sequence[tuple[float, float, float]] = (),
                    side: int | None = None, tries: int = 300) -> tuple[float, float] | None:
        """A point with `margin` clearance, at least r from each (x, y, r) in `avoid`, optionally on one side."""
        xmin, ymin, xmax, ymax = self.room.bounds
        for _ in range(tries):
            x = float(rng.uniform(xmin + margin, xmax - margin))
            y = float(rng.uniform(ymin + margin, ymax - margin))
            if side is not None and self.room.side(x, y) != side:
                continue
            if any(math.hypot(x - ax, y - ay) < ar for ax, ay, ar in avoid):
                continue
            if self.free_clearance(np.array([[x, y]]))[0] >= margin:
                return x, y
        return None

    def route(self, a: tuple[float, float], b: tuple[float, float], depth: float = 0.7) -> list[tuple[float, float]]:
        """Waypoints from a to b for people: through the partition's door when b is on the other side."""
        part = self.room.partition
        sa, sb = self.room.side(*a), self.room.side(*b)
        if part is None or sa == sb:
            return [b]
        sign = -1.0 if sa == 0 else 1.0
        return [part.door.approach(depth, sign), part.door.approach(depth, -sign), b]

    def furniture_json(self) -> list[dict[str, Any]]:
        return [f.to_json() for f in self.furniture]

    # -- planning ---------------------------------------------------------------------------------------
    def _grid(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._field is None:
            xmin, ymin, xmax, ymax = self.room.bounds
            r = self.resolution
            xs = xmin + r / 2 + r * np.arange(int((xmax - xmin) / r))
            ys = ymin + r / 2 + r * np.arange(int((ymax - ymin) / r))
            gx, gy = np.meshgrid(xs, ys)
            pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
            self._field = self.free_clearance(pts).reshape(len(ys), len(xs))
            self._xs, self._ys = xs, ys
        return self._field, self._xs, self._ys

    def visible(self, a: np.ndarray, b: np.ndarray, inflation: float, circles: np.ndarray | None = None) -> bool:
        """Whether a disc of radius `inflation` can slide straight from a to b."""
        n = max(2, int(math.hypot(b[0] - a[0], b[1] - a[1]) / 0.05) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        pts = a[None, :] * (1 - t) + b[None, :] * t
        if np.any(self.free_clearance(pts) < inflation):
            return False
        if circles is not None and len(circles):
            return bool(np.all(circle_distance(pts, circles) >= inflation))
        return True

    def plan(self, start: tuple[float, float], goal: tuple[float, float], inflation: float,
             circles: np.ndarray | None = None, fallback: bool = True) -> np.ndarray | None:
        """Shortest collision-free polyline (K, 2) for a disc of radius `inflation`, start and goal included.

        A* on a grid of cell centres, then string-pulled by line-of-sight. `circles` (x, y, r) are extra
        discs to keep out of (e.g. standing people). With no path: the straight segment, or None when
        `fallback` is False (so a caller can retry with fewer constraints).
        """
        fld, xs, ys = self._grid()
        free = fld >= inflation
        if circles is not None and len(circles):
            gx, gy = np.meshgrid(xs, ys)
            for cx, cy, cr in circles:
                free &= np.hypot(gx - cx, gy - cy) >= cr + inflation
        s, g = np.asarray(start, dtype=float), np.asarray(goal, dtype=float)
        si, gi = self._snap(free, xs, ys, s), self._snap(free, xs, ys, g)
        cells = None if si is None or gi is None else _astar(free, si, gi)
        if cells is None:
            return np.stack([s, g]) if fallback else None
        nx = len(xs)
        pts = [s] + [np.array([xs[c % nx], ys[c // nx]]) for c in cells[1:-1]] + [g]
        return self._pull(pts, inflation - 0.03, circles)

    def _snap(self, free: np.ndarray, xs: np.ndarray, ys: np.ndarray, p: np.ndarray) -> int | None:
        """Flat index of the free cell nearest p (within 1 m), or None."""
        r = self.resolution
        ix = int(np.clip((p[0] - xs[0]) / r + 0.5, 0, len(xs) - 1))
        iy = int(np.clip((p[1] - ys[0]) / r + 0.5, 0, len(ys) - 1))
        if free[iy, ix]:
            return iy * len(xs) + ix
        k = int(1.0 / r) + 1
        y0, x0 = max(0, iy - k), max(0, ix - k)
        win = free[y0:iy + k + 1, x0:ix + k + 1]
        if not win.any():
            return None
        wy, wx = np.nonzero(win)
        j = int(np.argmin((wy + y0 - iy) ** 2 + (wx + x0 - ix) ** 2))
        return int((wy[j] + y0) * len(xs) + wx[j] + x0)

    def _pull(self, pts: list[np.ndarray], inflation: float, circles: np.ndarray | None) -> np.ndarray:
        """Greedy line-of-sight shortcutting of a grid path."""
        out = [pts[0]]
        i = 0
        while i < len(pts) - 1:
            j = i + 1
            while j + 1 < len(pts) and self.visible(pts[i], pts[j + 1], inflation, circles):
                j += 1
            out.append(pts[j])
            i = j
        return np.stack(out)


def _astar(free: np.ndarray, start: int, goal: int) -> list[int] | None:
    """8-connected A* over a boolean grid (no corner cutting); flat cell indices from start to goal."""
    ny, nx = free.shape
    flat = free.ravel().tolist()
    n = ny * nx
    cost = [math.inf] * n
    parent = [-1] * n
    closed = bytearray(n)
    gx, gy = goal % nx, goal // nx
    moves = ((1, 0, 1.0), (-1, 0, 1.0), (0, 1, 1.0), (0, -1, 1.0),
             (1, 1, _SQRT2), (1, -1, _SQRT2), (-1, 1, _SQRT2), (-1, -1, _SQRT2))

    def h(x: int, y: int) -> float:
        dx, dy = abs(x - gx), abs(y - gy)
        return dx + dy + (_SQRT2 - 2.0) * min(dx, dy)

    cost[start] = 0.0
    heap = [(h(start % nx, start // nx), 0.0, start)]
    while heap:
        _, c, u = heapq.heappop(heap)
        if closed[u]:
            continue
        if u == goal:
            path = [u]
            while path[-1] != start:
                path.append(parent[path[-1]])
            return path[::-1]
        closed[u] = 1
        ux, uy = u % nx, u // nx
        for dx, dy, w in moves:
            vx, vy = ux + dx, uy + dy
            if vx < 0 or vy < 0 or vx >= nx or vy >= ny:
                continue
            v = vy * nx + vx
            if closed[v] or not flat[v]:
                continue
            if dx and dy and not (flat[uy * nx + vx] and flat[vy * nx + ux]):
                continue
            nc = c + w
            if nc < cost[v]:
                cost[v] = nc
                parent[v] = u
                heapq.heappush(heap, (nc + h(vx, vy), nc, v))
    return None
