"""Vectorised 2-D distance queries (points against segments, discs and rotated rectangles).

Every query returns the signed distance from each point to each shape's boundary (negative inside) and
the unit normal pointing away from the shape, because the social-force model needs both and the
planner needs the distance only. Shapes are packed in small float arrays so one call covers a room.
"""

from __future__ import annotations

import math

import numpy as np


def wrap(a: float) -> float:
    """Angle in (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


def segment_distance(p: np.ndarray, segs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances (N, S) and normals (N, S, 2) from points (N, 2) to segments (S, 4) [x1, y1, x2, y2]."""
    a = segs[None, :, 0:2]
    ab = segs[None, :, 2:4] - a
    ap = p[:, None, :] - a
    ll = np.maximum(np.sum(ab * ab, axis=-1), 1e-12)
    t = np.clip(np.sum(ap * ab, axis=-1) / ll, 0.0, 1.0)
    v = ap - t[..., None] * ab
    d = np.hypot(v[..., 0], v[..., 1])
    safe = np.maximum(d, 1e-9)
    n = v / safe[..., None]
    # a point exactly on a segment: use the segment's left normal, so the normal is never zero
    on = d < 1e-9
    if on.any():
        perp = np.stack([-ab[..., 1], ab[..., 0]], axis=-1) / np.sqrt(ll)[..., None]
        n = np.where(on[..., None], np.broadcast_to(perp, n.shape), n)
    return d, n


def circle_distance(p: np.ndarray, circles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distances (N, C) and normals from points to discs (C, 3) [x, y, radius]."""
    v = p[:, None, :] - circles[None, :, 0:2]
    c = np.hypot(v[..., 0], v[..., 1])
    n = v / np.maximum(c, 1e-9)[..., None]
    n[..., 0] = np.where(c < 1e-9, 1.0, n[..., 0])
    return c - circles[None, :, 2], n


def rect_distance(p: np.ndarray, rects: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distances (N, R) and normals to rotated rectangles (R, 5) [x, y, angle, length, width].

    `length` runs along the rectangle's local x axis (its `angle`), as in the SocNav shape convention.
    """
    c, s = np.cos(rects[:, 2]), np.sin(rects[:, 2])
    hx, hy = rects[:, 3] / 2.0, rects[:, 4] / 2.0
    dx = p[:, None, 0] - rects[None, :, 0]
    dy = p[:, None, 1] - rects[None, :, 1]
    lx = dx * c + dy * s
    ly = -dx * s + dy * c
    ox = lx - np.clip(lx, -hx, hx)
    oy = ly - np.clip(ly, -hy, hy)
    d_out = np.hypot(ox, oy)
    qx, qy = np.abs(lx) - hx, np.abs(ly) - hy
    inside = (qx <= 0) & (qy <= 0)
    d = np.where(inside, np.maximum(qx, qy), d_out)
    safe = np.maximum(d_out, 1e-9)
    along_x = qx > qy
    nlx = np.where(inside, np.where(along_x, np.sign(lx) + (lx == 0), 0.0), ox / safe)
    nly = np.where(inside, np.where(along_x, 0.0, np.sign(ly) + (ly == 0)), oy / safe)
    n = np.stack([nlx * c - nly * s, nlx * s + nly * c], axis=-1)
    return d, n


def segments_cross(p0: np.ndarray, p1: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """(N,) True where the move p0[i] -> p1[i] properly crosses any of the segments (S, 4)."""
    if len(segs) == 0 or len(p0) == 0:
        return np.zeros(len(p0), dtype=bool)
    a, b = segs[None, :, 0:2], segs[None, :, 2:4]
    q0, q1 = p0[:, None, :], p1[:, None, :]

    def orient(u: np.ndarray, v: np.ndarray, w: np.ndarray) -> np.ndarray:
        return (v[..., 0] - u[..., 0]) * (w[..., 1] - u[..., 1]) - (v[..., 1] - u[..., 1]) * (w[..., 0] - u[..., 0])

    d1, d2 = orient(a, b, q0), orient(a, b, q1)
    d3, d4 = orient(q0, q1, a), orient(q0, q1, b)
    return np.any((d1 * d2 < 0) & (d3 * d4 < 0), axis=1)
