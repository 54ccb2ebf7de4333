"""What an SN26 ONNX model file says about itself, stored as ONNX metadata_props.

A model is only meaningful with the exact feature pipeline it was trained on, so the file carries its
feature names, frame threshold, feature mode and context order; the scorer refuses a file whose
metadata does not match this package. `training_data` is shown with every score, so demo weights
trained on synthetic ratings can never pass for a human-aligned metric.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

from socnav_stream.context.variables import CONTEXT_VARIABLES
from socnav_stream.errors import ModelError
from socnav_stream.features.names import FEATURE_NAMES

FORMAT_VERSION = "1"
FLAVOUR_GRU = "sn26-gru"
PREFIX = "socnav."


@dataclass(frozen=True)
class ModelInfo:
    flavour: str = FLAVOUR_GRU
    feature_names: tuple[str, ...] = FEATURE_NAMES
    frame_threshold: float = 0.1
    feature_mode: str = "reference"
    context_variables: tuple[str, ...] = CONTEXT_VARIABLES
    training_data: str = "unknown"
    source: str = ""
    architecture: dict[str, Any] = field(default_factory=dict)
    model_id: str = ""
    # the context table the model was trained with, as JSON {"source": ..., "rows": {context: [10 values]}}
    # ("" for models exported before tables were recorded: then the caller must give one)
    context_table: str = ""

    @property
    def human_aligned(self) -> bool:
        """False for anything not trained on human ratings (the bundled demo model, for one)."""
        text = self.training_data.lower()
        return "human" in text and "not human" not in text and "synthetic" not in text

    def label(self) -> str:
        return f"{self.model_id} ({self.flavour}, {self.training_data})"

    def to_props(self) -> dict[str, str]:
        props = {
            "format_version": FORMAT_VERSION,
            "flavour": self.flavour,
            "feature_names": json.dumps(list(self.feature_names)),
            "frame_threshold": repr(float(self.frame_threshold)),
            "feature_mode": self.feature_mode,
            "context_variables": json.dumps(list(self.context_variables)),
            "training_data": self.training_data,
            "source": self.source,
            "architecture": json.dumps(self.architecture, sort_keys=True),
        }
        if self.model_id:
            props["model_id"] = self.model_id
        if self.context_table:
            props["context_table"] = self.context_table
        return {PREFIX + k: v for k, v in props.items()}

    @classmethod
    def from_props(cls, props: dict[str, str], where: str = "model") -> ModelInfo:
        p = {k[len(PREFIX):]: v for k, v in props.items() if k.startswith(PREFIX)}
        if not p:
            raise ModelError(f"{where}: no socnav metadata (not an SN26 model exported by socnav-stream)")
        try:
            return cls(
                flavour=p["flavour"],
                feature_names=tuple(json.loads(p["feature_names"])),
                frame_threshold=float(p["frame_threshold"]),
                feature_mode=p["feature_mode"],
                context_variables=tuple(json.loads(p["context_variables"])),
                training_data=p.get("training_data", "unknown"),
                source=p.get("source", ""),
                architecture=json.loads(p.get("architecture", "{}")),
                model_id=p.get("model_id", ""),
                context_table=p.get("context_table", ""),
            )
        except (KeyError, ValueError, TypeError) as exc:
            raise ModelError(f"{where}: malformed socnav metadata ({type(exc).__name__}: {exc})") from None

    def table(self) -> Any:
        """The recorded context table as a `context.table.ContextTable`, or None when none is recorded."""
        if not self.context_table:
            return None
        from socnav_stream.context.table import parse_json

        data = json.loads(self.context_table)
        rows = {k: dict(zip(CONTEXT_VARIABLES, v, strict=True)) for k, v in data["rows"].items()}
        return parse_json(json.dumps(rows), f"{data.get('source', 'table')} (recorded in model {self.model_id})")

    @staticmethod
    def record_table(table: Any) -> str:
        """The `context_table` value for a `ContextTable`."""
        return json.dumps({"source": str(table.source), "rows": {k: list(v) for k, v in table.rows.items()}},
                          sort_keys=True)

    def check_compatible(self, where: str = "model") -> None:
        """Refuse models this package cannot feed correctly."""
        if self.flavour != FLAVOUR_GRU:
            raise ModelError(f"{where}: flavour {self.flavour!r} is not supported (only {FLAVOUR_GRU!r})")
        if tuple(self.feature_names) != FEATURE_NAMES:
            diff = next((i for i, (a, b) in enumerate(zip(self.feature_names, FEATURE_NAMES, strict=False))
                         if a != b), min(len(self.feature_names), len(FEATURE_NAMES)))
            raise ModelError(f"{where}: feature list differs from this package's at index {diff} "
                             f"({len(self.feature_names)} features in the model, {len(FEATURE_NAMES)} here)")
        if tuple(self.context_variables) != CONTEXT_VARIABLES:
            raise ModelError(f"{where}: context variable order {list(self.context_variables)} differs from "
                             f"{list(CONTEXT_VARIABLES)}")
        if self.feature_mode not in ("reference", "clean"):
            raise ModelError(f"{where}: unknown feature mode {self.feature_mode!r}")
        if not self.model_id:
            raise ModelError(f"{where}: no model id in the metadata")
