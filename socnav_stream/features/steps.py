"""Per-step SN26 quantities (SN26_SPEC §B.2–§B.8), vectorised over steps, people, objects and walls.

Two modes:

``reference`` (default) reproduces the original pipeline, oddities included, because published
checkpoints were trained on exactly these inputs:
  * sub-sampling with a plain ``t - last_t >= 0.1`` (float-fragile: 84 of 132 frames at 10 Hz kept);
  * robot velocities from the previous *raw* frame, not the previous kept one;
  * ``pos_threshold + 0.1`` m in success and in feature 35;
  * object and wall distances against the 64-gon shapely made of the robot disc; walls rounded to 0.01 m;
  * distances use the disc of radius length/2, TTC the half-diagonal sqrt(l² + w²)/2;
  * path efficiency NaN when the robot starts exactly on the goal;
  * duplicate person ids: TTC velocity from the first entry with that id in the previous kept frame;
  * the float32 rounding points of §B.1 (see ROUNDING below), so the matrix is bit-faithful.

``clean`` applies the recommended fixes (never use it with a checkpoint trained on reference inputs):
  * frames whose timestamp does not increase are dropped; sub-sampling has a 1e-9 s tolerance;
  * velocities from the previous kept frame (the same Δt as TTC and distance travelled);
  * no +0.1 m on the position threshold;
  * exact discs; one robot radius for distances and TTC (length/2 for circles, half-diagonal otherwise);
  * wall distances are not rounded;
  * path efficiency is 1 when the robot starts on the goal;
  * float64 throughout (no float32 rounding before the final cast).

ROUNDING (reference mode, SN26_SPEC §B.1). The reference computes each per-frame quantity with Python
floats and stores it with `torch.tensor(...)` (float32) before its float64 stages, so each is rounded to
float32 once and widened back (`round32`): robot x, y, heading (for the goal frame), the velocities and ω
(after being computed from the raw values), the distance travelled, the goal pose, `pos_threshold + 0.1`
(after the addition), `angle_threshold`, the human, object and (0.01 m-rounded) wall distances, and the
context values. Geometry itself is computed from the raw float64 values. TTC, fear and panic are NOT
rounded, although §B.1 lists them: the shipped reference matrix of the example file has `max_panic` and
`min_time_to_collision2` at full float64 precision (rounding them breaks 26 of its entries; fear is not
exercised by that file and follows TTC). Timestamps and raw indices are not rounded either. With these
points the example's 84 × 47 matrix is reproduced bit for bit (tests/test_features_float32.py); the
rounding decides edge cases such as a heading of exactly π (float32(π) > π wraps to −π) and
`angle_threshold = π` (float32(π) > π, so a final heading of π is a success).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from socnav_stream.errors import EpisodeRejected
from socnav_stream.features import geometry as geo
from socnav_stream.features.arrays import CIRCLE, EpisodeArrays

Mode = Literal["reference", "clean"]
MODES: tuple[str, ...] = ("reference", "clean")

FRAME_THRESHOLD = 0.1
HUMAN_RADIUS = 0.3
EPS = 0.01
SOCIAL_A = 0.4
SOCIAL_B = 0.4 * 1.5  # 0.6000000000000001, kept for parity
SOCIAL_C = 0.4 * 2.0
POS_THRESHOLD_OFFSET = 0.1
CLEAN_TOLERANCE = 1e-9


def wrap(a: np.ndarray) -> np.ndarray:
    """Angle wrapped into (-π, π] as atan2(sin a, cos a)."""
    return np.arctan2(np.sin(a), np.cos(a))


def round32(a: np.ndarray) -> np.ndarray:
    """Round float64 values to float32 and widen them back (one reference rounding point, §B.1)."""
    return np.asarray(a, dtype=np.float64).astype(np.float32).astype(np.float64)


def _same(a: np.ndarray) -> np.ndarray:
    return a


def subsample(t: np.ndarray, threshold: float = FRAME_THRESHOLD, mode: Mode = "reference") -> np.ndarray:
    """Raw indices of the kept frames (§B.2). The first and the last raw frame are always kept."""
    n = len(t)
    tol = CLEAN_TOLERANCE if mode == "clean" else 0.0
    kept = []
    last = -np.inf
    ts = t.tolist()
    for i, ti in enumerate(ts):
        if ti - last >= threshold - tol or i == n - 1:
            kept.append(i)
            last = ti
    return np.asarray(kept, dtype=np.int64)


def _increasing(t: np.ndarray) -> np.ndarray:
    """Indices of frames whose timestamp exceeds every earlier one (clean mode's ordering repair)."""
    if len(t) == 0:
        return np.zeros(0, dtype=np.int64)
    prev_max = np.maximum.accumulate(np.concatenate([[-np.inf], t[:-1]]))
    return np.flatnonzero(t > prev_max)


def accelerations(vx: np.ndarray, vy: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Δv/Δt over consecutive kept steps; a_0 = 0 (the reference uses v_{-1} = v_0, t_{-1} = t_0 - 1)."""
    # the same element-wise differences as np.diff with `prepend`, without its concatenations
    vx, vy, t = np.asarray(vx), np.asarray(vy), np.asarray(t)
    dt, dvx, dvy = np.empty_like(t), np.empty_like(vx), np.empty_like(vy)
    dt[0] = t[0] - (t[0] - 1.0)
    np.subtract(t[1:], t[:-1], out=dt[1:])
    with np.errstate(divide="ignore", invalid="ignore"):
        dvx[0], dvy[0] = vx[0] - vx[0], vy[0] - vy[0]
        np.subtract(vx[1:], vx[:-1], out=dvx[1:])
        np.subtract(vy[1:], vy[:-1], out=dvy[1:])
        return dvx / dt, dvy / dt


@dataclass
class Steps:
    """Everything per kept step that the features and the analytic metrics need (unnormalised).

    mode: the feature mode that produced it (`raw_matrix` rounds the context in reference mode);
    path_length: cumulative distance travelled per step (as stored, i.e. float32-rounded in reference mode).
    """

    index: np.ndarray  # raw frame index of each kept step
    n_raw: int
    t: np.ndarray
    world: np.ndarray  # (T, 3) robot x, y, heading in the world frame
    values: dict[str, np.ndarray]  # the 37 non-context features by name, float64
    people_count: np.ndarray  # (T,) people present at each kept step
    raw_person_ids: np.ndarray  # ids of every person entry of every raw frame (uniqued on demand)
    flags: tuple[str, ...] = ()  # e.g. "path-efficiency-nan"
    mode: str = "reference"
    path_length: np.ndarray | None = None  # (T,) cumulative distance travelled (for the pose-noise transform)

    @property
    def n(self) -> int:
        """Number of kept steps."""
        return int(self.t.shape[0])

    @property
    def person_ids(self) -> frozenset[float]:
        """Distinct person ids over all raw frames."""
        return frozenset(np.unique(self.raw_person_ids).tolist())


def _ttc(cx, cy, vx, vy, radius):
    """Time to collision, fear and panic per human (§B.5). -1 means 'not applicable'."""
    cc = cx * cx + cy * cy
    cv = cx * vx + cy * vy
    vv = vx * vx + vy * vy
    rr = radius * radius
    ttc = np.full(cc.shape, -1.0)
    panic = np.full(cc.shape, -1.0)
    overlap = cc < rr
    closing = ~overlap & (cv > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        f = cv * cv - vv * (cc - rr)
        hit = closing & (f > 0)
        ttc = np.where(hit, (cv - np.sqrt(np.where(hit, f, 0.0))) / vv, ttc)
        ttc = np.where(overlap, 0.0, ttc)
        miss = closing & ~(f > 0)
        g = np.sqrt(np.where(miss, vv * cc - cv * cv, 0.0))
        margin = g - np.sqrt(vv) * radius
        ok = miss & (margin > EPS)
        panic = np.where(ok, np.sqrt(np.where(ok, vv / cc, 0.0)) * g / np.where(ok, margin, 1.0), panic)
        fear = np.where(ttc > EPS, 1.0 / np.where(ttc > EPS, ttc, 1.0), np.where(ttc >= 0, 10.0, -1.0))
    return ttc, fear, panic


def _match_previous(H, hm, Hp, hpm):
    """For each person slot, the position of the FIRST entry with the same id in the previous kept frame.

    Most consecutive frames list the same people in the same order, which is checked first; only the
    other steps pay for the all-pairs id comparison.
    """
    T, P = hm.shape
    found = np.zeros((T, P), dtype=bool)
    px, py = np.zeros((T, P)), np.zeros((T, P))
    if P == 0:
        return found, px, py
    ids, prev_ids = H[..., 0], Hp[..., 0]
    same_slot = np.all((ids == prev_ids) & (hm == hpm), axis=1)
    if P > 1:  # a duplicate id within a frame must match its first occurrence, not its own slot
        sorted_ids = np.sort(np.where(hpm, prev_ids, np.nan), axis=1)
        same_slot &= ~np.any(sorted_ids[:, 1:] == sorted_ids[:, :-1], axis=1)
    fast = np.flatnonzero(same_slot)
    found[fast] = hpm[fast]
    px[fast], py[fast] = Hp[fast, :, 1], Hp[fast, :, 2]
    slow = np.flatnonzero(~same_slot)
    if len(slow):
        same = (ids[slow][:, :, None] == prev_ids[slow][:, None, :]) & hpm[slow][:, None, :]
        first = same.argmax(axis=-1)
        found[slow] = same.any(axis=-1)
        px[slow] = np.take_along_axis(Hp[slow, :, 1], first, axis=1)
        py[slow] = np.take_along_axis(Hp[slow, :, 2], first, axis=1)
    return found, px, py


def compute_steps(ep: EpisodeArrays, mode: Mode = "reference", frame_threshold: float = FRAME_THRESHOLD) -> Steps:
    """Per-kept-step SN26 quantities of one episode (§B.2–§B.8), unnormalised.

    ep: the episode's padded arrays (`episode_arrays` or `spec.fast.read_episode`).
    mode: "reference" (bit-faithful to the reference, float32 rounding points of §B.1 included) or "clean".
    frame_threshold: the sub-sampling interval τ in seconds (§B.2).
    Raises `EpisodeRejected` for episodes that cannot be scored (§B.13).
    """
    if mode not in MODES:
        raise ValueError(f"unknown feature mode {mode!r} (use one of {', '.join(MODES)})")
    clean = mode == "clean"
    # reference mode stores every stage-2 quantity with torch.tensor (float32) and widens it back (§B.1)
    f32 = _same if clean else round32
    if ep.n == 0:
        raise EpisodeRejected("empty sequence: an episode needs at least 2 frames")
    if clean:
        ep = ep.take(_increasing(ep.t))
    elif ep.n >= 2 and ep.t[-1] == ep.t[-2]:
        raise EpisodeRejected("the last two frames have the same timestamp (division by zero in the reference)")
    n_raw = ep.n
    kept = subsample(ep.t, frame_threshold, mode)
    if len(kept) < 2:
        raise EpisodeRejected(f"only {len(kept)} kept step(s) after sub-sampling: needs at least 2")
    T = len(kept)
    t = ep.t[kept]
    rx, ry, ra, rl, rw = (ep.robot[kept, c] for c in range(5))
    gx, gy, ga, gpos, gang = (ep.goal[kept, c] for c in range(5))
    pk = np.concatenate([kept[:1], kept[:-1]])  # previous kept frame (itself at k = 0)

    # robot velocity (§B.3)
    ref = pk if clean else np.maximum(kept - 1, 0)
    dt_v = ep.t[kept] - ep.t[ref]
    dt_v[0] = np.inf  # t_0 - (-inf): all velocities of the first step are exactly 0
    with np.errstate(invalid="ignore", divide="ignore"):
        vx = f32((rx - ep.robot[ref, 0]) / dt_v)
        vy = f32((ry - ep.robot[ref, 1]) / dt_v)
        va = f32(wrap(ra - ep.robot[ref, 2]) / dt_v)
    travelled = f32(np.hypot(rx - ep.robot[pk, 0], ry - ep.robot[pk, 1]))

    # goal frame (§B.7), on the stored (rounded) poses; ω is unchanged
    grx, gry, gra = f32(rx), f32(ry), f32(ra)
    gx, gy, ga = f32(gx), f32(gy), f32(ga)
    c, s = np.cos(-ga), np.sin(-ga)
    dx, dy = grx - gx, gry - gy
    gfx, gfy = dx * c - dy * s, dx * s + dy * c
    gfa = wrap(gra - ga)
    gvx, gvy = vx * c - vy * s, vx * s + vy * c
    ax, ay = accelerations(gvx, gvy, t)

    # radii
    if clean:
        r_dist = rl / 2.0 if ep.robot_circle else np.hypot(rl, rw) / 2.0
        r_ttc = r_dist + HUMAN_RADIUS
    else:
        r_dist = rl / 2.0
        r_ttc = HUMAN_RADIUS + np.sqrt(rl * rl + rw * rw) / 2.0

    # humans (§B.4, §B.5)
    H = ep.people[kept]
    hm = ep.people_mask[kept]
    hx, hy = H[..., 1], H[..., 2]
    d_centre = np.hypot(hx - rx[:, None], hy - ry[:, None])
    d_h = f32(np.maximum(0.0, d_centre - (r_dist[:, None] + HUMAN_RADIUS)))
    dt_k = t - ep.t[pk]
    moving = dt_k > 0
    safe_dt = np.where(moving, dt_k, 1.0)
    vrx = np.where(moving, (rx - ep.robot[pk, 0]) / safe_dt, 0.0)
    vry = np.where(moving, (ry - ep.robot[pk, 1]) / safe_dt, 0.0)
    Hp = ep.people[pk]
    hpm = ep.people_mask[pk]
    found, px_prev, py_prev = _match_previous(H, hm, Hp, hpm)
    found &= moving[:, None]
    vhx = np.where(found, (hx - px_prev) / safe_dt[:, None], 0.0)
    vhy = np.where(found, (hy - py_prev) / safe_dt[:, None], 0.0)
    # not rounded: the reference matrix shows TTC and panic at full float64 precision (see ROUNDING)
    ttc, fear, panic = _ttc(hx - rx[:, None], hy - ry[:, None], vrx[:, None] - vhx, vry[:, None] - vhy,
                            r_ttc[:, None])

    inf = np.inf
    hum_exists = hm.any(axis=1)
    dist_hum = np.where(hm, d_h, inf).min(axis=1, initial=inf)
    near = {x: np.sum(hm & (d_h < thr), axis=1).astype(float)
            for x, thr in (("A", SOCIAL_A), ("B", SOCIAL_B), ("C", SOCIAL_C))}
    min_ttc = np.where(hm & (ttc >= 0), ttc, inf).min(axis=1, initial=inf)
    max_fear = np.where(hm, np.maximum(fear, 0.0), 0.0).max(axis=1, initial=0.0)
    max_panic = np.where(hm, np.maximum(panic, 0.0), 0.0).max(axis=1, initial=0.0)

    # objects
    O = ep.objects[kept]
    om = ep.objects_mask[kept]
    dist_obj = np.full(T, inf)
    if om.any():
        # flatten the existing (step, object) pairs and measure each shape kind only where it occurs
        k_idx, o_idx = np.nonzero(om)
        ox, oy, oa, ol, ow, kind = (O[k_idx, o_idx, i] for i in range(6))
        cx_, cy_, rr_ = rx[k_idx], ry[k_idx], r_dist[k_idx]
        d_o = np.empty(len(k_idx))
        circ = kind == CIRCLE
        rect = ~circ
        if clean:
            d_o[circ] = geo.disc_disc_distance(cx_[circ], cy_[circ], rr_[circ], ox[circ], oy[circ], ol[circ] / 2.0)
            d_o[rect] = geo.rectangle_disc_distance(ox[rect], oy[rect], oa[rect], ol[rect], ow[rect],
                                                    cx_[rect], cy_[rect], rr_[rect])
        else:
            if circ.any():
                d_o[circ] = geo.polygon_polygon_distance(cx_[circ], cy_[circ], rr_[circ], ox[circ], oy[circ],
                                                         ol[circ] / 2.0)
            if rect.any():
                d_o[rect] = geo.rectangle_polygon_distance(ox[rect], oy[rect], oa[rect], ol[rect], ow[rect],
                                                           cx_[rect], cy_[rect], rr_[rect])
        np.minimum.at(dist_obj, k_idx, f32(d_o))

    # walls
    W = ep.walls
    if len(W):
        if clean:
            a = [W[None, :, i] for i in range(4)]
            d_w = geo.segment_disc_distance(*a, rx[:, None], ry[:, None], r_dist[:, None])
        else:
            d_w = f32(np.round(geo.walls_polygon_distance(W, rx, ry, r_dist), 2))
        dist_wall = d_w.min(axis=1)
    else:
        dist_wall = np.full(T, inf)

    # goal, success, path (§B.8, §B.11)
    th_p = gpos if clean else f32(gpos + POS_THRESHOLD_OFFSET)
    gang = f32(gang)
    dist_goal = np.sqrt(gfx * gfx + gfy * gfy)
    success = (dist_goal < th_p) & (np.abs(wrap(gfa - 0.0)) < gang)
    flags: list[str] = []
    path_length = np.cumsum(travelled)
    with np.errstate(invalid="ignore", divide="ignore"):
        path_eff = np.clip(dist_goal[0] / path_length, 0.0, 1.0)
    if np.isnan(path_eff).any():
        if clean:
            path_eff = np.where(np.isnan(path_eff), 1.0, path_eff)
        else:
            flags.append("path-efficiency-nan")
    last = kept[-1]
    values = {
        "robot_x": gfx, "robot_y": gfy, "robot_a": gfa, "speed_x": gvx, "speed_y": gvy, "speed_a": va,
        "acceleration_x": ax, "acceleration_y": ay,
        "success": success.astype(float), "hum_exists": hum_exists.astype(float),
        "wall_exists": np.full(T, 1.0 if len(W) else 0.0),
        "dist_nearest_hum": dist_hum, "dist_nearest_obj": dist_obj, "dist_wall": dist_wall,
        "dist_goal": dist_goal,
        "hum_collision_flag": (dist_hum <= 0).astype(float),
        "object_collision_flag": (dist_obj <= 0).astype(float),
        "wall_collision_flag": (dist_wall <= 0).astype(float),
        "social_space_intrusionA": (dist_hum < SOCIAL_A).astype(float),
        "social_space_intrusionB": (dist_hum < SOCIAL_B).astype(float),
        "social_space_intrusionC": (dist_hum < SOCIAL_C).astype(float),
        "num_near_humansA": near["A"], "num_near_humansB": near["B"], "num_near_humansC": near["C"],
        "num_near_humansA2": near["A"] ** 2, "num_near_humansB2": near["B"] ** 2,
        "num_near_humansC2": near["C"] ** 2,
        "min_time_to_collision": min_ttc, "min_time_to_collision2": min_ttc * min_ttc,
        "max_fear": max_fear, "max_panic": max_panic,
        "global_dist_nearest_hum": np.minimum.accumulate(dist_hum),
        "path_efficiency_ratio": path_eff,
        "step_ratio": kept / float(last) if last else np.zeros(T),
        "episode_end": (np.arange(T) == T - 1).astype(float),
        "goal_pos_threshold": th_p, "goal_angle_threshold": gang.astype(float),
    }
    ids = ep.people[..., 0][ep.people_mask]
    return Steps(kept, n_raw, t, np.stack([rx, ry, ra], axis=1), values, hm.sum(axis=1), ids, tuple(flags), mode,
                 path_length)
