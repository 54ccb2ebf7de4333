"""The O(1)-per-pair 64-gon distances of `features.geometry` against a brute force over all 64 edges.

The reference measures walls and objects against shapely's 64-gon of the robot disc (vertices at k·π/32).
Here the polygon is built independently from its definition and every distance is the minimum over all
64 edges (0 when the shapes touch or overlap), on random and degenerate cases: zero-length walls, walls
through the centre, axis-parallel walls, robots on either side.
"""

from __future__ import annotations

import numpy as np
import pytest

from socnav_stream.features import geometry as geo

ANGLES = np.arange(64) * np.pi / 32


def point_segment(px, py, ax, ay, bx, by) -> float:
    ex, ey = bx - ax, by - ay
    ee = ex * ex + ey * ey
    u = 0.0 if ee == 0 else min(1.0, max(0.0, ((px - ax) * ex + (py - ay) * ey) / ee))
    return float(np.hypot(px - (ax + u * ex), py - (ay + u * ey)))


def crosses(a, b, c, d) -> bool:
    """Whether segments ab and cd intersect (touching included)."""
    def orient(p, q, r):
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])
    o1, o2, o3, o4 = orient(a, b, c), orient(a, b, d), orient(c, d, a), orient(c, d, b)
    if ((o1 > 0) != (o2 > 0) and o1 != 0 and o2 != 0) and ((o3 > 0) != (o4 > 0) and o3 != 0 and o4 != 0):
        return True
    return any(o == 0 and point_segment(*p, *s, *e) == 0.0
               for o, p, s, e in ((o1, c, a, b), (o2, d, a, b), (o3, a, c, d), (o4, b, c, d)))


def inside(px, py, vx, vy) -> bool:
    """Point in (or on) the convex counter-clockwise polygon."""
    n = len(vx)
    return all((vx[(k + 1) % n] - vx[k]) * (py - vy[k]) - (vy[(k + 1) % n] - vy[k]) * (px - vx[k]) >= 0
               for k in range(n))


def brute_wall(wall, cx, cy, r) -> float:
    x1, y1, x2, y2 = wall
    vx, vy = cx + r * np.cos(ANGLES), cy + r * np.sin(ANGLES)
    if inside(x1, y1, vx, vy) or inside(x2, y2, vx, vy):
        return 0.0
    edges = [((vx[k], vy[k]), (vx[(k + 1) % 64], vy[(k + 1) % 64])) for k in range(64)]
    if any(crosses((x1, y1), (x2, y2), a, b) for a, b in edges):
        return 0.0
    return min(min(point_segment(x1, y1, *a, *b), point_segment(x2, y2, *a, *b),
                   point_segment(*a, x1, y1, x2, y2), point_segment(*b, x1, y1, x2, y2)) for a, b in edges)


def cases(seed: int, n: int):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        walls = np.round(rng.uniform(-3, 3, (int(rng.integers(1, 4)), 4)), int(rng.integers(0, 3)))
        kind = rng.integers(0, 4)
        if kind == 0:
            walls[0, 2:] = walls[0, :2]  # zero length
        elif kind == 1:
            walls[:, 3] = walls[:, 1]  # horizontal
        elif kind == 2:
            walls[:, 2] = walls[:, 0]  # vertical
        cx = np.round(rng.uniform(-3, 3, 6), 2)
        cy = np.round(rng.uniform(-3, 3, 6), 2)
        if kind == 3:
            cy[:3] = walls[0, 1]  # centres on the wall's line
        r = np.round(rng.uniform(0.05, 1.5, 6), 2)  # (a zero-length robot is degenerate: not specified)
        yield walls, cx, cy, r


@pytest.mark.parametrize("seed", range(4))
def test_walls_polygon_distance_equals_the_brute_force(seed):
    for walls, cx, cy, r in cases(seed, 40):
        with np.errstate(all="ignore"):
            got = geo.walls_polygon_distance(walls, cx, cy, r)
        assert got.shape == (len(cx), len(walls))
        for t in range(len(cx)):
            for w in range(len(walls)):
                want = brute_wall(walls[w], cx[t], cy[t], r[t])
                assert got[t, w] == pytest.approx(want, abs=1e-9), (walls[w].tolist(), cx[t], cy[t], r[t])


def test_walls_on_both_sides_of_the_robot():
    # the same wall, robot above and below it: the nearest vertex of each side is the one at -π/2 / +π/2
    walls = np.array([[-1.0, 0.0, 1.0, 0.0]])
    got = geo.walls_polygon_distance(walls, np.array([0.0, 0.0, 3.0]), np.array([1.0, -1.0, 0.5]),
                                     np.array([0.5, 0.5, 0.5]))
    assert got[0, 0] == pytest.approx(0.5) and got[1, 0] == pytest.approx(0.5)
    assert got[2, 0] == pytest.approx(brute_wall(walls[0], 3.0, 0.5, 0.5), abs=1e-12)  # beyond the end
