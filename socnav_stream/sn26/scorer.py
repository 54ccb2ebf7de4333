"""SN26 scoring with onnxruntime: features (numpy) → padded batches → GRU → score in (0, 1).

Runtime path only: numpy + onnxruntime, never torch. One onnxruntime session per (model file, threads)
per process, shared by every `Scorer`, because sessions are large and thread-safe to `run`.

An episode can be given as a validated `Trajectory`, as the trajectory file's JSON bytes, or as an
already parsed `features.fast.ParsedEpisode`. Bytes take the fast reader (msgspec → arrays, no pydantic
object per frame; same validation rules and the same error messages), which is what the worker, `socnav
score` and the trainer's loader use.
"""

from __future__ import annotations

import math
import os
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeAlias

import numpy as np

from socnav_stream.context.resolve import ResolvedContext, resolve_context
from socnav_stream.context.table import ContextTable
from socnav_stream.errors import SocnavError
from socnav_stream.features.analytic import metrics_from_steps
from socnav_stream.features.arrays import episode_arrays
from socnav_stream.features.fast import ParsedEpisode, parse_episode
from socnav_stream.features.matrix import feature_matrix
from socnav_stream.features.names import FEATURE_NAMES
from socnav_stream.features.steps import compute_steps
from socnav_stream.sn26.batching import buckets
from socnav_stream.sn26.metadata import ModelError, ModelInfo

if TYPE_CHECKING:  # validated trajectories are accepted, but scoring bytes never imports the pydantic models
    from socnav_stream.spec.trajectory import Trajectory

DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "data" / "sn26-demo.onnx"
ContextArg = str | ResolvedContext | Sequence[float] | None
Episode: TypeAlias = "Trajectory | ParsedEpisode | bytes"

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
    """One episode's result. `value` is None when the episode could not be scored (`error` says why).

    value: the SN26 score in (0, 1); model_id, flavour, training_data, feature_mode: the model's metadata;
    steps: kept steps after sub-sampling; context: the resolved context and where it came from;
    metrics: the analytic metrics of the same steps (`features.METRIC_NAMES`); name: the caller's label.
    """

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
        """Whether the episode was scored."""
        return self.error is None

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready dict (non-finite metrics become None), as `socnav score --json` prints it."""
        def num(v: float) -> float | None:
            return v if math.isfinite(v) else None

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
    """Scores episodes with an SN26 ONNX model on onnxruntime.

    model_path: the ONNX model (None: the bundled demo model); its metadata fixes the feature mode and τ.
    threads: onnxruntime intra-op threads (1 keeps scoring on one core).
    context_table: context string → 10 values table used for contexts given as text or found in files.
    quantiser: optional LLM quantiser for contexts missing from the table (`context.llm.LLMQuantiser`).
    max_batch: most episodes per GRU run; `score_many` groups episodes of similar length up to this size.
    Raises `ModelError` when the file is missing, not loadable or not an SN26 model.
    """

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

    def resolve(self, trajectory: Trajectory | ParsedEpisode, context: ContextArg) -> ResolvedContext:
        """The 10 context values for an episode.

        trajectory: the episode (its `context_description` is the fallback when `context` is None).
        context: a context string (looked up in the table, then the quantiser), 10 values, or a
        `ResolvedContext`. Raises `ContextError` when it cannot be resolved.
        """
        if isinstance(context, ResolvedContext):
            return context
        if context is not None and not isinstance(context, str):
            return resolve_context(values=list(context), file_context=trajectory.context_description)
        return resolve_context(text=context, file_context=trajectory.context_description,
                               table=self.context_table, quantiser=self.quantiser)

    def prepare(self, episode: Episode, context: ContextArg = None, name: str = "") -> _Prepared:
        """Features of one episode (no inference); problems end up in `.score.error`, never raised.

        episode: a `Trajectory`, the file's JSON bytes, or a `ParsedEpisode`.
        context: as for `resolve`. name: copied into the `Score`.
        """
        base = Score(None, self.info.model_id, self.info.flavour, self.info.training_data,
                     self.info.feature_mode, name=name)
        try:
            if isinstance(episode, bytes | bytearray | memoryview):
                episode = parse_episode(bytes(episode), name or "<input>")
            arrays = episode.arrays if isinstance(episode, ParsedEpisode) else episode_arrays(episode)
            ctx = self.resolve(episode, context)
            base.context = ctx
            steps = compute_steps(arrays, self.info.feature_mode,  # type: ignore[arg-type]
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
        """Scores for (T_i, 47) float32 matrices, in length-bucketed batches of at most `max_batch`."""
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

    def score(self, episode: Episode, context: ContextArg = None, name: str = "") -> Score:
        """Score one episode (`Trajectory`, JSON bytes or `ParsedEpisode`); raises `SocnavError` if it
        cannot be scored. context: as for `resolve`; name: copied into the `Score` and the error."""
        result = self.score_many([(episode, context)], names=[name])[0]
        if result.error:
            if name and result.error.startswith(name + ": "):
                raise SocnavError(result.error)
            raise SocnavError(f"{name + ': ' if name else ''}{result.error}")
        return result

    def score_bytes(self, data: bytes, context: ContextArg = None, name: str = "") -> Score:
        """Score one trajectory file's JSON bytes (e.g. a bus payload) by the fast reader; never raises for
        bad data: an unreadable, invalid or unscorable episode comes back with `error` set (and `value`
        None). context: as for `resolve`; name: copied into the `Score` and prefixes reading errors."""
        return self.score_many([(data, context)], names=[name])[0]

    def score_many(
        self,
        items: Iterable[Episode | tuple[Episode, ContextArg]],
        names: Sequence[str] | None = None,
    ) -> list[Score]:
        """Score many episodes in length-bucketed batches; a bad episode gets `error` set, others still score.

        items: episodes (`Trajectory`, JSON bytes or `ParsedEpisode`), each optionally paired with a
        context (as for `resolve`). names: one label per item, copied into its `Score`.
        """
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
