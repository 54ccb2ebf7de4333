"""Errors of the rating tools: they live in `socnav_stream.errors` (one hierarchy); re-exported here."""

from __future__ import annotations

from socnav_stream.errors import ControlDesignError, DatasetError, MissingDependencyError, OutputNotEmptyError

__all__ = ["ControlDesignError", "DatasetError", "MissingDependencyError", "OutputNotEmptyError"]
