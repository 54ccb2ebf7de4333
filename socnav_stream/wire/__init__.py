"""The wire contract: key expressions, id rules, versioned messages and their strict codec."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from socnav_stream.wire import keys
from socnav_stream.wire.keys import InvalidId, check_id, is_id

if TYPE_CHECKING:  # imported on first use (pydantic models): `wire.keys` alone stays cheap
    from socnav_stream.wire.codec import MAX_MESSAGE_BYTES, Rejection, decode, encode, to_dict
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

_CODEC = ("MAX_MESSAGE_BYTES", "Rejection", "decode", "encode", "to_dict")
_MESSAGES = ("ALL_MESSAGES", "STREAM_MODELS", "ArchivePaths", "Environment", "EpisodeClosed", "EpisodeControl",
             "ErrorRecord", "HumansSample", "ObjectsSample", "RobotSample", "ScoreResult", "ServiceStatus",
             "ShapeMsg", "Task")
_LAZY = dict.fromkeys(_CODEC, "codec") | dict.fromkeys(_MESSAGES, "messages")


def __getattr__(name: str) -> Any:
    """Import `codec`/`messages` (pydantic) on first access of one of their names or of the module."""
    module = _LAZY.get(name) or (name if name in ("codec", "messages") else None)
    if module is None:
        raise AttributeError(f"module 'socnav_stream.wire' has no attribute {name!r}")
    mod = importlib.import_module(f"socnav_stream.wire.{module}")
    value = mod if module == name else getattr(mod, name)
    globals()[name] = value
    return value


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
