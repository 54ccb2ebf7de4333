"""Vectorised 2-D distances between the robot and humans, objects and walls (SN26_SPEC §B.4).

The reference pipeline measured object and wall distances with shapely: the robot disc and circular
objects were `Point.buffer(r)` polygons, i.e. regular 64-gons whose vertices sit on the circle at angles
k·π/32 (GEOS builds them clockwise from angle 0). Their distances are up to ~0.12 % of r larger than the
exact disc distance, which is visible at the 1e-5 level after normalisation, so reference mode
reproduces the 64-gon here, without shapely, in O(1) edges per pair:

* a point's nearest polygon edge is the edge of the angular sector it lies in (mirror symmetry);
* a segment is nearest either at an endpoint or where the polygon's furthest-reaching vertex towards
  its line projects onto it, so it needs two vertices and two endpoint distances;
* two aligned regular 64-gons are as far apart as one centre from the other's 64-gon of summed radius.

Clean mode uses exact discs instead (`max(0, d - r)`).
"""

from __future__ import annotations

import numpy as np

QUAD_SEGS = 16
N_VERTS = 4 * QUAD_SEGS
_SECTOR = 2.0 * np.pi / N_VERTS
# GEOS createCircle: start at angle 0, step -2π/64 (clockwise). Vertex k of our CCW order sits at
# angle k·π/32 and is GEOS vertex (64 - k) % 64, so take its cos/sin exactly as GEOS computes them.
_GEOS_I = (N_VERTS - np.arange(N_VERTS)) % N_VERTS
_UX = np.cos(-1.0 * _GEOS_I * _SECTOR)
_UY = np.sin(-1.0 * _GEOS_I * _SECTOR)
_COS_HALF = np.cos(_SECTOR / 2.0)  # apothem / circumradius


def _point_segment(px, py, ax, ay, bx, by):
    """Distance from points p to segments ab (all broadcast), plus the closest point."""
    ex, ey = bx - ax, by - ay
    ee = ex * ex + ey * ey
    with np.errstate(invalid="ignore", divide="ignore"):
        u = ((px - ax) * ex + (py - ay) * ey) / ee
    u = np.where(ee > 0, np.clip(u, 0.0, 1.0), 0.0)
    qx, qy = ax + u * ex, ay + u * ey
    return np.hypot(px - qx, py - qy), qx, qy


def _cross(ax, ay, bx, by, px, py):
    """z of (b - a) × (p - a): > 0 when p is left of the directed line ab."""
    return (bx - ax) * (py - ay) - (by - ay) * (px - ax)


def _sector(dx, dy):
    """Index k of the polygon sector [k·π/32, (k+1)·π/32) that direction (dx, dy) lies in."""
    ang = np.mod(np.arctan2(dy, dx), 2.0 * np.pi)
    return np.floor(ang / _SECTOR).astype(np.int64) % N_VERTS


def _vertex(cx, cy, r, k):
    """Vertex k (counter-clockwise from angle 0) of the 64-gon of centre c and radius r."""
    k = k % N_VERTS
    return cx + r * _UX[k], cy + r * _UY[k]


def point_polygon_distance(px, py, cx, cy, r):
    """Distance from p to the filled 64-gon. By the polygon's mirror symmetry about the ray through
    each vertex, the nearest boundary point lies on the edge of the sector that contains p."""
    k = _sector(px - cx, py - cy)
    ax, ay = _vertex(cx, cy, r, k)
    bx, by = _vertex(cx, cy, r, k + 1)
    d = _point_segment(px, py, ax, ay, bx, by)[0]
    return np.where(_cross(ax, ay, bx, by, px, py) >= 0, 0.0, d)


