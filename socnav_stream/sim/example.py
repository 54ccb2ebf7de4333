"""A small deterministic episode generated in code, so the CLI has a default input with no data files.

A robot crosses a 8 m × 6 m room with walls, a table and a plant, past two people talking and one
walking across its path; 10 Hz with millisecond timestamps, like a real recorder.
"""

from __future__ import annotations

import math
from typing import Any


def _room(w: float, h: float) -> list[list[float]]:
    x, y = w / 2, h / 2
    return [[-x, -y, x, -y], [x, -y, x, y], [x, y, -x, y], [-x, y, -x, -y]]


def example_trajectory(duration: float = 14.0, rate: float = 10.0) -> dict[str, Any]:
    """The bundled example as a SocNav trajectory dict (goal: the far corner, go-to)."""
    start, goal = (-3.0, -2.0), (3.0, 2.0)
    n = int(duration * rate)
    frames = []
    heading = math.atan2(goal[1] - start[1], goal[0] - start[0])
    x, y = start
    for k in range(n):
        t = round(k / rate, 3)
        # walker crossing from top to bottom at 0.8 m/s, passing in front of the robot
        wy = min(2.6, max(-2.6, 2.6 - 0.8 * (t - 4.0)))
        dx, dy = goal[0] - x, goal[1] - y
        dist = math.hypot(dx, dy)
        near_walker = math.hypot(0.6 - x, wy - y) < 1.2
        speed = 0.0 if dist < 0.15 else min(0.6, dist) * (0.4 if near_walker else 1.0)
        target = math.atan2(dy, dx) + (0.35 if near_walker else 0.0)
        heading += max(-0.15, min(0.15, math.atan2(math.sin(target - heading), math.cos(target - heading))))
        vx, va = speed, 0.0
        if k:
            x += speed * math.cos(heading) / rate
            y += speed * math.sin(heading) / rate
        frames.append({
            "timestamp": t,
            "robot": {"x": round(x, 4), "y": round(y, 4), "angle": round(heading, 4), "speed_x": round(vx, 4),
                      "speed_y": 0.0, "speed_a": va, "shape": {"type": "circle", "width": 0.5, "length": 0.5}},
            "goal": {"type": "go-to", "human": None, "x": goal[0], "y": goal[1], "angle": 0.0,
                     "pos_threshold": 0.3, "angle_threshold": math.pi},
            "people": [
                {"id": 1, "x": -0.5, "y": 1.5, "angle": 0.0},
                {"id": 2, "x": 0.4, "y": 1.5, "angle": math.pi},
                {"id": 3, "x": 0.6, "y": round(wy, 4), "angle": -math.pi / 2},
            ],
            "objects": [
                {"id": 1, "type": "table", "x": -1.5, "y": 0.5, "angle": 0.3,
                 "shape": {"type": "rectangle", "width": 0.8, "length": 1.4}},
                {"id": 2, "type": "plant", "x": 2.2, "y": -1.8, "angle": 0.0,
                 "shape": {"type": "circle", "width": 0.5, "length": 0.5}},
            ],
        })
    return {
        "sequence": frames,
        "walls": _room(8.0, 6.0),
        "metadata": "socnav-stream bundled example (generated in code)",
        "context_description": "A delivery robot is navigating in a museum.",
    }
