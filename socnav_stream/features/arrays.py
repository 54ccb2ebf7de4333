"""A trajectory as padded numpy arrays: the one pass of Python over frames that everything else reuses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from socnav_stream.errors import EpisodeRejected
from socnav_stream.spec.trajectory import Trajectory

CIRCLE, RECTANGLE = 0, 1


@dataclass
class EpisodeArrays:
    """Raw frames (N) with people (P) and objects (O) padded to the largest frame; masks mark real slots."""

    t: np.ndarray  # (N,)
    robot: np.ndarray  # (N, 5): x, y, angle, length, width
    goal: np.ndarray  # (N, 5): x, y, angle, pos_threshold, angle_threshold
    people: np.ndarray  # (N, P, 4): id, x, y, angle
    people_mask: np.ndarray  # (N, P) bool
    objects: np.ndarray  # (N, O, 6): x, y, angle, length, width, kind
    objects_mask: np.ndarray  # (N, O) bool
    walls: np.ndarray  # (W, 4)
    robot_circle: bool  # robot shape type (used by clean mode only)

    @property
    def n(self) -> int:
        return int(self.t.shape[0])

    def take(self, idx: np.ndarray) -> EpisodeArrays:
        """The sub-sequence of frames `idx` (padding kept)."""
        return EpisodeArrays(
            self.t[idx], self.robot[idx], self.goal[idx], self.people[idx], self.people_mask[idx],
            self.objects[idx], self.objects_mask[idx], self.walls, self.robot_circle,
        )


def episode_arrays(traj: Trajectory) -> EpisodeArrays:
    seq = traj.sequence
    n = len(seq)
    p = max((len(f.people) for f in seq), default=0)
    o = max((len(f.objects) for f in seq), default=0)
    t = np.empty(n)
    robot = np.empty((n, 5))
    goal = np.empty((n, 5))
    people = np.zeros((n, p, 4))
    people_mask = np.zeros((n, p), dtype=bool)
    objects = np.zeros((n, o, 6))
    objects_mask = np.zeros((n, o), dtype=bool)
    for i, f in enumerate(seq):
        r, g = f.robot, f.goal
        t[i] = f.timestamp
        robot[i] = (r.x, r.y, r.angle, r.shape.length, r.shape.width)
        if g.pos_threshold is None or g.angle_threshold is None:
            raise EpisodeRejected(f"sequence[{i}].goal: pos_threshold and angle_threshold are required for scoring")
        goal[i] = (g.x, g.y, g.angle, g.pos_threshold, g.angle_threshold)
        if f.people:
            people[i, : len(f.people)] = [(h.id, h.x, h.y, h.angle) for h in f.people]
            people_mask[i, : len(f.people)] = True
        for j, ob in enumerate(f.objects):
            kind = ob.shape.type
            if kind == "polygon":
                raise EpisodeRejected(f"sequence[{i}].objects[{j}].shape.type: polygon shapes cannot be scored")
            objects[i, j] = (ob.x, ob.y, ob.angle, ob.shape.length, ob.shape.width,
                             CIRCLE if kind == "circle" else RECTANGLE)
            objects_mask[i, j] = True
    walls = np.asarray(traj.walls, dtype=float).reshape(-1, 4)
    circle = bool(seq) and seq[0].robot.shape.type == "circle"
    return EpisodeArrays(t, robot, goal, people, people_mask, objects, objects_mask, walls, circle)
