"""socnav-stream: record, archive and score social robot navigation in real time.

The public surface is small: read and write SocNav trajectories (`read_trajectory`, `Trajectory`),
compute SN26 features and analytic metrics (`compute_features`, `analytic_metrics`) and resolve
contexts (`load_table`). Streaming, scoring and training live in their own sub-packages.
"""

__version__ = "0.1.0"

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