def walls_polygon_distance(walls: np.ndarray, cx: np.ndarray, cy: np.ndarray, r: np.ndarray) -> np.ndarray:
    """(T, W) distances from static walls (W, 4: x1, y1, x2, y2) to the robot 64-gon at T poses (centres cx,
    cy, radii r), before the reference's 0.01 m rounding.

    If the polygon vertex that reaches furthest towards a wall's line projects inside the wall, the distance
    is the line distance minus that reach (0 when the line cuts the polygon there); otherwise the nearest
    point is at an endpoint. The two vertices closest to the normal direction are both tried, which covers
    lines parallel to an edge. Everything that depends only on the wall is computed once."""
    ax, ay, bx, by = (walls[:, i][None, :] for i in range(4))
    ex, ey = bx - ax, by - ay
    ee = ex * ex + ey * ey
    length = np.sqrt(ee)
    safe = np.where(length > 0, length, 1.0)
    safe_ee = np.where(ee > 0, ee, 1.0)
    cxe, cye, re = cx[:, None], cy[:, None], r[:, None]
    side = ((bx - ax) * (cye - ay) - (by - ay) * (cxe - ax)) / safe
    line = np.abs(side)
    uc = ((cxe - ax) * ex + (cye - ay) * ey) / safe_ee
    # per wall (1, W) and side of the wall: the two vertices closest to the normal towards the line, their
    # reach towards it and their step along the wall per unit radius; each (step, wall) pair then takes the
    # values of the side its centre is on (the other side's vertices can never be nearest)
    per_side = []
    for sign in (1.0, -1.0):
        nx, ny = sign * ey / safe, -sign * ex / safe  # unit normal from c towards the line on that side
        k0 = np.floor(np.mod(np.arctan2(ny, nx), 2.0 * np.pi) / _SECTOR).astype(np.int64)
        ks = (k0 % N_VERTS, (k0 + 1) % N_VERTS)
        reaches = [_UX[k] * nx + _UY[k] * ny for k in ks]  # per wall, unit radius
        alongs = [(_UX[k] * ex + _UY[k] * ey) / safe_ee for k in ks]
        per_side.append((reaches, alongs, reaches[0] >= reaches[1]))
    (reach_l, along_l, first_l), (reach_r, along_r, first_r) = per_side
    left = side > 0
    first_top = np.where(left, first_l, first_r)  # the furthest-reaching vertex is vertex 0 of the two
    has_length = length > 0
    best = np.full(line.shape, np.inf)
    exact = np.zeros(line.shape, dtype=bool)  # the furthest-reaching vertex projects inside the wall
    u_top = np.zeros(line.shape)  # where that vertex projects, along the wall
    for j in (0, 1):
        u = uc + re * np.where(left, along_l[j], along_r[j])
        ok = has_length & (u >= 0.0) & (u <= 1.0)
        best = np.where(ok, np.minimum(best, np.maximum(0.0, line - re * np.where(left, reach_l[j], reach_r[j]))),
                        best)
        is_top = first_top if j == 0 else ~first_top
        exact |= ok & is_top
        u_top = np.where(is_top, u, u_top)
    need = ~exact
    if need.any():
        # distance to a convex set is convex along the line, so the nearest point of the wall is the
        # endpoint on the side where the furthest-reaching vertex projects
        t_idx, w_idx = np.nonzero(need)
        w = walls[w_idx]
        at_b = u_top[t_idx, w_idx] > 1.0
        ex_, ey_ = np.where(at_b, w[:, 2], w[:, 0]), np.where(at_b, w[:, 3], w[:, 1])
        ends = point_polygon_distance(ex_, ey_, cx[t_idx], cy[t_idx], r[t_idx])
        best[t_idx, w_idx] = np.minimum(best[t_idx, w_idx], ends)
    return best


