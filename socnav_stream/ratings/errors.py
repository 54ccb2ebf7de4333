"""Errors of the rating tools. They extend the project's hierarchy so the CLI prints them as one line."""

from __future__ import annotations

from socnav_stream.errors import RatingsError, SocnavError


class ControlDesignError(RatingsError):
    """A control-design JSON file is malformed or inconsistent (duplicate positions, dangling repeats...)."""


class MissingDependencyError(SocnavError):
    """An optional analysis dependency (scikit-learn, matplotlib) is not installed."""


class OutputNotEmptyError(SocnavError):
    """The output directory already holds files and overwriting was not requested."""


class DatasetError(SocnavError):
    """A trajectories/labelled dataset directory cannot be used (missing, unreadable variants file...)."""
