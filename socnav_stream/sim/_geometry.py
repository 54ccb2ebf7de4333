"""Vectorised 2-D distance queries (points against wall segments, discs and rotated rectangles).

Distances are signed (negative inside a shape). The social-force model also needs the unit normal
pointing away from each shape; the robot's clearance checks need distances only, so `Shapes` offers
both, with the per-shape constants computed once per room.
"""

from __future__ import annotations

import math

import numpy as np


def wrap(a: float) -> float:
    """Angle in (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


def circle_distance(p: np.ndarray, circles: np.ndarray) -> np.ndarray:
    """Signed distances (N, C) from points (N, 2) to discs (C, 3) [x, y, radius]."""
    v = p[:, None, :] - circles[None, :, 0:2]
    return np.sqrt(v[..., 0] ** 2 + v[..., 1] ** 2) - circles[None, :, 2]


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


class Shapes:
    """Walls, discs and rectangles with their per-shape constants precomputed, for repeated queries.

    `distance` skips the normals (robot clearance checks need only distances); `distance_normal` gives
    both (the social-force model pushes along the normals).
    """

    def __init__(self, segs: np.ndarray, circles: np.ndarray, rects: np.ndarray) -> None:
        self.segs, self.circles, self.rects = segs, circles, rects
        self.a = segs[:, 0:2]
        self.ab = segs[:, 2:4] - self.a
        self.ll = np.maximum(np.sum(self.ab * self.ab, axis=1), 1e-12)
        self.perp = np.stack([-self.ab[:, 1], self.ab[:, 0]], axis=1) / np.sqrt(self.ll)[:, None]
        self.cc, self.cr = circles[:, 0:2], circles[:, 2]
        self.rc = rects[:, 0:2]
        self.cos, self.sin = np.cos(rects[:, 2]), np.sin(rects[:, 2])
        self.hx, self.hy = rects[:, 3] / 2.0, rects[:, 4] / 2.0
        self.size = len(segs) + len(circles) + len(rects)

    def _seg(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ap = p[:, None, :] - self.a[None]
        t = np.minimum(np.maximum((ap[..., 0] * self.ab[:, 0] + ap[..., 1] * self.ab[:, 1]) / self.ll, 0.0), 1.0)
        v = ap - t[..., None] * self.ab[None]
        return np.sqrt(v[..., 0] ** 2 + v[..., 1] ** 2), v

    def _rect_local(self, p: np.ndarray) -> tuple[np.ndarray, ...]:
        dx = p[:, None, 0] - self.rc[:, 0]
        dy = p[:, None, 1] - self.rc[:, 1]
        lx = dx * self.cos + dy * self.sin
        ly = dy * self.cos - dx * self.sin
        ox = lx - np.minimum(np.maximum(lx, -self.hx), self.hx)
        oy = ly - np.minimum(np.maximum(ly, -self.hy), self.hy)
        qx, qy = np.abs(lx) - self.hx, np.abs(ly) - self.hy
        inside = (qx <= 0) & (qy <= 0)
        d_out = np.sqrt(ox * ox + oy * oy)
        return lx, ly, ox, oy, qx, qy, inside, np.where(inside, np.maximum(qx, qy), d_out), d_out

    def distance(self, p: np.ndarray) -> np.ndarray:
        """Signed distances (N, M): walls first, then discs, then rectangles."""
        parts = [self._seg(p)[0]]
        if len(self.cr):
            v = p[:, None, :] - self.cc[None]
            parts.append(np.sqrt(v[..., 0] ** 2 + v[..., 1] ** 2) - self.cr)
        if len(self.hx):
            parts.append(self._rect_local(p)[7])
        return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)

    def distance_normal(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distances (N, M) and unit normals (N, M, 2) pointing away from each shape."""
        d, v = self._seg(p)
        n = v / np.maximum(d, 1e-9)[..., None]
        on = d < 1e-9
        if on.any():
            n = np.where(on[..., None], np.broadcast_to(self.perp[None], n.shape), n)
        ds, ns = [d], [n]
        if len(self.cr):
            v = p[:, None, :] - self.cc[None]
            c = np.sqrt(v[..., 0] ** 2 + v[..., 1] ** 2)
            nc = v / np.maximum(c, 1e-9)[..., None]
            nc[..., 0] = np.where(c < 1e-9, 1.0, nc[..., 0])
            ds.append(c - self.cr)
            ns.append(nc)
        if len(self.hx):
            lx, ly, ox, oy, qx, qy, inside, dr, d_out = self._rect_local(p)
            safe = np.maximum(d_out, 1e-9)
            along_x = qx > qy
            nlx = np.where(inside, np.where(along_x, np.sign(lx) + (lx == 0), 0.0), ox / safe)
            nly = np.where(inside, np.where(along_x, 0.0, np.sign(ly) + (ly == 0)), oy / safe)
            ds.append(dr)
            ns.append(np.stack([nlx * self.cos - nly * self.sin, nlx * self.sin + nly * self.cos], axis=-1))
        if len(ds) == 1:
            return d, n
        return np.concatenate(ds, axis=1), np.concatenate(ns, axis=1)
