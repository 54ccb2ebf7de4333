"""A trajectory as padded numpy arrays: the one pass of Python over frames that everything else reuses."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from socnav_stream.errors import EpisodeRejected

if TYPE_CHECKING:  # the pydantic models are not needed (nor imported) to score bytes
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
        """Number of raw frames."""
        return int(self.t.shape[0])

    def take(self, idx: np.ndarray) -> EpisodeArrays:
        """The sub-sequence of frames `idx` (padding kept)."""
        return EpisodeArrays(
            self.t[idx], self.robot[idx], self.goal[idx], self.people[idx], self.people_mask[idx],
            self.objects[idx], self.objects_mask[idx], self.walls, self.robot_circle,
        )


def episode_arrays(traj: Trajectory) -> EpisodeArrays:
    """The padded arrays of a validated trajectory (raises `EpisodeRejected` for polygon objects).

    One pass over the frames into flat Python lists, then a few bulk numpy conversions: per-frame numpy
    assignments would cost more than all the feature arithmetic. From JSON bytes, `features.fast` builds
    the same arrays without the pydantic objects."""
    seq = traj.sequence
    n = len(seq)
    t, robot, goal = [], [], []
    people_rows: list[float] = []  # flat: id, x, y, angle per person
    object_rows: list[float] = []
    n_people, n_objects = [], []
    for i, f in enumerate(seq):
        r, g, sh = f.robot, f.goal, f.robot.shape
        t.append(f.timestamp)
        robot.append((r.x, r.y, r.angle, sh.length, sh.width))
        if g.pos_threshold is None or g.angle_threshold is None:
            raise EpisodeRejected(f"sequence[{i}].goal: pos_threshold and angle_threshold are required for scoring")
        goal.append((g.x, g.y, g.angle, g.pos_threshold, g.angle_threshold))
        ps = f.people
        n_people.append(len(ps))
        for h in ps:
            people_rows += (h.id, h.x, h.y, h.angle)
        obs = f.objects
        n_objects.append(len(obs))
        for j, ob in enumerate(obs):
            kind = ob.shape.type
            if kind == "polygon":
                raise EpisodeRejected(f"sequence[{i}].objects[{j}].shape.type: polygon shapes cannot be scored")
            object_rows += (ob.x, ob.y, ob.angle, ob.shape.length, ob.shape.width,
                            CIRCLE if kind == "circle" else RECTANGLE)
    people, people_mask = _scatter(people_rows, n_people, 4)
    objects, objects_mask = _scatter(object_rows, n_objects, 6)
    walls = np.asarray(traj.walls, dtype=float).reshape(-1, 4)
    circle = bool(seq) and seq[0].robot.shape.type == "circle"
    return EpisodeArrays(np.asarray(t, dtype=float).reshape(n), np.asarray(robot, dtype=float).reshape(n, 5),
                         np.asarray(goal, dtype=float).reshape(n, 5), people, people_mask, objects, objects_mask,
                         walls, circle)


def _scatter(flat: list[float], counts: list[int], width: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat per-entity values + per-frame counts -> (N, max count, width) padded array and its mask."""
    n = len(counts)
    c = np.asarray(counts, dtype=np.int64)
    m = int(c.max()) if n else 0
    out = np.zeros((n, m, width))
    mask = np.zeros((n, m), dtype=bool)
    if flat:
        rows = np.fromiter(flat, dtype=float, count=len(flat)).reshape(-1, width)
        frame = np.repeat(np.arange(n), c)
        slot = np.arange(len(rows)) - np.repeat(np.cumsum(c) - c, c)
        out[frame, slot] = rows
        mask[frame, slot] = True
    return out, mask
