"""Trajectory-level analytic metrics (SN26_SPEC §G.3), aggregated from the same per-step arrays as SN26.

The paper's correlation script is unpublished; the aggregation rules are the spec's choice and each is
stated next to its metric (and in `socnav metrics --help`). Distances are world-frame, edge to edge.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from socnav_stream.features.arrays import episode_arrays
from socnav_stream.features.steps import FRAME_THRESHOLD, Mode, Steps, compute_steps, wrap

if TYPE_CHECKING:
    from socnav_stream.spec.trajectory import Trajectory


@dataclass(frozen=True)
class Metric:
    """One analytic metric: its name, the aggregation rule in words, and the function of the steps."""

    name: str
    rule: str
    fn: Callable[[Steps], float]


def _v(name: str) -> Callable[[Steps], np.ndarray]:
    return lambda s: s.values[name]


def _last(name: str) -> Callable[[Steps], float]:
    return lambda s: float(s.values[name][-1])


def _max(name: str, cap: float | None = None) -> Callable[[Steps], float]:
    def fn(s: Steps) -> float:
        v = float(np.max(s.values[name]))
        return min(v, cap) if cap is not None else v
    return fn


def _min_capped(name: str, cap: float) -> Callable[[Steps], float]:
    return lambda s: float(min(np.min(s.values[name]), cap))


def _mean(name: str) -> Callable[[Steps], float]:
    return lambda s: float(np.mean(s.values[name]))


def _count(name: str) -> Callable[[Steps], float]:
    return lambda s: float(np.sum(s.values[name] > 0))


def _path_length(s: Steps) -> float:
    return float(np.sum(np.hypot(np.diff(s.world[:, 0]), np.diff(s.world[:, 1]))))


def _duration(s: Steps) -> float:
    return float(s.t[-1] - s.t[0])


def _speeds(s: Steps) -> np.ndarray:
    dt = np.diff(s.t)
    d = np.hypot(np.diff(s.world[:, 0]), np.diff(s.world[:, 1]))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(dt > 0, d / np.where(dt > 0, dt, 1.0), 0.0)


def _mean_speed(s: Steps) -> float:
    dur = _duration(s)
    return _path_length(s) / dur if dur > 0 else 0.0


METRICS: tuple[Metric, ...] = (
    Metric("success", "success at the last kept step (0/1)", _last("success")),
    Metric("success_ever", "max over kept steps of success (0/1)", _max("success")),
    Metric("min_dist_human", "min over kept steps of the nearest-human edge distance, m, capped at 10 "
           "(no humans: 10)", _min_capped("dist_nearest_hum", 10.0)),
    Metric("min_dist_object", "min over kept steps of the nearest-object distance, m, capped at 10",
           _min_capped("dist_nearest_obj", 10.0)),
    Metric("min_dist_wall", "min over kept steps of the wall distance (0.01 m rounding in reference mode), "
           "m, capped at 10", _min_capped("dist_wall", 10.0)),
    Metric("human_collision", "any kept step with a human at distance 0 (0/1)", _max("hum_collision_flag")),
    Metric("human_collision_steps", "number of kept steps in collision with a human",
           _count("hum_collision_flag")),
    Metric("object_collision", "any kept step with an object at distance 0 (0/1)",
           _max("object_collision_flag")),
    Metric("object_collision_steps", "number of kept steps in collision with an object",
           _count("object_collision_flag")),
    Metric("wall_collision", "any kept step with a wall at distance 0 (0/1)", _max("wall_collision_flag")),
    Metric("wall_collision_steps", "number of kept steps in collision with a wall",
           _count("wall_collision_flag")),
    Metric("intrusion_ratio_A", "mean over kept steps of [nearest human < 0.4 m]",
           _mean("social_space_intrusionA")),
    Metric("intrusion_ratio_B", "mean over kept steps of [nearest human < 0.6 m]",
           _mean("social_space_intrusionB")),
    Metric("intrusion_ratio_C", "mean over kept steps of [nearest human < 0.8 m]",
           _mean("social_space_intrusionC")),
    Metric("max_near_humans_A", "max over kept steps of the number of humans < 0.4 m",
           _max("num_near_humansA")),
    Metric("max_near_humans_B", "max over kept steps of the number of humans < 0.6 m",
           _max("num_near_humansB")),
    Metric("max_near_humans_C", "max over kept steps of the number of humans < 0.8 m",
           _max("num_near_humansC")),
    Metric("min_ttc", "min over kept steps of the time to collision, s (none: 10)",
           _min_capped("min_time_to_collision", 10.0)),
    Metric("max_fear", "max over kept steps of max fear (1/ttc), capped at 10", _max("max_fear", 10.0)),
    Metric("max_panic", "max over kept steps of max panic, capped at 10", _max("max_panic", 10.0)),
    Metric("path_efficiency", "path efficiency at the last step: clamp(d0 / path length, 0, 1)",
           _last("path_efficiency_ratio")),
    Metric("cumulative_heading_change", "sum over kept steps of |wrap(heading_k - heading_k-1)|, rad",
           lambda s: float(np.sum(np.abs(wrap(np.diff(s.world[:, 2])))))),
    Metric("duration", "last minus first timestamp, s", _duration),
    Metric("path_length", "sum of straight moves between kept steps, m", _path_length),
    Metric("mean_speed", "path length / duration, m/s", _mean_speed),
    Metric("max_speed", "max over kept steps of move / Δt, m/s",
           lambda s: float(np.max(_speeds(s), initial=0.0))),
    Metric("num_people", "distinct person ids seen in the episode", lambda s: float(len(s.person_ids))),
    Metric("steps", "kept steps after the 0.1 s sub-sampling", lambda s: float(s.n)),
)

METRIC_NAMES: tuple[str, ...] = tuple(m.name for m in METRICS)


def metrics_from_steps(steps: Steps) -> dict[str, float]:
    """Every metric of `METRICS` for already computed steps, by name."""
    return {m.name: m.fn(steps) for m in METRICS}


def analytic_metrics(
    trajectory: Trajectory, mode: Mode = "reference", frame_threshold: float = FRAME_THRESHOLD
) -> dict[str, float]:
    """The §G.3 metrics plus duration, path length, speeds and people count, by name.

    trajectory: a validated trajectory; mode, frame_threshold: as for `compute_steps`.
    """
    return metrics_from_steps(compute_steps(episode_arrays(trajectory), mode, frame_threshold))
