"""The 47 SN26 input features in their fixed order, with the normalisation maxima of SN26_SPEC §B.9."""

from __future__ import annotations

import math

# the 10 context variables (SN26_SPEC §D.1), features 37-46; `context.variables` re-exports this tuple
CONTEXT_VARIABLES: tuple[str, ...] = (
    "urgency",
    "importance",
    "risk",
    "distance_from_human",
    "distance_from_object",
    "speed",
    "comfort",
    "bumping_human",
    "bumping_object",
    "predictability",
)

_PI = math.pi
_ROBOT = [
    ("robot_x", 10.0), ("robot_y", 10.0), ("robot_a", _PI), ("speed_x", 2.0), ("speed_y", 2.0),
    ("speed_a", _PI), ("acceleration_x", 3.0), ("acceleration_y", 3.0),
]
_METRIC = [
    ("success", 1.0), ("hum_exists", 1.0), ("wall_exists", 1.0), ("dist_nearest_hum", 10.0),
    ("dist_nearest_obj", 10.0), ("dist_wall", 10.0), ("dist_goal", 10.0), ("hum_collision_flag", 1.0),
    ("object_collision_flag", 1.0), ("wall_collision_flag", 1.0), ("social_space_intrusionA", 1.0),
    ("social_space_intrusionB", 1.0), ("social_space_intrusionC", 1.0), ("num_near_humansA", 10.0),
    ("num_near_humansB", 10.0), ("num_near_humansC", 10.0), ("num_near_humansA2", 100.0),
    ("num_near_humansB2", 100.0), ("num_near_humansC2", 100.0), ("min_time_to_collision", 10.0),
    ("min_time_to_collision2", 100.0), ("max_fear", 10.0), ("max_panic", 10.0),
    ("global_dist_nearest_hum", 10.0), ("path_efficiency_ratio", 1.0), ("step_ratio", 1.0),
    ("episode_end", 1.0),
]
_GOAL = [("goal_pos_threshold", 10.0), ("goal_angle_threshold", _PI)]
_CONTEXT = [(name, 100.0) for name in CONTEXT_VARIABLES]

FEATURE_NAMES: tuple[str, ...] = tuple(n for n, _ in _ROBOT + _METRIC + _GOAL + _CONTEXT)
FEATURE_MAXIMA: tuple[float, ...] = tuple(m for _, m in _ROBOT + _METRIC + _GOAL + _CONTEXT)
N_FEATURES = len(FEATURE_NAMES)
N_STEP_FEATURES = N_FEATURES - len(CONTEXT_VARIABLES)  # 37: everything but the context
INDEX = {name: i for i, name in enumerate(FEATURE_NAMES)}
ROBOT_FEATURES = slice(0, 8)
METRIC_FEATURES = slice(8, 35)
GOAL_FEATURES = slice(35, 37)
CONTEXT_FEATURES = slice(37, 47)

assert N_FEATURES == 47
