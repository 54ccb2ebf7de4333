"""The wire contract: key expressions, id rules, versioned messages and their strict codec."""

from socnav_stream.wire import keys
from socnav_stream.wire.codec import MAX_MESSAGE_BYTES, Rejection, decode, encode, to_dict
from socnav_stream.wire.keys import InvalidId, check_id, is_id
from socnav_stream.wire.messages import (
    ALL_MESSAGES,
    STREAM_MODELS,
    ArchivePaths,
    Environment,
    EpisodeClosed,
    EpisodeControl,
    ErrorRecord,
    HumansSample,
    ObjectsSample,
    RobotSample,
    ScoreResult,
    ServiceStatus,
    ShapeMsg,
    Task,
)

__all__ = [
    "ALL_MESSAGES",
    "MAX_MESSAGE_BYTES",
    "STREAM_MODELS",
    "ArchivePaths",
    "Environment",
    "EpisodeClosed",
    "EpisodeControl",
    "ErrorRecord",
    "HumansSample",
    "InvalidId",
    "ObjectsSample",
    "Rejection",
    "RobotSample",
    "ScoreResult",
    "ServiceStatus",
    "ShapeMsg",
    "Task",
    "check_id",
    "decode",
    "encode",
    "is_id",
    "keys",
    "to_dict",
]
