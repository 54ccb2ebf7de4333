"""Vectorised 2-D distances between the robot and humans, objects and walls (SN26_SPEC §B.4).

The reference pipeline measured object and wall distances with shapely: the robot disc and circular
objects were `Point.buffer(r)` polygons, i.e. regular 64-gons whose vertices sit on the circle at angles
k·π/32 (GEOS builds them clockwise from angle 0). Their distances are up to ~0.12 % of r larger than the
exact disc distance, which is visible at the 1e-5 level after normalisation, so reference mode
reproduces the 64-gon here, without shapely, in O(1) edges per pair:

* the closest point of a convex set B to the polygon centre c tells where to look: if it lies inside the
  polygon the two overlap; otherwise all of B lies beyond the supporting line through it, and only the
  polygon edges within π/64 of that direction can be nearest (points farther round are at less than the
  apothem along that direction). We test the sector edge and two neighbours on each side.
* the remaining distance is a min over a handful of segment–segment distances.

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
_OFFSETS = np.arange(-2, 3)


def _point_segment(px, py, ax, ay, bx, by):
    """Distance from points p to segments ab (all broadcast), plus the closest point."""
    ex, ey = bx - ax, by - ay
    ee = ex * ex + ey * ey
    with np.errstate(invalid="ignore", divide="ignore"):
        u = ((px - ax) * ex + (py - ay) * ey) / ee
    u = np.where(ee > 0, np.clip(u, 0.0, 1.0), 0.0)
    qx, qy = ax + u * ex, ay + u * ey
    return np.hypot(px - qx, py - qy), qx, qy


def segment_segment(ax, ay, bx, by, cx, cy, dx, dy):
    """Distance between segments ab and cd (0 when they cross)."""
    o1 = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
    o2 = (bx - ax) * (dy - ay) - (by - ay) * (dx - ax)
    o3 = (dx - cx) * (ay - cy) - (dy - cy) * (ax - cx)
    o4 = (dx - cx) * (by - cy) - (dy - cy) * (bx - cx)
    crossing = (o1 * o2 < 0) & (o3 * o4 < 0)
    d = np.minimum(
        np.minimum(_point_segment(cx, cy, ax, ay, bx, by)[0], _point_segment(dx, dy, ax, ay, bx, by)[0]),
        np.minimum(_point_segment(ax, ay, cx, cy, dx, dy)[0], _point_segment(bx, by, cx, cy, dx, dy)[0]),
    )
    return np.where(crossing, 0.0, d)


def _sector(dx, dy):
    ang = np.mod(np.arctan2(dy, dx), 2.0 * np.pi)
    return np.floor(ang / _SECTOR).astype(np.int64) % N_VERTS


def _edges(cx, cy, r, k):
    """Endpoints of polygon edge k (vertex k to k+1) of the 64-gon of radius r about c."""
    k0 = k % N_VERTS
    k1 = (k + 1) % N_VERTS
    return cx + r * _UX[k0], cy + r * _UY[k0], cx + r * _UX[k1], cy + r * _UY[k1]


def _candidate_edges(cx, cy, r, tx, ty):
    """The 5 edges around the direction c -> t, on a new trailing axis."""
    k = _sector(tx - cx, ty - cy)[..., None] + _OFFSETS
    c = (cx[..., None], cy[..., None], r[..., None])
    return _edges(*c, k)


def inside_polygon(px, py, cx, cy, r):
    """Point in the 64-gon (boundary counts as inside)."""
    ax, ay, bx, by = _edges(cx, cy, r, _sector(px - cx, py - cy))
    cross = (bx - ax) * (py - ay) - (by - ay) * (px - ax)
    return (cross >= 0) | (np.hypot(px - cx, py - cy) <= r * _COS_HALF)


def closest_on_polygon(px, py, cx, cy, r):
    """Closest point of the filled 64-gon to p (p itself when inside)."""
    px, py, cx, cy, r = np.broadcast_arrays(px, py, cx, cy, r)
    ax, ay, bx, by = _candidate_edges(cx, cy, r, px, py)
    d, qx, qy = _point_segment(px[..., None], py[..., None], ax, ay, bx, by)
    best = np.argmin(d, axis=-1)[..., None]
    qx = np.take_along_axis(qx, best, -1)[..., 0]
    qy = np.take_along_axis(qy, best, -1)[..., 0]
    inside = inside_polygon(px, py, cx, cy, r)
    return np.where(inside, px, qx), np.where(inside, py, qy)


def point_polygon_distance(px, py, cx, cy, r):
    qx, qy = closest_on_polygon(px, py, cx, cy, r)
    return np.hypot(px - qx, py - qy)


def _poly_vs_edges(cx, cy, r, qx, qy, ex):
    """min distance between the polygon edges near direction c->q and the given edges ex (…, m, 4)."""
    pax, pay, pbx, pby = (a[..., :, None] for a in _candidate_edges(cx, cy, r, qx, qy))
    sax, say, sbx, sby = (e[..., None, :] for e in ex)
    d = segment_segment(pax, pay, pbx, pby, sax, say, sbx, sby)
    return d.min(axis=(-2, -1))


def segment_polygon_distance(ax, ay, bx, by, cx, cy, r):
    """Distance from segments ab to the 64-gon (reference wall distance, before rounding)."""
    ax, ay, bx, by, cx, cy, r = np.broadcast_arrays(ax, ay, bx, by, cx, cy, r)
    _, qx, qy = _point_segment(cx, cy, ax, ay, bx, by)
    edges = (ax[..., None], ay[..., None], bx[..., None], by[..., None])
    d = _poly_vs_edges(cx, cy, r, qx, qy, edges)
    return np.where(inside_polygon(qx, qy, cx, cy, r), 0.0, d)


def rectangle_corners(ox, oy, angle, length, width):
    """Corners (…, 4) of a rectangle with `length` along its local x axis, rotated by `angle`."""
    hl, hw = length / 2.0, width / 2.0
    lx = np.stack([-hl, hl, hl, -hl], axis=-1)
    ly = np.stack([-hw, -hw, hw, hw], axis=-1)
    c, s = np.cos(angle)[..., None], np.sin(angle)[..., None]
    return ox[..., None] + lx * c - ly * s, oy[..., None] + lx * s + ly * c


def _closest_on_rectangle(px, py, ox, oy, angle, length, width):
    c, s = np.cos(angle), np.sin(angle)
    dx, dy = px - ox, py - oy
    lx, ly = dx * c + dy * s, -dx * s + dy * c
    lx = np.clip(lx, -length / 2.0, length / 2.0)
    ly = np.clip(ly, -width / 2.0, width / 2.0)
    return ox + lx * c - ly * s, oy + lx * s + ly * c


def rectangle_polygon_distance(ox, oy, angle, length, width, cx, cy, r):
    """Distance from rotated rectangles to the 64-gon."""
    ox, oy, angle, length, width, cx, cy, r = np.broadcast_arrays(ox, oy, angle, length, width, cx, cy, r)
    qx, qy = _closest_on_rectangle(cx, cy, ox, oy, angle, length, width)
    kx, ky = rectangle_corners(ox, oy, angle, length, width)
    edges = (kx, ky, np.roll(kx, -1, axis=-1), np.roll(ky, -1, axis=-1))
    d = _poly_vs_edges(cx, cy, r, qx, qy, edges)
    return np.where(inside_polygon(qx, qy, cx, cy, r), 0.0, d)


def polygon_polygon_distance(c1x, c1y, r1, c2x, c2y, r2):
    """Distance between two 64-gons (robot disc vs circular object)."""
    c1x, c1y, r1, c2x, c2y, r2 = np.broadcast_arrays(c1x, c1y, r1, c2x, c2y, r2)
    q1x, q1y = closest_on_polygon(c1x, c1y, c2x, c2y, r2)  # point of P2 nearest to c1
    q2x, q2y = closest_on_polygon(c2x, c2y, c1x, c1y, r1)  # point of P1 nearest to c2
    ax, ay, bx, by = (a[..., :, None] for a in _candidate_edges(c1x, c1y, r1, q1x, q1y))
    cx, cy, dx, dy = (a[..., None, :] for a in _candidate_edges(c2x, c2y, r2, q2x, q2y))
    d = segment_segment(ax, ay, bx, by, cx, cy, dx, dy).min(axis=(-2, -1))
    overlap = inside_polygon(q1x, q1y, c1x, c1y, r1) | inside_polygon(q2x, q2y, c2x, c2y, r2)
    return np.where(overlap, 0.0, d)


# ----- exact discs (clean mode) -----

def segment_disc_distance(ax, ay, bx, by, cx, cy, r):
    return np.maximum(0.0, _point_segment(cx, cy, ax, ay, bx, by)[0] - r)


def rectangle_disc_distance(ox, oy, angle, length, width, cx, cy, r):
    qx, qy = _closest_on_rectangle(cx, cy, ox, oy, angle, length, width)
    return np.maximum(0.0, np.hypot(cx - qx, cy - qy) - r)


def disc_disc_distance(c1x, c1y, r1, c2x, c2y, r2):
    return np.maximum(0.0, np.hypot(c2x - c1x, c2y - c1y) - r1 - r2)
