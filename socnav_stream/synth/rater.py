"""The scripted rater that labels synthetic episodes. Its ratings are NOT human ratings.

A transparent function of the analytic metrics (SN26_SPEC §G.3) and the context values: what a
careful human *might* weigh, written down so anyone can see exactly what a model trained on it learns.
With every context value c_v scaled to [0, 1]:

    q = 0.20
      + 0.35 · success                                   reached the goal at the end
      + 0.10 · success_ever · (1 − success)              got there but did not stay
      + 0.15 · path_efficiency · (0.5 + 0.5·c_urgency)
      − 0.40 · human_collision · (1 − c_bumping_human)
      − 0.20 · max(object_collision, wall_collision) · (1 − c_bumping_object)
      − 0.30 · intrusion_ratio_B · (0.4 + 0.6·c_distance_from_human)
      − 0.10 · (max_fear / 10) · (0.5 + 0.5·c_comfort)
      − 0.15 · speed_mismatch · (0.5 + 0.5·c_speed_importance)
      + 0.10 · min(min_dist_human, 2) / 2 · c_risk
    with speed_mismatch = min(1, |mean_speed − v_pref| / v_pref), v_pref = 0.25 + 0.9·c_speed,
    and c_speed_importance = max(c_urgency, c_predictability).

A rater reports clip(q + bias + N(0, noise²), 0, 1). Profiles include careless raters (large noise),
a constant rater (always 0.5, so its κ is undefined) and a random one, so rater QC has work to do.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from socnav_stream.context.variables import CONTEXT_VARIABLES

RATER_VERSION = "scripted-rater-v1"


def ideal_score(metrics: Mapping[str, float], context: Sequence[float]) -> float:
    c = {name: float(v) / 100.0 for name, v in zip(CONTEXT_VARIABLES, context, strict=True)}
    v_pref = 0.25 + 0.9 * c["speed"]
    mismatch = min(1.0, abs(metrics["mean_speed"] - v_pref) / v_pref)
    speed_weight = max(c["urgency"], c["predictability"])
    q = (0.20
         + 0.35 * metrics["success"]
         + 0.10 * metrics["success_ever"] * (1.0 - metrics["success"])
         + 0.15 * metrics["path_efficiency"] * (0.5 + 0.5 * c["urgency"])
         - 0.40 * metrics["human_collision"] * (1.0 - c["bumping_human"])
         - 0.20 * max(metrics["object_collision"], metrics["wall_collision"]) * (1.0 - c["bumping_object"])
         - 0.30 * metrics["intrusion_ratio_B"] * (0.4 + 0.6 * c["distance_from_human"])
         - 0.10 * (metrics["max_fear"] / 10.0) * (0.5 + 0.5 * c["comfort"])
         - 0.15 * mismatch * (0.5 + 0.5 * speed_weight)
         + 0.10 * min(metrics["min_dist_human"], 2.0) / 2.0 * c["risk"])
    return float(np.clip(q, 0.0, 1.0))


@dataclass(frozen=True)
class RaterProfile:
    name: str
    bias: float = 0.0
    noise: float = 0.05
    kind: str = "scripted"  # scripted | constant | random

    def rate(self, metrics: Mapping[str, float], context: Sequence[float], rng: np.random.Generator) -> float:
        if self.kind == "constant":
            return 0.5
        if self.kind == "random":
            return float(rng.uniform(0.0, 1.0))
        return float(np.clip(ideal_score(metrics, context) + self.bias + rng.normal(0.0, self.noise), 0.0, 1.0))


def rater_panel(n: int, rng: np.random.Generator) -> list[RaterProfile]:
    """n raters: mostly consistent with personal bias and noise, plus a few that QC should reject."""
    panel = []
    for i in range(n):
        if i % 8 == 5:
            panel.append(RaterProfile(f"R{i:02d}", kind="random"))
        elif i % 8 == 7:
            panel.append(RaterProfile(f"R{i:02d}", kind="constant"))
        elif i % 8 == 3:
            panel.append(RaterProfile(f"R{i:02d}", bias=float(rng.normal(0, 0.05)), noise=0.25))
        else:
            panel.append(RaterProfile(f"R{i:02d}", bias=float(rng.normal(0, 0.05)),
                                      noise=float(rng.uniform(0.03, 0.08))))
    return panel
