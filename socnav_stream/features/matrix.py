"""The (steps × 47) float32 SN26 input matrix (SN26_SPEC §B.9–§B.10)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from socnav_stream.errors import ContextError
from socnav_stream.features.arrays import episode_arrays
from socnav_stream.features.names import FEATURE_MAXIMA, FEATURE_NAMES, N_STEP_FEATURES
from socnav_stream.features.steps import FRAME_THRESHOLD, Mode, Steps, compute_steps
from socnav_stream.spec.trajectory import Trajectory

_MAXIMA = np.asarray(FEATURE_MAXIMA)


def normalise(raw: np.ndarray) -> np.ndarray:
    """clamp(v, -M, M) / M per column: ±inf saturates to ±1, NaN stays NaN."""
    return np.clip(raw, -_MAXIMA, _MAXIMA) / _MAXIMA


def raw_matrix(steps: Steps, context: Sequence[float]) -> np.ndarray:
    """Unnormalised float64 (T, 47): the 37 step features then the 10 context values."""
    if len(context) != 10:
        raise ContextError(f"expected 10 context values, got {len(context)}")
    out = np.empty((steps.n, len(FEATURE_NAMES)))
    for j, name in enumerate(FEATURE_NAMES[:N_STEP_FEATURES]):
        out[:, j] = steps.values[name]
    out[:, N_STEP_FEATURES:] = np.asarray(context, dtype=float)
    return out


def feature_matrix(steps: Steps, context: Sequence[float]) -> np.ndarray:
    return normalise(raw_matrix(steps, context)).astype(np.float32)


def compute_features(
    trajectory: Trajectory,
    context: Sequence[float],
    mode: Mode = "reference",
    frame_threshold: float = FRAME_THRESHOLD,
) -> np.ndarray:
    """One episode in, its normalised (T, 47) float32 SN26 matrix out."""
    return feature_matrix(compute_steps(episode_arrays(trajectory), mode, frame_threshold), context)
