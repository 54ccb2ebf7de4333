"""Deterministic synthetic SocNav episodes (SN26_SPEC §A dict format) for the benchmarks.

No simulator: the robot, and each person, follows a polyline of random waypoints at constant speed,
heading along the direction of motion. Everything is drawn from a seeded `random.Random`, so the same
arguments always give the same dict. Timestamps are 10 Hz rounded to the millisecond, which makes the
reference sub-sampling keep roughly 60 % of the frames (SN26_SPEC §B.2).
"""

from __future__ import annotations

import itertools
import math
import random
from typing import Any

DT = 0.1
OBJECT_TYPES = ("chair", "table", "plant", "tv", "shelf", "floor_lamp")


def _polyline(rng: random.Random, start: tuple[float, float], half: float, length: float,
              end: tuple[float, float] | None = None) -> list[tuple[float, float]]:
    """Random waypoints inside the square [-half, half]² whose path is at least `length` long."""
    pts = [start]
    total = 0.0
    while total < length:
        nxt = (rng.uniform(-half, half), rng.uniform(-half, half))
        total += math.dist(pts[-1], nxt)
        pts.append(nxt)
    if end is not None:
        pts.append(end)
    return pts


def _sampler(pts: list[tuple[float, float]]):
    """Pose at arc length s (clamped to the polyline), heading = direction of the current segment."""
    cum = [0.0]
    for a, b in itertools.pairwise(pts):
        cum.append(cum[-1] + math.dist(a, b))

    def at(s: float) -> tuple[float, float, float]:
        s = min(max(s, 0.0), cum[-1])
        j = 1
        while j < len(cum) - 1 and cum[j] < s:
            j += 1
        (ax, ay), (bx, by) = pts[j - 1], pts[j]
        seg = cum[j] - cum[j - 1]
        u = (s - cum[j - 1]) / seg if seg > 0 else 0.0
        return ax + u * (bx - ax), ay + u * (by - ay), math.atan2(by - ay, bx - ax)

    return at, cum[-1]


