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


class ControlDesignError(RatingsError):
    """A control-design JSON file is malformed or inconsistent (duplicate positions, dangling repeats...)."""


class MissingDependencyError(SocnavError):
    """An optional analysis dependency (scikit-learn, matplotlib) is not installed."""


class OutputNotEmptyError(SocnavError):
    """The output directory already holds files and overwriting was not requested."""


class DatasetError(SocnavError):
    """A trajectories/labelled dataset directory cannot be used (missing, unreadable variants file...)."""


class ModelError(SocnavError):
    """A model file is missing, unreadable, or does not match this package's feature pipeline."""


class Rejection(SocnavError):
    """Why a wire payload was refused: the internal validation signal of `wire.codec.decode`.

    field: location of the offending value ("" for the whole message).
    reason: one line saying what is wrong.
    kind: the `ErrorRecord.kind` it is reported as ("invalid", "oversize", ...).
    """

    def __init__(self, field: str, reason: str, kind: str = "invalid") -> None:
        super().__init__(field, reason, kind)
        self.field, self.reason, self.kind = field, reason, kind

    def __str__(self) -> str:
        return f"{self.field}: {self.reason}" if self.field else self.reason


class Untranslatable(SocnavError, TypeError):
    """A wire model uses something `wire.codec.fast_struct` cannot express exactly (that model then has no
    compiled decoding shortcut; the pydantic model decodes it)."""


class BusError(SocnavError):
    """The Zenoh session could not be opened or configured, or a key expression is invalid."""


class InvalidId(SocnavError, ValueError):
    """A fleet, robot, episode or model id is not safe for a key segment or an archive file name."""


class ArchiveError(SocnavError):
    """The episode archive refused an operation (a value MCAP cannot hold, an unwritable root...).
    `field` names the offending parameter or sample field when there is one."""

    def __init__(self, message: str, field: str = "") -> None:
        super().__init__(message)
        self.field = field


class CatalogueError(SocnavError):
    """The episode catalogue cannot be opened (bad URL, unreachable server, newer schema) or a catalogue
    command was given something it cannot use (unknown episode, bad size or time)."""


class ExporterError(SocnavError):
    """An exporter cannot start as configured (bad key expression, missing package, locked directory...)."""


class SceneError(SocnavError):
    """A scene cannot be drawn or viewed: an optional package is missing (the `render` extra, `foxglove-sdk`),
    an output format is unknown, or the episode has no frames."""


class UsageError(SocnavError):
    """The command line asks for something impossible (a missing input file, a missing option): exit 2."""

    exit_code = 2


class NothingReceivedError(SocnavError):
    """A whole `simulate`/`replay` run reached no aggregator (no router, wrong --connect or --fleet/--keys)."""


class RatingAppError(RatingsError):
    """The rating app cannot do what was asked: nothing to rate, a position that is not open, a bad
    control design or an unusable option of `socnav rate` / `socnav rescore`."""
