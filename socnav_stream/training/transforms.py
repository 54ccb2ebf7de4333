"""Augmentations of SN26_SPEC §E, applied to an episode's unnormalised (T, 47) feature matrix.

Distances, TTC, fear and panic are never recomputed by any transform (as in the reference), so a
transform only touches the robot's goal-frame pose, velocities and accelerations (columns 0–7); the
accelerations are recomputed from the transformed velocities. The noise transform also recomputes the
per-step metrics that depend on the robot's pose (`dist_goal`, `success`, `path_efficiency_ratio`),
because the reference applies it before the metrics are computed (§E.3).

Reference vs clean (§I 8–9):
* noise: the reference draws *uniform* [0, 1) noise (positive only: +0–0.1 m, +0–2°) and leaves the
  velocities alone; clean draws zero-mean Gaussian noise (σ 0.05 m, 1°) and recomputes velocities.
* random orientation: the reference turns object angles the wrong way (−a); objects' angles are not
  among the 47 GRU features, so for SN26-GRU both modes give the same matrix.
"""

from __future__ import annotations

import numpy as np

from socnav_stream.features.steps import accelerations, wrap

X, Y, A, VX, VY, VA, AX, AY = range(8)
SUCCESS, DIST_GOAL, PATH_EFFICIENCY, POS_THRESHOLD, ANGLE_THRESHOLD = 8, 14, 32, 35, 36


def _recompute_acc(m: np.ndarray, t: np.ndarray) -> None:
    m[:, AX], m[:, AY] = accelerations(m[:, VX], m[:, VY], t)


def mirror(m: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Left–right mirror about the goal frame's x axis (§E.2): negate y, heading, v_y and ω."""
    out = m.copy()
    for col in (Y, A, VY, VA):
        out[:, col] = -out[:, col]
    _recompute_acc(out, t)
    return out


def random_orientation(m: np.ndarray, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Rotate the goal-frame scene by a ~ U(−π, π) when the goal orientation is irrelevant (th_a ≥ π)."""
    if m[0, ANGLE_THRESHOLD] < np.pi:
        return m
    a = rng.uniform(-np.pi, np.pi)
    c, s = np.cos(a), np.sin(a)
    out = m.copy()
    out[:, X], out[:, Y] = c * m[:, X] - s * m[:, Y], s * m[:, X] + c * m[:, Y]
    out[:, VX], out[:, VY] = c * m[:, VX] - s * m[:, VY], s * m[:, VX] + c * m[:, VY]
    out[:, A] = wrap(m[:, A] + a)
    _recompute_acc(out, t)
    return out


def _pose_metrics(m: np.ndarray, path_length: np.ndarray | None) -> None:
    """Recompute dist_goal, success and (given the cumulative path length) path efficiency from the pose."""
    dist = np.sqrt(m[:, X] * m[:, X] + m[:, Y] * m[:, Y])
    m[:, DIST_GOAL] = dist
    m[:, SUCCESS] = ((dist < m[:, POS_THRESHOLD]) & (np.abs(wrap(m[:, A])) < m[:, ANGLE_THRESHOLD])).astype(float)
    if path_length is not None:
        with np.errstate(invalid="ignore", divide="ignore"):
            m[:, PATH_EFFICIENCY] = np.clip(dist[0] / path_length, 0.0, 1.0)


def random_noise(m: np.ndarray, t: np.ndarray, rng: np.random.Generator, mode: str = "reference",
                 sigma_pos: float = 0.05, sigma_ang: float = np.deg2rad(1.0),
                 path_length: np.ndarray | None = None) -> np.ndarray:
    """Pose noise (§E.3) on an unnormalised matrix, applied before the pose-dependent metrics.

    m: (T, 47) unnormalised matrix; t: kept-step times; rng: the random source.
    mode: "reference" (uniform [0, 1) · 0.1 m / · 2°, velocities untouched) or "clean" (zero-mean Gaussian
    of sigma_pos / sigma_ang, velocities and accelerations recomputed).
    path_length: cumulative distance travelled per step (`Steps.path_length`); without it
    path_efficiency_ratio keeps its noise-free value.
    """
    out = m.copy()
    n = len(m)
    if mode == "reference":
        out[:, X] += rng.random(n) * 0.1
        out[:, Y] += rng.random(n) * 0.1
        out[:, A] += rng.random(n) * np.pi / 90
        _pose_metrics(out, path_length)
        return out
    out[:, X] += rng.normal(0.0, sigma_pos, n)
    out[:, Y] += rng.normal(0.0, sigma_pos, n)
    out[:, A] = wrap(out[:, A] + rng.normal(0.0, sigma_ang, n))
    dt = np.diff(t)
    with np.errstate(divide="ignore", invalid="ignore"):
        out[1:, VX] = np.diff(out[:, X]) / dt
        out[1:, VY] = np.diff(out[:, Y]) / dt
        out[1:, VA] = wrap(np.diff(out[:, A])) / dt
    out[0, VX] = out[0, VY] = out[0, VA] = 0.0
    _recompute_acc(out, t)
    _pose_metrics(out, path_length)
    return out