def rectangle_polygon_distance(ox, oy, angle, length, width, cx, cy, r):
    """Distance from rotated rectangles to the 64-gon.

    Only the rectangle edges whose outer side holds the centre can be nearest (one edge, or two at a
    corner); each is measured like a wall, with its normal known from the rectangle's angle, and the
    corners are measured only where no polygon vertex projects inside an edge.
    """
    ox, oy, angle, length, width, cx, cy, r = np.broadcast_arrays(ox, oy, angle, length, width, cx, cy, r)
    co, so = np.cos(angle), np.sin(angle)
    dx, dy = cx - ox, cy - oy
    lx, ly = dx * co + dy * so, -dx * so + dy * co
    hl, hw = length / 2.0, width / 2.0
    best = np.full(lx.shape, np.inf)
    outside = (np.abs(lx) > hl) | (np.abs(ly) > hw)
    # (local coordinate of c across the edge, along the edge, half-extent across, half-extent along,
    #  world direction of the local axis across the edge, world direction along it)
    axes = ((lx, ly, hl, hw, (co, so), (-so, co)), (ly, lx, hw, hl, (-so, co), (co, so)))
    for across, along, h_across, h_along, (ax_x, ax_y), (al_x, al_y) in axes:
        cand = np.abs(across) > h_across
        sgn = np.where(across >= 0, 1.0, -1.0)
        gap = np.abs(across) - h_across
        nx, ny = -sgn * ax_x, -sgn * ax_y  # from c towards the edge
        k0 = np.floor(np.mod(np.arctan2(ny, nx), 2.0 * np.pi) / _SECTOR).astype(np.int64)
        ks = (k0 % N_VERTS, (k0 + 1) % N_VERTS)
        reaches = [_UX[k] * nx + _UY[k] * ny for k in ks]
        top = reaches[0] >= reaches[1]
        exact = np.zeros(lx.shape, dtype=bool)
        pos_top = np.zeros(lx.shape)
        for j, k in enumerate(ks):
            pos = along + r * (_UX[k] * al_x + _UY[k] * al_y)
            ok = cand & (np.abs(pos) <= h_along)
            best = np.where(ok, np.minimum(best, np.maximum(0.0, gap - r * reaches[j])), best)
            is_top = top if j == 0 else ~top
            exact |= ok & is_top
            pos_top = np.where(is_top, pos, pos_top)
        need = cand & ~exact
        if need.any():  # the nearest point of this edge is its corner on the side of the top vertex
            la = sgn[need] * h_across[need]
            lb = np.where(pos_top[need] >= 0, 1.0, -1.0) * h_along[need]
            wx = ox[need] + la * ax_x[need] + lb * al_x[need]
            wy = oy[need] + la * ax_y[need] + lb * al_y[need]
            best[need] = np.minimum(best[need], point_polygon_distance(wx, wy, cx[need], cy[need], r[need]))
    return np.where(outside, best, 0.0)


def polygon_polygon_distance(c1x, c1y, r1, c2x, c2y, r2):
    """Distance between two 64-gons of the same orientation (robot disc vs circular object).

    Their Minkowski difference is again a regular 64-gon with vertices at k·π/32, of radius r1 + r2,
    so the distance is that of one centre to the other's polygon of the summed radius.
    """
    return point_polygon_distance(c2x, c2y, c1x, c1y, r1 + r2)


# ----- exact discs (clean mode) -----

def segment_disc_distance(ax, ay, bx, by, cx, cy, r):
    """Distance from segments ab to discs (centre c, radius r); 0 when they touch."""
    return np.maximum(0.0, _point_segment(cx, cy, ax, ay, bx, by)[0] - r)


def rectangle_disc_distance(ox, oy, angle, length, width, cx, cy, r):
    """Distance from rotated rectangles (centre o, `length` along the local x axis) to discs (c, r)."""
    co, so = np.cos(angle), np.sin(angle)
    dx, dy = cx - ox, cy - oy
    lx = np.clip(dx * co + dy * so, -length / 2.0, length / 2.0)  # closest point, in the rectangle's frame
    ly = np.clip(-dx * so + dy * co, -width / 2.0, width / 2.0)
    qx, qy = ox + lx * co - ly * so, oy + lx * so + ly * co
    return np.maximum(0.0, np.hypot(cx - qx, cy - qy) - r)


def disc_disc_distance(c1x, c1y, r1, c2x, c2y, r2):
    """Distance between discs (c1, r1) and (c2, r2); 0 when they touch or overlap."""
    return np.maximum(0.0, np.hypot(c2x - c1x, c2y - c1y) - r1 - r2)
