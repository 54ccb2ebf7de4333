"""File validation for `socnav validate`: every problem with its location, never a traceback."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Literal

from socnav_stream.errors import UnreadableFileError
from socnav_stream.spec.issues import Issue
from socnav_stream.spec.reading import load_json, parse_trajectory, summarise
from socnav_stream.spec.trajectory import Trajectory

Status = Literal["valid", "invalid", "unreadable"]
EXIT_CODES = {"valid": 0, "invalid": 1, "unreadable": 2}


@dataclass
class FileReport:
    path: str
    status: Status
    issues: list[Issue] = field(default_factory=list)
    trajectory: Trajectory | None = None

    @property
    def errors(self) -> list[Issue]:
        return [i for i in self.issues if i.severity == "error"]

    @property
    def warnings(self) -> list[Issue]:
        return [i for i in self.issues if i.severity == "warning"]

    def strict_status(self) -> Status:
        return "invalid" if self.status == "valid" and self.warnings else self.status

    def as_dict(self, strict: bool = False) -> dict[str, Any]:
        return {
            "path": self.path,
            "status": self.strict_status() if strict else self.status,
            "frames": len(self.trajectory.sequence) if self.trajectory else None,
            "issues": [i.as_dict() for i in self.issues],
        }


def validate_file(path: str | os.PathLike[str], strict: bool = False, data: Any = None) -> FileReport:
    """Validate one file; `strict` adds the checks of `--strict` (a missing or empty `grid`, which the
    format's own JSON Schema requires); `data`: the already decoded document (e.g. an MCAP's trajectory)
    instead of reading `path`."""
    name = os.fspath(path)
    try:
        raw = load_json(path) if data is None else data
    except UnreadableFileError as exc:
        reason = str(exc).removeprefix(f"{name}: ")
        return FileReport(name, "unreadable", [Issue("error", "(file)", reason)])
    try:
        traj, issues = parse_trajectory(raw, copy_input=False)
    except RecursionError:
        return FileReport(name, "unreadable", [Issue("error", "(file)", "nested too deeply")])
    found = summarise(issues)
    if strict and isinstance(raw, dict) and not raw.get("grid"):
        found.append(Issue("warning", "grid", "missing or empty: the dataset format's JSON Schema requires an "
                                              "occupancy grid (socnav_stream.scene.grid.with_grid adds one)"))
    return FileReport(name, "valid" if traj is not None else "invalid", found, traj)
