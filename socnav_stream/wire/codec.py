"""Encoding and strict decoding of wire messages, with rejections that name the field and the reason.

`decode(model, payload)` validates with the pydantic model: the contract, and the only source of error
messages. `decode_stream(stream, payload)` is the aggregator's per-sample shortcut for the high-rate
streams (robot, humans, objects): a msgspec decoder compiled at import from the same pydantic models
(`fast_struct`: the fields, defaults, literals, bounds and length limits of the model, translated), which
returns a msgspec Struct with the model's attribute names. The shortcut is at least as strict as the model
and accepts no unknown field; whenever it refuses (or a model uses anything the translation does not
know), the payload goes through `decode` instead, so every accepted payload has the values pydantic would
give and every rejection is pydantic's, field and reason included (tests/test_ingest_fastpath.py runs both
over the hostile and wire test corpora).
"""

from __future__ import annotations

import types
from typing import Annotated, Any, Literal, TypeVar, Union, get_args, get_origin

import annotated_types as at
import msgspec
from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo
from pydantic.functional_validators import BeforeValidator
from pydantic.types import Strict

from socnav_stream.errors import Rejection, Untranslatable
from socnav_stream.spec.issues import from_validation_error
from socnav_stream.wire import messages

__all__ = ["FAST_STREAMS", "MAX_MESSAGE_BYTES", "Rejection", "Untranslatable", "decode", "decode_stream", "encode",
           "fast_struct", "to_dict"]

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


# ----------------------------------------------------------------------------- the compiled shortcut

_STRUCTS: dict[type[BaseModel], type[msgspec.Struct]] = {}
_BOUNDS = {at.Ge: "ge", at.Gt: "gt", at.Le: "le", at.Lt: "lt", at.MaxLen: "max_length", at.MinLen: "min_length"}


def _meta(metadata: list[Any]) -> dict[str, Any]:
    """msgspec.Meta keywords for pydantic field metadata (Strict and allow_inf_nan=False need none: msgspec
    refuses strings and booleans for numbers, floats for integers, and never yields a non-finite float)."""
    out: dict[str, Any] = {}
    for m in metadata:
        name = _BOUNDS.get(type(m))
        if name is not None:
            out[name] = getattr(m, name)
        elif isinstance(m, Strict) and m.strict:
            continue
        elif type(m).__name__ == "_PydanticGeneralMetadata" and set(vars(m)) <= {"allow_inf_nan", "strict"}:
            if getattr(m, "allow_inf_nan", False) or getattr(m, "strict", True) is False:
                raise Untranslatable(f"unsupported field setting {m!r}")
        else:
            raise Untranslatable(f"unsupported field metadata {m!r}")
    return out


def _type(tp: Any, metadata: list[Any] | None = None) -> Any:
    """The msgspec type for one pydantic annotation (with its field metadata)."""
    meta = _meta(metadata or [])
    origin = get_origin(tp)
    if origin is Annotated:
        base, *extra = get_args(tp)
        inner: list[Any] = []
        for e in extra:
            inner.extend(e.metadata if isinstance(e, FieldInfo) else [e])
        return _wrap(_type(base, inner), meta)
    if origin in (Union, types.UnionType):
        return _wrap(Union[tuple(_type(a) for a in get_args(tp))], meta)  # noqa: UP007
    if origin is Literal:
        if not all(type(a) in (str, int) for a in get_args(tp)):
            raise Untranslatable(f"unsupported literal {tp!r}")
        return _wrap(tp, meta)
    if origin is list:
        return _wrap(list[_type(get_args(tp)[0])], meta)  # type: ignore[misc]
    if origin is tuple:
        args = get_args(tp)
        if Ellipsis in args:
            raise Untranslatable(f"unsupported tuple {tp!r}")
        return _wrap(tuple[tuple(_type(a) for a in args)], meta)
    if tp in (float, int, str) or tp is type(None):
        return _wrap(tp, meta)
    if isinstance(tp, type) and issubclass(tp, BaseModel):
        return _wrap(fast_struct(tp), meta)
    raise Untranslatable(f"unsupported type {tp!r}")


