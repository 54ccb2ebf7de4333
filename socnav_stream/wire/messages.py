"""Versioned wire messages (JSON over Zenoh). Timestamps `t` are float seconds in the producer's clock;
the aggregator records its own receive time beside every sample.

Validation is strict (no "1.5" strings, no booleans for numbers, finite numbers only) and bounded (list
and string sizes), because samples come from the network. Unknown fields are ignored on the wire; the
raw bytes are archived as received anyway.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field

VERSION = 1
Num = Annotated[float, Field(allow_inf_nan=False, strict=True)]
Time = Annotated[float, Field(allow_inf_nan=False, strict=True, ge=-1e12, le=1e12)]
Text = Annotated[str, Field(max_length=2000)]
Name = Annotated[str, Field(max_length=200)]
MAX_PEOPLE = 500
MAX_OBJECTS = 500
MAX_WALLS = 5000


def _strict_version(value: Any) -> Any:
    """The version is the JSON integer 1: `1.0` and `true` are refused (Literal[1] alone accepts both)."""
    if type(value) is not int:
        raise ValueError(f"version must be the integer {VERSION}, not {type(value).__name__} {value!r}")
    return value


class _Wire(BaseModel):
    model_config = ConfigDict(extra="ignore", allow_inf_nan=False, strict=True)
    v: Annotated[Literal[1], BeforeValidator(_strict_version)] = VERSION


Seq = Annotated[int, Field(strict=True, ge=0, le=2**62)]


class ShapeMsg(BaseModel):
    model_config = ConfigDict(extra="ignore", strict=True)
    type: Literal["circle", "rectangle"]
    width: Annotated[float, Field(allow_inf_nan=False, gt=0, le=100)]
    length: Annotated[float, Field(allow_inf_nan=False, gt=0, le=100)]


class RobotSample(_Wire):
    """Robot pose (and optionally twist) at time t; one per control tick."""

    t: Time
    seq: Seq | None = None  # per-stream counter from the producer: gaps reveal lost samples
    x: Num
    y: Num
    angle: Num
    speed_x: Num = 0.0
    speed_y: Num = 0.0
    speed_a: Num = 0.0
    shape: ShapeMsg | None = None
    drive: Literal["differential", "omnidirectional", "ackerman", "biomimetic"] | None = None


class PersonMsg(BaseModel):
    model_config = ConfigDict(extra="ignore", strict=True)
    id: Annotated[int, Field(strict=True, ge=-(2**53), le=2**53)]
    x: Num
    y: Num
    angle: Num
    keypoints: Annotated[list[tuple[Num, Num, Num]], Field(max_length=18)] | None = None


class HumansSample(_Wire):
    t: Time
    seq: Seq | None = None  # per-stream counter from the producer: gaps reveal lost samples
    people: Annotated[list[PersonMsg], Field(max_length=MAX_PEOPLE)]


class ObjectMsg(BaseModel):
    model_config = ConfigDict(extra="ignore", strict=True)
    id: Annotated[int, Field(strict=True, ge=-(2**53), le=2**53)]
    type: Name
    x: Num
    y: Num
    angle: Num
    shape: ShapeMsg


class ObjectsSample(_Wire):
    t: Time
    seq: Seq | None = None  # per-stream counter from the producer: gaps reveal lost samples
    objects: Annotated[list[ObjectMsg], Field(max_length=MAX_OBJECTS)]


class Task(_Wire):
    """A task (goal) for the robot. A new task_id (or a new type/context without ids) opens a new episode;
    the same task_id with a new goal pose is a moving goal within the episode."""

    t: Time
    seq: Seq | None = None  # per-stream counter: a gap in control streams flags the episode
    task_id: Name | None = None
    type: Literal["go-to", "guide-to", "follow", "interact-with"] = "go-to"
    x: Num
    y: Num
    angle: Num = 0.0
    pos_threshold: Annotated[float, Field(allow_inf_nan=False, ge=0, le=100)] = 0.3
    angle_threshold: Annotated[float, Field(allow_inf_nan=False, ge=0, le=10)] = 3.2
    human: Annotated[int, Field(strict=True)] | None = None
    context: Text | None = None
    context_values: Annotated[list[Annotated[float, Field(ge=0, le=100, allow_inf_nan=False)]],
                              Field(min_length=10, max_length=10)] | None = None


class Environment(_Wire):
    """Static surroundings; latched (republished to late joiners by the producer's queryable)."""

    t: Time
    seq: Seq | None = None  # per-stream counter: a gap in control streams flags the episode
    walls: Annotated[list[tuple[Num, Num, Num, Num]], Field(max_length=MAX_WALLS)] = Field(default_factory=list)
    grid: dict[str, Any] | None = None
    area_semantics: Name | None = None


class EpisodeControl(_Wire):
    t: Time
    seq: Seq | None = None  # per-stream counter: a gap in control streams flags the episode
    action: Literal["start", "end", "abort"]
    reason: Name | None = None
    episode: Annotated[str, Field(max_length=64)] | None = None  # a producer-chosen episode id (validated)


class ArchivePaths(BaseModel):
    mcap: str
    trajectory: str


class EpisodeClosed(_Wire):
    """Announcement of a closed, archived episode. `trajectory` carries the SocNav JSON inline unless it is
    larger than the aggregator's inline limit; then query `.../episodes/<episode>/trajectory`."""

    fleet: str
    robot: str
    episode: str
    reason: str
    t_start: float
    t_end: float
    frames: int
    samples: dict[str, int]
    late_samples: int = 0
    rejected_samples: int = 0
    lost_samples: int = 0
    task: dict[str, Any] | None = None
    context: str | None = None
    context_values: list[float] | None = None
    archive: ArchivePaths | None = None
    aggregator: str = ""
    closed_at: float = 0.0  # aggregator wall clock, s since the epoch
    trajectory: dict[str, Any] | None = None


class ScoreResult(_Wire):
    fleet: str
    robot: str
    episode: str
    model_id: str
    flavour: str
    training_data: str
    feature_mode: str
    score: float | None = None
    error: str | None = None
    steps: int = 0
    context: dict[str, Any] | None = None
    metrics: dict[str, float | None] = Field(default_factory=dict)
    reason: str = ""
    closed_at: float = 0.0
    scored_at: float = 0.0
    worker: str = ""
    timings_ms: dict[str, float] = Field(default_factory=dict)
    provisional: bool = False  # True: a score of an open episode so far (never recorded as its score)
    frames: int = 0  # provisional: raw frames of the episode it covers

    def identity(self) -> tuple[str, str, str, str]:
        return (self.fleet, self.robot, self.episode, self.model_id)


class EpisodeFrames(_Wire):
    """Frames of an open episode, final (older than the reorder window), for provisional scoring: frames
    `start`..`start + len(sequence) - 1` of the trajectory in the dataset frame format, with the current walls
    and context. Published by the aggregator on `.../episodes/<episode>/frames` every provisional interval."""

    fleet: str
    robot: str
    episode: str
    start: int = Field(ge=0)
    sequence: list[dict[str, Any]]
    walls: list[list[float]] = Field(default_factory=list)
    context: str | None = None
    context_values: list[float] | None = None
    aggregator: str = ""
    sent_at: float = 0.0  # aggregator wall clock


class ErrorRecord(_Wire):
    """A rejected (or lost, late, throttled) sample: which robot, which key, which field, and why."""

    fleet: str | None = None
    robot: str | None = None
    key: str
    kind: Literal["invalid", "oversize", "rate-limit", "queue-full", "late", "bad-key", "scoring", "internal",
                  "lost", "clock", "budget", "episode-rejected", "suppressed", "queue-dropped", "model"]
    field: str = ""
    reason: str
    sample_t: float | None = None
    received_at: float = 0.0
    source: str = ""


class ServiceStatus(_Wire):
    role: str
    id: str
    t: float
    queue_depth: int = 0
    queue_capacity: int = 0
    open_episodes: dict[str, str] = Field(default_factory=dict)
    counters: dict[str, int] = Field(default_factory=dict)
    lag_s: float | None = None
    shard: str | None = None
    keys: str | None = None
    model: str | None = None  # a worker's active model id


STREAM_MODELS: dict[str, type[_Wire]] = {
    "robot": RobotSample,
    "humans": HumansSample,
    "objects": ObjectsSample,
    "task": Task,
    "env": Environment,
    "episode": EpisodeControl,
}

ALL_MESSAGES: dict[str, type[BaseModel]] = {
    "robot-sample": RobotSample,
    "humans-sample": HumansSample,
    "objects-sample": ObjectsSample,
    "task": Task,
    "environment": Environment,
    "episode-control": EpisodeControl,
    "episode-closed": EpisodeClosed,
    "score-result": ScoreResult,
    "episode-frames": EpisodeFrames,
    "error-record": ErrorRecord,
    "service-status": ServiceStatus,
}