def make_episode(n_frames: int, seed: int, *, n_people: int, n_objects: int, n_walls: int,
                 robot_shape: str = "circle", duplicate_id: bool = False) -> dict[str, Any]:
    """One episode of `n_frames` raw frames at 10 Hz.

    n_people (5–20) move on their own polylines; some enter late or leave early, so the set of people
    changes between frames. With `duplicate_id` two different people share an id (as in real SiT
    exports, SN26_SPEC §A.4). n_objects (3–6) static circles and rotated rectangles. n_walls (4–12):
    the 4 room sides plus interior segments.
    """
    rng = random.Random(seed)
    half = 5.0 + 0.5 * rng.random()
    duration = (n_frames - 1) * DT
    t0 = round(rng.uniform(0.0, 50.0), 1)

    goal = (rng.uniform(-half + 1, half - 1), rng.uniform(-half + 1, half - 1), rng.uniform(-math.pi, math.pi))
    start = (rng.uniform(-half + 1, half - 1), rng.uniform(-half + 1, half - 1))
    robot_speed = rng.uniform(0.4, 0.8)
    robot_at, robot_len = _sampler(_polyline(rng, start, half - 0.5, robot_speed * duration * 0.9, goal[:2]))
    if robot_shape == "circle":
        shape = {"type": "circle", "width": 0.5, "length": 0.5}
    else:
        shape = {"type": "rectangle", "width": 0.45, "length": 0.7}

    people = []
    for j in range(n_people):
        speed = 0.0 if j % 5 == 4 else rng.uniform(0.3, 1.3)  # every fifth person stands still
        p0 = (rng.uniform(-half, half), rng.uniform(-half, half))
        at, _ = _sampler(_polyline(rng, p0, half, speed * duration + 1.0))
        t_in = 0.0 if j % 3 else rng.uniform(0.0, 0.4) * duration
        t_out = duration if j % 4 else rng.uniform(0.6, 1.0) * duration
        pid = j + 1
        if duplicate_id and j == n_people - 1:
            pid = 1  # shares person 1's id
        people.append((pid, speed, at, t_in, t_out))

    objects = []
    for j in range(n_objects):
        x, y = rng.uniform(-half + 0.5, half - 0.5), rng.uniform(-half + 0.5, half - 0.5)
        if j % 2 == 0:
            d = rng.uniform(0.3, 0.9)
            oshape = {"type": "circle", "width": d, "length": d}
        else:
            oshape = {"type": "rectangle", "width": rng.uniform(0.4, 1.0), "length": rng.uniform(0.6, 2.0)}
        objects.append({"id": 100 + j, "type": OBJECT_TYPES[j % len(OBJECT_TYPES)], "x": x, "y": y,
                        "angle": rng.uniform(-math.pi, math.pi), "shape": oshape})

    h = half + 0.5
    walls = [[-h, -h, h, -h], [h, -h, h, h], [h, h, -h, h], [-h, h, -h, -h]]
    for _ in range(n_walls - 4):
        x1, y1 = rng.uniform(-half, half), rng.uniform(-half, half)
        ang, ln = rng.uniform(0, math.pi), rng.uniform(0.5, 3.0)
        walls.append([x1, y1, x1 + ln * math.cos(ang), y1 + ln * math.sin(ang)])

    goal_pose = {"type": "go-to", "human": None, "x": goal[0], "y": goal[1], "angle": goal[2],
                 "pos_threshold": 0.3, "angle_threshold": math.pi / 4 if seed % 2 else math.pi}
    sequence = []
    prev = None
    for k in range(n_frames):
        t = round(t0 + k * DT, 3)
        rel = k * DT
        x, y, a = robot_at(robot_len * rel / duration)
        if prev is None:
            vx = vy = va = 0.0
        else:
            vx, vy = (x - prev[0]) / DT, (y - prev[1]) / DT
            va = math.atan2(math.sin(a - prev[2]), math.cos(a - prev[2])) / DT
        prev = (x, y, a)
        frame_people = []
        for pid, speed, at, t_in, t_out in people:
            if t_in <= rel <= t_out:
                px, py, pa = at(speed * rel)
                frame_people.append({"id": pid, "x": px, "y": py, "angle": pa})
        sequence.append({
            "timestamp": t,
            "robot": {"x": x, "y": y, "angle": a, "speed_x": vx, "speed_y": vy, "speed_a": va,
                      "shape": dict(shape)},
            "goal": dict(goal_pose),
            "people": frame_people,
            "objects": [dict(o, shape=dict(o["shape"])) for o in objects],
        })
    cells = 20
    grid = {"width": cells, "height": cells, "cell_size": 2 * h / cells, "x_orig": -h, "y_orig": -h,
            "angle_orig": 0.0, "data": [[0] * cells for _ in range(cells)]}
    return {"sequence": sequence, "walls": walls, "grid": grid,
            "metadata": f"synthetic benchmark episode (seed {seed})",
            "context_description": "A robot is performing routine tasks in an office."}


# (name, raw frames, seed, people, objects, walls, robot shape, duplicate id)
EPISODES = (
    ("short", 150, 11, 5, 3, 4, "circle", False),
    ("medium", 600, 22, 12, 5, 8, "rectangle", True),
    ("long", 3000, 33, 20, 6, 12, "circle", False),
)

# Ten quantised context values (0–100), constant over the episode (SN26_SPEC §D).
CONTEXT = (55.0, 40.0, 30.0, 65.0, 45.0, 50.0, 60.0, 5.0, 15.0, 70.0)


def episodes() -> list[tuple[str, dict[str, Any]]]:
    return [(name, make_episode(n, seed, n_people=p, n_objects=o, n_walls=w, robot_shape=rs, duplicate_id=dup))
            for name, n, seed, p, o, w, rs, dup in EPISODES]
