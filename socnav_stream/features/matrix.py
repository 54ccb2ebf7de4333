"""The (steps × 47) float32 SN26 input matrix (SN26_SPEC §B.9–§B.10)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from socnav_stream.errors import ContextError
from socnav_stream.features.arrays import episode_arrays
from socnav_stream.features.names import FEATURE_MAXIMA, FEATURE_NAMES, N_STEP_FEATURES
from socnav_stream.features.steps import FRAME_THRESHOLD, Mode, Steps, compute_steps, round32

if TYPE_CHECKING:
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
    ctx = np.asarray(context, dtype=float)
    # the reference stores the context with `.float()` (§B.1); clean mode keeps it as given
    out[:, N_STEP_FEATURES:] = ctx if steps.mode == "clean" else round32(ctx)
    return out


def feature_matrix(steps: Steps, context: Sequence[float]) -> np.ndarray:
    """The normalised float32 (T, 47) GRU input of `steps` with the episode's 10 context values."""
    return normalise(raw_matrix(steps, context)).astype(np.float32)


def compute_features(
    trajectory: Trajectory,
    context: Sequence[float],
    mode: Mode = "reference",
    frame_threshold: float = FRAME_THRESHOLD,
) -> np.ndarray:
    """One episode in, its normalised (T, 47) float32 SN26 matrix out.

    trajectory: a validated trajectory (for JSON bytes use `features.fast.parse_episode` + `compute_steps`).
    context: the 10 quantised context values (0–100). mode: "reference" or "clean" (see `features.steps`).
    frame_threshold: sub-sampling interval τ in seconds.
    """
    return feature_matrix(compute_steps(episode_arrays(trajectory), mode, frame_threshold), context)
