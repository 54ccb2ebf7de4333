"""The exception hierarchy: every error a user can cause is a `SocnavError` with a one-line message."""

from __future__ import annotations


class SocnavError(Exception):
    """Base class. The CLI prints `str(err)` as one line and exits non-zero, without a traceback."""

    exit_code = 1


class TrajectoryError(SocnavError):
    """A trajectory file is unreadable or violates the SocNav format (§A of the spec)."""


class UnreadableFileError(TrajectoryError):
    """The file cannot be read or parsed as JSON at all (exit status 2 in `socnav validate`)."""

    exit_code = 2


class EpisodeRejected(SocnavError):
    """A readable trajectory cannot be turned into features (too few steps, duplicate final timestamp...)."""


class ContextError(SocnavError):
    """A context cannot be resolved to its 10 quantised values."""


class UnknownContextError(ContextError):
    """A context string is not in the table; the message lists the nearest known strings."""

    def __init__(self, context: str, nearest: list[str]) -> None:
        self.context = context
        self.nearest = nearest
        shown = "; ".join(repr(s) for s in nearest) or "none (the table is empty)"
        super().__init__(f"unknown context {context!r}; nearest known contexts: {shown}")


class ContextTableError(ContextError):
    """A context table file is malformed (bad header, duplicate key, value out of range...)."""


class LLMConfigError(ContextError):
    """The LLM quantiser lacks a base URL or model name, or the base URL is not http(s)."""


class LLMQuantisationError(ContextError):
    """An LLM gave no acceptable answer (a bare integer 0–100) for one variable of one context."""

    def __init__(self, context: str, variable: str, attempts: int, last: str) -> None:
        self.context = context
        self.variable = variable
        self.attempts = attempts
        self.last = last
        super().__init__(f"LLM quantisation of context {context!r} failed for variable {variable!r} "
                         f"after {attempts} attempt(s); last {last}")


class RatingsError(SocnavError):
    """A rater file cannot be parsed."""
