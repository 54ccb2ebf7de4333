"""The SN26 reference-mode feature pipeline written the obvious way: one Python loop over kept frames.

This is the baseline the vectorised `socnav_stream.features` is timed against, and an independent
cross-check of it. It reads the SocNav dict directly (as the original pipeline read the JSON), uses the
`math` module for everything per person, and shapely for object and wall distances with the robot disc
built as `Point(x, y).buffer(r)` (SN26_SPEC §B.4). It shares no code with socnav_stream.

Reference subtleties reproduced (SN26_SPEC §B, §I):
  * sub-sampling with a plain `t - last_t >= 0.1` (no tolerance); the last raw frame is always kept;
  * robot velocity from the previous RAW frame; all step-0 velocities are 0 (Δt = t_0 - (-inf));
  * distance travelled and TTC from the previous KEPT frame (the frame itself at step 0);
  * TTC person velocity from the first entry with the same id in the previous kept frame;
  * distance radius length/2, TTC radius 0.3 + sqrt(l² + w²)/2;
  * circles buffer length/2; wall distances rounded to 2 decimals (objects and humans are not);
  * th_p = pos_threshold + 0.1, strict < on position and angle;
  * social threshold B = 0.4 * 1.5 (0.6000000000000001);
  * a_0 = 0 (previous speed = own speed, previous time = t_0 - 1);
  * path efficiency = clamp(d_goal_0 / Σ travelled, 0, 1), so 1 while the robot has not moved.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from shapely import affinity
from shapely.geometry import LineString, Point, box

FRAME_THRESHOLD = 0.1
HUMAN_RADIUS = 0.3
EPS = 0.01
SOCIAL = (0.4, 0.4 * 1.5, 0.4 * 2.0)
INF = math.inf
PI = math.pi

# (name, normalisation maximum), in the fixed SN26 input order (SN26_SPEC §B.9).
COLUMNS = (
    ("robot_x", 10), ("robot_y", 10), ("robot_a", PI), ("speed_x", 2), ("speed_y", 2), ("speed_a", PI),
    ("acceleration_x", 3), ("acceleration_y", 3), ("success", 1), ("hum_exists", 1), ("wall_exists", 1),
    ("dist_nearest_hum", 10), ("dist_nearest_obj", 10), ("dist_wall", 10), ("dist_goal", 10),
    ("hum_collision_flag", 1), ("object_collision_flag", 1), ("wall_collision_flag", 1),
    ("social_space_intrusionA", 1), ("social_space_intrusionB", 1), ("social_space_intrusionC", 1),
    ("num_near_humansA", 10), ("num_near_humansB", 10), ("num_near_humansC", 10),
    ("num_near_humansA2", 100), ("num_near_humansB2", 100), ("num_near_humansC2", 100),
    ("min_time_to_collision", 10), ("min_time_to_collision2", 100), ("max_fear", 10), ("max_panic", 10),
    ("global_dist_nearest_hum", 10), ("path_efficiency_ratio", 1), ("step_ratio", 1), ("episode_end", 1),
    ("goal_pos_threshold", 10), ("goal_angle_threshold", PI),
)
CONTEXT_MAX = 100.0


def wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def ttc_fear_panic(cx: float, cy: float, vx: float, vy: float, radius: float) -> tuple[float, float, float]:
    ttc = panic = fear = -1.0
    cc = cx * cx + cy * cy
    cv = cx * vx + cy * vy
    vv = vx * vx + vy * vy
    if cc < radius * radius:
        ttc = 0.0
    elif cv > 0:
        f = cv * cv - vv * (cc - radius * radius)
        if f > 0:
            ttc = (cv - math.sqrt(f)) / vv
        else:
            g = math.sqrt(max(vv * cc - cv * cv, 0.0))
            margin = g - math.sqrt(vv) * radius
            if margin > EPS:
                panic = math.sqrt(vv / cc) * g / margin
    if ttc > EPS:
        fear = 1.0 / ttc
    elif ttc >= 0:
        fear = 10.0
    return ttc, fear, panic


def object_geometry(obj: dict[str, Any]):
    shape = obj["shape"]
    kind = shape["type"]
    if kind == "circle":
        return Point(obj["x"], obj["y"]).buffer(shape["length"] / 2.0)
    if kind == "rectangle":
        hl, hw = shape["length"] / 2.0, shape["width"] / 2.0
        rect = affinity.rotate(box(-hl, -hw, hl, hw), obj["angle"], origin=(0, 0), use_radians=True)
        return affinity.translate(rect, obj["x"], obj["y"])
    raise ValueError(f"unknown object shape type {kind!r}")


def kept_frames(sequence: list[dict[str, Any]]) -> list[int]:
    kept = []
    last_t = -INF
    for i, frame in enumerate(sequence):
        t = frame["timestamp"]
        if t - last_t >= FRAME_THRESHOLD or i == len(sequence) - 1:
            kept.append(i)
            last_t = t
    return kept


def loop_features(episode: dict[str, Any], context: Sequence[float]) -> np.ndarray:
    """Normalised (T, 47) float32 SN26 matrix of a SocNav dict, reference mode."""
    seq = episode["sequence"]
    walls = episode["walls"]
    kept = kept_frames(seq)
    last_raw = len(seq) - 1
    rows = []
    prev_kept = seq[kept[0]]
    prev_vx = prev_vy = 0.0
    prev_t = seq[kept[0]]["timestamp"] - 1.0
    first_dist_goal = 0.0
    total_travelled = 0.0
    global_min_hum = INF

    for k, i in enumerate(kept):
        frame = seq[i]
        t = frame["timestamp"]
        robot, goal = frame["robot"], frame["goal"]
        x, y, a = robot["x"], robot["y"], robot["angle"]
        length, width = robot["shape"]["length"], robot["shape"]["width"]

        # velocities from the previous raw frame; 0 at the first step
        if k == 0:
            vx = vy = va = 0.0
        else:
            raw_prev = seq[i - 1]
            rp = raw_prev["robot"]
            dt = t - raw_prev["timestamp"]
            vx = (x - rp["x"]) / dt
            vy = (y - rp["y"]) / dt
            va = wrap(a - rp["angle"]) / dt
        pr = prev_kept["robot"]
        total_travelled += math.hypot(x - pr["x"], y - pr["y"])

        # goal frame
        gx, gy, ga = goal["x"], goal["y"], goal["angle"]
        c, s = math.cos(-ga), math.sin(-ga)
        rx = (x - gx) * c - (y - gy) * s
        ry = (x - gx) * s + (y - gy) * c
        ra = wrap(a - ga)
        gvx = vx * c - vy * s
        gvy = vx * s + vy * c
        acc_x = (gvx - prev_vx) / (t - prev_t)
        acc_y = (gvy - prev_vy) / (t - prev_t)
        prev_vx, prev_vy, prev_t = gvx, gvy, t

        # humans: distances, counts, TTC against the previous kept frame
        r_dist = length / 2.0
        r_ttc = HUMAN_RADIUS + math.sqrt(length * length + width * width) / 2.0
        dt_k = t - prev_kept["timestamp"]
        if dt_k > 0:
            vrx, vry = (x - pr["x"]) / dt_k, (y - pr["y"]) / dt_k
        else:
            vrx = vry = 0.0
        dist_hum = INF
        near = [0, 0, 0]
        min_ttc = INF
        max_fear = max_panic = 0.0
        for person in frame["people"]:
            px, py = person["x"], person["y"]
            d = max(0.0, math.hypot(px - x, py - y) - (r_dist + HUMAN_RADIUS))
            dist_hum = min(dist_hum, d)
            for j, thr in enumerate(SOCIAL):
                if d < thr:
                    near[j] += 1
            vhx = vhy = 0.0
            if dt_k > 0:
                for other in prev_kept["people"]:
                    if other["id"] == person["id"]:
                        vhx, vhy = (px - other["x"]) / dt_k, (py - other["y"]) / dt_k
                        break
            ttc, fear, panic = ttc_fear_panic(px - x, py - y, vrx - vhx, vry - vhy, r_ttc)
            if ttc >= 0:
                min_ttc = min(min_ttc, ttc)
            max_fear = max(max_fear, fear if fear >= 0 else 0.0)
            max_panic = max(max_panic, panic if panic >= 0 else 0.0)
        global_min_hum = min(global_min_hum, dist_hum)

        # objects and walls with shapely
        disc = Point(x, y).buffer(r_dist)
        dist_obj = INF
        for obj in frame["objects"]:
            dist_obj = min(dist_obj, disc.distance(object_geometry(obj)))
        dist_wall = INF
        for x1, y1, x2, y2 in walls:
            dist_wall = min(dist_wall, round(disc.distance(LineString([(x1, y1), (x2, y2)])), 2))

        # goal, success, path
        th_p = goal["pos_threshold"] + 0.1
        th_a = goal["angle_threshold"]
        dist_goal = math.sqrt(rx * rx + ry * ry)
        if k == 0:
            first_dist_goal = dist_goal
        success = dist_goal < th_p and abs(wrap(ra - 0.0)) < th_a
        if total_travelled > 0:
            path_eff = min(max(first_dist_goal / total_travelled, 0.0), 1.0)
        else:
            path_eff = 1.0 if first_dist_goal > 0 else math.nan

        values = [
            rx, ry, ra, gvx, gvy, va, acc_x, acc_y,
            float(success), float(bool(frame["people"])), float(bool(walls)),
            dist_hum, dist_obj, dist_wall, dist_goal,
            float(dist_hum <= 0), float(dist_obj <= 0), float(dist_wall <= 0),
            *(float(dist_hum < thr) for thr in SOCIAL),
            *(float(n) for n in near), *(float(n * n) for n in near),
            min_ttc, min_ttc * min_ttc, max_fear, max_panic,
            global_min_hum, path_eff, i / last_raw, float(k == len(kept) - 1),
            th_p, th_a,
        ]
        row = [min(max(v, -m), m) / m if not math.isnan(v) else v for v, (_, m) in zip(values, COLUMNS, strict=True)]
        row += [min(max(cv, -CONTEXT_MAX), CONTEXT_MAX) / CONTEXT_MAX for cv in context]
        rows.append(row)
        prev_kept = frame
    return np.asarray(rows, dtype=np.float32)
