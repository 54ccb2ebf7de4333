"""SN26 scoring on onnxruntime (no torch): model metadata, the scorer, and its results."""

from socnav_stream.sn26.metadata import FLAVOUR_GRU, ModelError, ModelInfo
from socnav_stream.sn26.scorer import DEFAULT_MODEL, Score, Scorer

__all__ = ["DEFAULT_MODEL", "FLAVOUR_GRU", "ModelError", "ModelInfo", "Score", "Scorer"]
