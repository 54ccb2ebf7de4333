"""socnav-stream: record, archive and score social robot navigation in real time.

The public surface is small: read and write SocNav trajectories (`read_trajectory`, `Trajectory`),
compute SN26 features and analytic metrics (`compute_features`, `analytic_metrics`) and resolve
contexts (`load_table`). Streaming, scoring and training live in their own sub-packages.

The names are imported on first use (PEP 562), so `import socnav_stream.cli` and other sub-packages
do not pay for pydantic, numpy and the feature code up front.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

# public name -> module that defines it
_LAZY: dict[str, str] = {
    "ContextTable": "socnav_stream.context",
    "load_table": "socnav_stream.context",
    "resolve_context": "socnav_stream.context",
    "ContextError": "socnav_stream.errors",
    "EpisodeRejected": "socnav_stream.errors",
    "SocnavError": "socnav_stream.errors",
    "TrajectoryError": "socnav_stream.errors",
    "UnknownContextError": "socnav_stream.errors",
    "UnreadableFileError": "socnav_stream.errors",
    "FEATURE_NAMES": "socnav_stream.features",
    "analytic_metrics": "socnav_stream.features",
    "compute_features": "socnav_stream.features",
    "Trajectory": "socnav_stream.spec",
    "read_trajectory": "socnav_stream.spec",
    "write_trajectory": "socnav_stream.spec",
}

__all__ = [
    "FEATURE_NAMES",
    "ContextError",
    "ContextTable",
    "EpisodeRejected",
    "SocnavError",
    "Trajectory",
    "TrajectoryError",
    "UnknownContextError",
    "UnreadableFileError",
    "__version__",
    "analytic_metrics",
    "compute_features",
    "load_table",
    "read_trajectory",
    "resolve_context",
    "write_trajectory",
]

if TYPE_CHECKING:
    from socnav_stream.context import ContextTable, load_table, resolve_context
    from socnav_stream.errors import (
        ContextError,
        EpisodeRejected,
        SocnavError,
        TrajectoryError,
        UnknownContextError,
        UnreadableFileError,
    )
    from socnav_stream.features import FEATURE_NAMES, analytic_metrics, compute_features
    from socnav_stream.spec import Trajectory, read_trajectory, write_trajectory


def __getattr__(name: str) -> Any:
    """Import a public name's module on first access and cache the name here."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'socnav_stream' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})
