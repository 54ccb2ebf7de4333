"""SN26 per-step features (numpy, vectorised) and the analytic metrics built from the same arrays.

Pipeline: a trajectory → `episode_arrays` (or, from JSON bytes, `fast.parse_episode(...).arrays`) →
`compute_steps(arrays, mode)` → `feature_matrix(steps, context)` (the GRU's float32 input) and
`metrics_from_steps(steps)`. `compute_features` and `analytic_metrics` do it in one call.
"""

from socnav_stream.features.analytic import METRIC_NAMES, METRICS, analytic_metrics, metrics_from_steps
from socnav_stream.features.arrays import EpisodeArrays, episode_arrays
from socnav_stream.features.matrix import compute_features, feature_matrix, normalise, raw_matrix
from socnav_stream.features.names import FEATURE_MAXIMA, FEATURE_NAMES, N_FEATURES
from socnav_stream.features.steps import FRAME_THRESHOLD, MODES, Mode, Steps, compute_steps, subsample

__all__ = [
    "FEATURE_MAXIMA",
    "FEATURE_NAMES",
    "FRAME_THRESHOLD",
    "METRICS",
    "METRIC_NAMES",
    "MODES",
    "N_FEATURES",
    "EpisodeArrays",
    "Mode",
    "Steps",
    "analytic_metrics",
    "compute_features",
    "compute_steps",
    "episode_arrays",
    "feature_matrix",
    "metrics_from_steps",
    "normalise",
    "raw_matrix",
    "subsample",
]