def _wrap(tp: Any, meta: dict[str, Any]) -> Any:
    return Annotated[tp, msgspec.Meta(**meta)] if meta else tp


def _version_validator(metadata: list[Any]) -> bool:
    """Whether the only non-constraint metadata is the wire version's own strict check (a Literal[1] that
    refuses 1.0 and true: exactly what msgspec's Literal[1] does)."""
    validators = [m for m in metadata if isinstance(m, BeforeValidator)]
    return len(validators) == 1 and validators[0].func is messages._strict_version


def fast_struct(model: type[BaseModel]) -> type[msgspec.Struct]:
    """The msgspec Struct equivalent to `model` (same field names, defaults, types and rules); unknown fields
    are refused, so the caller falls back to the model for them. Raises `Untranslatable` for anything else
    than strict/ignore-extra models of floats, ints, strings, literals, optionals, lists, fixed tuples and
    nested models with bound and length constraints, without validators or aliases."""
    done = _STRUCTS.get(model)
    if done is not None:
        return done
    cfg = model.model_config
    decorators = model.__pydantic_decorators__
    if any((decorators.validators, decorators.field_validators, decorators.root_validators,
            decorators.model_validators, decorators.field_serializers, decorators.model_serializers)):
        raise Untranslatable(f"{model.__name__} has validators")
    if not cfg.get("strict") or cfg.get("extra", "ignore") not in ("ignore", "forbid"):
        raise Untranslatable(f"{model.__name__} is not a strict model ignoring or forbidding extra fields")
    fields: list[tuple[str, Any, Any]] = []
    for name, f in model.model_fields.items():
        if f.alias not in (None, name) or f.validation_alias not in (None, name):
            raise Untranslatable(f"{model.__name__}.{name} has an alias")
        metadata = list(f.metadata)
        if name == "v" and _version_validator(metadata):
            metadata = [m for m in metadata if not isinstance(m, BeforeValidator)]
        tp = _type(f.annotation, metadata)
        if f.is_required():
            fields.append((name, tp, msgspec.NODEFAULT))
        elif f.default_factory is not None:
            fields.append((name, tp, msgspec.field(default_factory=f.default_factory)))  # type: ignore[arg-type]
        else:
            fields.append((name, tp, f.default))
    required = [(n, t) for n, t, d in fields if d is msgspec.NODEFAULT]
    optional = [(n, t, d) for n, t, d in fields if d is not msgspec.NODEFAULT]
    struct = msgspec.defstruct(f"Fast{model.__name__}", [*required, *optional], forbid_unknown_fields=True,
                               gc=False, module=__name__)
    _STRUCTS[model] = struct
    return struct


def _decoders() -> dict[str, tuple[type[BaseModel], msgspec.json.Decoder[Any] | None]]:
    out: dict[str, tuple[type[BaseModel], msgspec.json.Decoder[Any] | None]] = {}
    for stream, model in messages.STREAM_MODELS.items():
        dec = None
        if stream in ("robot", "humans", "objects"):  # the high-rate streams (task/env/episode are rare)
            try:
                dec = msgspec.json.Decoder(fast_struct(model))
            except Untranslatable:
                dec = None
        out[stream] = (model, dec)
    return out


_DECODERS = _decoders()
FAST_STREAMS = frozenset(s for s, (_, d) in _DECODERS.items() if d is not None)
"""Streams that have the compiled shortcut."""
_FAST_ERRORS = (msgspec.DecodeError, msgspec.ValidationError)


def decode_stream(stream: str, payload: bytes, max_bytes: int = MAX_MESSAGE_BYTES) -> Any:
    """Decode a producer sample of `stream` (a key of `messages.STREAM_MODELS`): for robot, humans and
    objects a msgspec Struct with the model's fields when the shortcut accepts it, otherwise (and for the
    other streams) `decode(model, payload, max_bytes)`: the pydantic model or its `Rejection`."""
    model, dec = _DECODERS[stream]
    if dec is not None and len(payload) <= max_bytes:
        try:
            return dec.decode(payload)
        except _FAST_ERRORS:
            pass
    return decode(model, payload, max_bytes)
