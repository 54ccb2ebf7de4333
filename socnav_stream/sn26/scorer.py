"""SN26 scoring with onnxruntime: features (numpy) → padded batches → GRU → score in (0, 1).

Runtime path only: numpy + onnxruntime, never torch. One onnxruntime session per (model file, threads)
per process, shared by every `Scorer`, because sessions are large and thread-safe to `run`.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from socnav_stream.context.resolve import ResolvedContext, resolve_context
from socnav_stream.context.table import ContextTable
from socnav_stream.errors import SocnavError
from socnav_stream.features.analytic import metrics_from_steps
from socnav_stream.features.arrays import episode_arrays
from socnav_stream.features.matrix import feature_matrix
from socnav_stream.features.names import FEATURE_NAMES
from socnav_stream.features.steps import compute_steps
from socnav_stream.sn26.batching import buckets
from socnav_stream.sn26.metadata import ModelError, ModelInfo
from socnav_stream.spec.trajectory import Trajectory

DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "data" / "sn26-demo.onnx"
ContextArg = str | ResolvedContext | Sequence[float] | None

_SESSIONS: dict[tuple[str, int], Any] = {}
_LOCK = threading.Lock()


def _session(path: Path, threads: int) -> Any:
    import onnxruntime as ort

    key = (str(path.resolve()), threads)
    with _LOCK:
        sess = _SESSIONS.get(key)
        if sess is None:
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = threads
            opts.inter_op_num_threads = 1
            opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            try:
                sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
            except Exception as exc:
                raise ModelError(f"{path}: not a loadable ONNX model ({type(exc).__name__}: {exc})") from None
            _SESSIONS[key] = sess
    return sess


@dataclass
class Score:
    """One episode's result. `value` is None when the episode could not be scored (`error` says why)."""

    value: float | None
    model_id: str
    flavour: str
    training_data: str
    feature_mode: str
    steps: int = 0
    context: ResolvedContext | None = None
    metrics: dict[str, float] = field(default_factory=dict)
    error: str | None = None
    name: str = ""

    @property
    def ok(self) -> bool:
        return self.error is None

    def as_dict(self) -> dict[str, Any]:
        def num(v: float) -> float | None:
            return v if np.isfinite(v) else None

        return {
            "name": self.name,
            "score": self.value,
            "model_id": self.model_id,
            "flavour": self.flavour,
            "training_data": self.training_data,
            "feature_mode": self.feature_mode,
            "steps": self.steps,
            "context": self.context.as_dict() if self.context else None,
            "metrics": {k: num(v) for k, v in self.metrics.items()},
            "error": self.error,
        }


@dataclass
class _Prepared:
    name: str
    matrix: np.ndarray | None
    score: Score


class Scorer:
    """Scores trajectories with an SN26 ONNX model (the bundled demo model when `model_path` is None)."""

    def __init__(
        self,
        model_path: str | os.PathLike[str] | None = None,
        *,
        threads: int = 1,
        context_table: ContextTable | None = None,
        quantiser: Any = None,
        max_batch: int = 32,
    ) -> None:
        path = Path(model_path) if model_path is not None else DEFAULT_MODEL
        if not path.is_file():
            hint = " (the bundled demo model is missing from this install)" if model_path is None else ""
            raise ModelError(f"{path}: no such model file{hint}")
        self.path = path
        self.threads = threads
        self.max_batch = max_batch
        self.context_table = context_table
        self.quantiser = quantiser
        self._sess = _session(path, threads)
        self.info = ModelInfo.from_props(dict(self._sess.get_modelmeta().custom_metadata_map), str(path))
        self.info.check_compatible(str(path))
        inputs = {i.name: i.shape for i in self._sess.get_inputs()}
        if set(inputs) != {"features", "lengths"}:
            raise ModelError(f"{path}: inputs {sorted(inputs)} are not ['features', 'lengths']")
        width = inputs["features"][-1]
        if width != len(FEATURE_NAMES):
            raise ModelError(f"{path}: input width {width} is not the {len(FEATURE_NAMES)} SN26 features")

    # ------------------------------------------------------------------ preparation

    def resolve(self, trajectory: Trajectory, context: ContextArg) -> ResolvedContext:
        if isinstance(context, ResolvedContext):
            return context
        if context is not None and not isinstance(context, str):
            return resolve_context(values=list(context), file_context=trajectory.context_description)
        return resolve_context(text=context, file_context=trajectory.context_description,
                               table=self.context_table, quantiser=self.quantiser)

    def prepare(self, trajectory: Trajectory, context: ContextArg = None, name: str = "") -> _Prepared:
        base = Score(None, self.info.model_id, self.info.flavour, self.info.training_data,
                     self.info.feature_mode, name=name)
        try:
            ctx = self.resolve(trajectory, context)
            base.context = ctx
            steps = compute_steps(episode_arrays(trajectory), self.info.feature_mode,  # type: ignore[arg-type]
                                  self.info.frame_threshold)
            base.steps = steps.n
            base.metrics = metrics_from_steps(steps)
            matrix = feature_matrix(steps, ctx.values)
        except SocnavError as exc:
            base.error = str(exc)
            return _Prepared(name, None, base)
        bad = ~np.isfinite(matrix)
        if bad.any():
            cols = sorted({FEATURE_NAMES[j] for j in np.flatnonzero(bad.any(axis=0))})
            why = " (the robot starts exactly on the goal)" if "path_efficiency_ratio" in cols else ""
            base.error = f"features contain NaN in {', '.join(cols)}{why}"
            return _Prepared(name, None, base)
        return _Prepared(name, matrix, base)

    # ------------------------------------------------------------------ inference

    def infer(self, matrices: Sequence[np.ndarray]) -> np.ndarray:
        """Scores for (T_i, 47) float32 matrices, batched by similar length."""
        out = np.empty(len(matrices), dtype=np.float64)
        lengths = [m.shape[0] for m in matrices]
        for group in buckets(lengths, self.max_batch):
            longest = max(lengths[i] for i in group)
            x = np.zeros((len(group), longest, len(FEATURE_NAMES)), dtype=np.float32)
            for b, i in enumerate(group):
                x[b, : lengths[i]] = matrices[i]
            lens = np.asarray([lengths[i] for i in group], dtype=np.int64)
            scores = self._sess.run(["score"], {"features": x, "lengths": lens})[0]
            out[group] = scores
        return out

    def score(self, trajectory: Trajectory, context: ContextArg = None, name: str = "") -> Score:
        """Score one episode; raises `SocnavError` if it cannot be scored."""
        result = self.score_many([(trajectory, context)], names=[name])[0]
        if result.error:
            raise SocnavError(f"{name + ': ' if name else ''}{result.error}")
        return result

    def score_many(
        self,
        items: Iterable[Trajectory | tuple[Trajectory, ContextArg]],
        names: Sequence[str] | None = None,
    ) -> list[Score]:
        """Score many episodes in length-bucketed batches; a bad episode gets `error` set, others still score."""
        prepared = []
        for k, item in enumerate(items):
            traj, ctx = item if isinstance(item, tuple) else (item, None)
            name = names[k] if names is not None and k < len(names) else ""
            prepared.append(self.prepare(traj, ctx, name))
        good = [p for p in prepared if p.matrix is not None]
        if good:
            values = self.infer([p.matrix for p in good])  # type: ignore[misc]
            for p, v in zip(good, values, strict=True):
                p.score.value = float(v)
        return [p.score for p in prepared]
