"""Encoding and strict decoding of wire messages, with rejections that name the field and the reason."""

from __future__ import annotations

from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from socnav_stream.errors import Rejection
from socnav_stream.spec.issues import from_validation_error

__all__ = ["MAX_MESSAGE_BYTES", "Rejection", "decode", "encode", "to_dict"]

M = TypeVar("M", bound=BaseModel)
MAX_MESSAGE_BYTES = 1 << 20  # samples are small; anything bigger is refused before parsing


def encode(msg: BaseModel) -> bytes:
    return msg.model_dump_json(exclude_none=True).encode()


def decode(model: type[M], payload: bytes, max_bytes: int = MAX_MESSAGE_BYTES) -> M:
    """Parse `payload` as `model`, raising `Rejection` (never anything else) on any problem."""
    if len(payload) > max_bytes:
        raise Rejection("", f"message of {len(payload)} bytes exceeds the {max_bytes}-byte limit", "oversize")
    try:
        return model.model_validate_json(payload)
    except ValidationError as exc:
        errors = exc.errors(include_url=False)
        first = errors[0]
        if first["type"] == "json_invalid":
            raise Rejection("", f"not JSON ({first['msg'].removeprefix('Invalid JSON: ')})") from None
        if first["type"] in ("model_type", "model_attributes_type") and not first["loc"]:
            raise Rejection("", "expected a JSON object") from None
        issue = from_validation_error(exc)[0]
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise Rejection(issue.location, issue.message + more) from None
    except (RecursionError, ValueError) as exc:
        raise Rejection("", f"unreadable: {str(exc)[:120]}") from None


def to_dict(msg: BaseModel) -> dict[str, Any]:
    return msg.model_dump(mode="json", exclude_none=True)
