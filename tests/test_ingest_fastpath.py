"""The aggregator's ingest shortcuts give exactly what the contract paths give.

* `wire.codec.decode_stream` (msgspec Structs compiled from the pydantic models) against `wire.codec.decode`
  (the pydantic models): on the hostile corpus of tests/test_hostile_input.py, the wire test cases and hand-made
  edge cases, both accept with identical values (types and float bits) or both refuse with the same field,
  reason and kind.
* The packed `EpisodeBuilder` storage: frames of samples decoded either way are the same, with ids up to 2^53,
  keypoints, objects, shapes, drives, ties, late and stale samples.
"""

from __future__ import annotations

import json
import math
import struct
from typing import Any

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, Field, field_validator
from test_hostile_input import VALID, json_value, payloads

from socnav_stream.aggregator.assembly import EpisodeBuilder, Rules
from socnav_stream.errors import Rejection
from socnav_stream.wire import codec
from socnav_stream.wire.codec import FAST_STREAMS, Untranslatable, decode, decode_stream, fast_struct
from socnav_stream.wire.messages import STREAM_MODELS, HumansSample, ObjectsSample, RobotSample, ShapeMsg

HOT = ("robot", "humans", "objects")


def _plain(value: Any) -> Any:
    """Comparable form of a decoded value: containers as lists/dicts, floats by their bits, type names kept."""
    if isinstance(value, BaseModel):
        return {k: _plain(getattr(value, k)) for k in type(value).model_fields}
    if isinstance(value, msgspec.Struct):
        return {k: _plain(getattr(value, k)) for k in value.__struct_fields__}
    if isinstance(value, (list, tuple)):
        return [type(value).__name__, [_plain(v) for v in value]]
    if isinstance(value, float):
        return ("float", struct.pack("<d", value).hex())
    return (type(value).__name__, value)


def outcome(fn: Any, *args: Any) -> tuple[str, Any]:
    try:
        return "ok", _plain(fn(*args))
    except Rejection as rej:
        return "rejected", (rej.field, rej.reason, rej.kind)


def assert_same(stream: str, payload: bytes, max_bytes: int = codec.MAX_MESSAGE_BYTES) -> str:
    """Both paths agree on `payload`; returns "ok" or "rejected"."""
    want = outcome(decode, STREAM_MODELS[stream], payload, max_bytes)
    got = outcome(decode_stream, stream, payload, max_bytes)
    assert got == want, (stream, payload[:200])
    return want[0]


EDGE = [  # (stream, body): JSON text, so that duplicates, literals and odd numbers reach the parsers as written
    ("robot", '{"t":1,"x":1,"y":2,"angle":3}'),
    ("robot", '{"v":1,"t":1000.0100,"seq":12,"x":0.0120,"y":0.5,"angle":0.0,"speed_x":0.5,"speed_y":0.0,'
              '"speed_a":0.1}'),
    ("robot", '{"t":1,"x":-0.0,"y":-0,"angle":1E5,"speed_x":1e-400,"speed_y":2.5e-324,'
              '"speed_a":1.7976931348623157e308}'),
    ("robot", '{"t":1,"x":1000000000000000000000000000000000,"y":123456789012345678901,"angle":3}'),
    ("robot", '{"t":1,"x":1' + "0" * 400 + ',"y":2,"angle":3}'),
    ("robot", '{"t":1,"x":1' + "0" * 5000 + ',"y":2,"angle":3}'),
    ("robot", '{"t":1,"x":1,"x":2,"y":2,"angle":3}'),
    ("robot", '{"t":1,"x":"a","x":2,"y":2,"angle":3}'),
    ("robot", '{"t":1,"x":2,"x":"a","y":2,"angle":3}'),
    ("robot", '{"t":1,"x":NaN,"y":2,"angle":3}'),
    ("robot", '{"t":1,"x":Infinity,"y":2,"angle":3}'),
    ("robot", '{"t":1,"x":-Infinity,"y":2,"angle":3}'),
    ("robot", '{"t":1,"x":1e400,"y":2,"angle":3}'),
    ("robot", '{"t":1,"x":true,"y":2,"angle":3}'),
    ("robot", '{"t":1,"x":"1.5","y":2,"angle":3}'),
    ("robot", '{"t":1,"x":null,"y":2,"angle":3}'),
    ("robot", '{"t":1,"y":2,"angle":3}'),
    ("robot", '{"t":1e12,"x":0,"y":0,"angle":0}'),
    ("robot", '{"t":1.0000000000001e12,"x":0,"y":0,"angle":0}'),
    ("robot", '{"t":-1e12,"x":0,"y":0,"angle":0}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"seq":1.0}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"seq":-1}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"seq":-0}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"seq":4611686018427387904}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"seq":4611686018427387905}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"seq":true}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"seq":null}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"v":1}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"v":1.0}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"v":true}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"v":2}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"v":"1"}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"junk":[[[[[[1]]]]]],"more":{"a":null}}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"junk":' + "[" * 300 + "]" * 300 + "}"),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"junk":"\\ud800"}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"\\u0078":5}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"shape":{"type":"circle","width":0.5,"length":0.5}}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"shape":{"type":"rectangle","width":100,"length":1e-300}}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"shape":{"type":"rectangle","width":100.0000001,"length":1}}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"shape":{"type":"circle","width":0,"length":1}}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"shape":{"type":"hexagon","width":1,"length":1}}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"shape":{"type":"circle","width":1,"length":1,"type":"rectangle"}}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"shape":{"type":"circle","width":1,"length":1,"extra":1}}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"shape":{"type":"circle","width":1}}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"shape":null,"drive":null}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"drive":"ackerman"}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"drive":"Ackerman"}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,"drive":"\\u0061ckerman"}'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0} '),
    ("robot", ' {"t":1,"x":0,"y":0,"angle":0}\n'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0} x'),
    ("robot", '{"t":1,"x":0,"y":0,"angle":0,}'),
    ("robot", '{"t":1,"x":01,"y":0,"angle":0}'),
    ("robot", '{"t":1,"x":1.,"y":0,"angle":0}'),
    ("robot", '{"t":1,"x":.5,"y":0,"angle":0}'),
    ("robot", '[]'), ("robot", '"robot"'), ("robot", 'null'), ("robot", ''), ("robot", '{'),
    ("humans", '{"t":1,"people":[]}'),
    ("humans", '{"t":1,"people":[{"id":9007199254740992,"x":1,"y":2,"angle":3},'
               '{"id":-9007199254740992,"x":1,"y":2,"angle":3}]}'),
    ("humans", '{"t":1,"people":[{"id":9007199254740993,"x":1,"y":2,"angle":3}]}'),
    ("humans", '{"t":1,"people":[{"id":1.0,"x":1,"y":2,"angle":3}]}'),
    ("humans", '{"t":1,"people":[{"id":1,"x":1,"y":2,"angle":3,"keypoints":[[1,2,3],[4.5,5,6e-5]]}]}'),
    ("humans", '{"t":1,"people":[{"id":1,"x":1,"y":2,"angle":3,"keypoints":[]}]}'),
    ("humans", '{"t":1,"people":[{"id":1,"x":1,"y":2,"angle":3,"keypoints":null}]}'),
    ("humans", '{"t":1,"people":[{"id":1,"x":1,"y":2,"angle":3,"keypoints":[[1,2]]}]}'),
    ("humans", '{"t":1,"people":[{"id":1,"x":1,"y":2,"angle":3,"keypoints":[[1,2,3,4]]}]}'),
    ("humans", '{"t":1,"people":[{"id":1,"x":1,"y":2,"angle":3,"keypoints":' + json.dumps([[0, 0, 0]] * 18) + '}]}'),
    ("humans", '{"t":1,"people":[{"id":1,"x":1,"y":2,"angle":3,"keypoints":' + json.dumps([[0, 0, 0]] * 19) + '}]}'),
    ("humans", '{"t":1,"people":' + json.dumps([{"id": i, "x": 0, "y": 0, "angle": 0} for i in range(500)]) + '}'),
    ("humans", '{"t":1,"people":' + json.dumps([{"id": i, "x": 0, "y": 0, "angle": 0} for i in range(501)]) + '}'),
    ("humans", '{"t":1,"people":[{"id":1,"x":1,"y":2,"angle":3,"name":"bob"}]}'),
    ("humans", '{"t":1,"people":{"id":1}}'),
    ("humans", '{"t":1}'),
    ("objects", '{"t":1,"objects":[{"id":1,"type":"' + "é" * 200 + '","x":0,"y":0,"angle":0,'
                '"shape":{"type":"circle","width":0.4,"length":0.4}}]}'),
    ("objects", '{"t":1,"objects":[{"id":1,"type":"' + "é" * 201 + '","x":0,"y":0,"angle":0,'
                '"shape":{"type":"circle","width":0.4,"length":0.4}}]}'),
    ("objects", '{"t":1,"objects":[{"id":1,"type":"a\\u0000\\n","x":0,"y":0,"angle":0,'
                '"shape":{"type":"rectangle","width":0.4,"length":2}}]}'),
    ("objects", '{"t":1,"objects":[{"id":1,"type":"\\ud83d\\ude00","x":0,"y":0,"angle":0,'
                '"shape":{"type":"rectangle","width":0.4,"length":2}}]}'),
    ("objects", '{"t":1,"objects":[{"id":1,"type":"\\ud800","x":0,"y":0,"angle":0,'
                '"shape":{"type":"rectangle","width":0.4,"length":2}}]}'),
    ("objects", '{"t":1,"objects":[{"id":1,"type":7,"x":0,"y":0,"angle":0,'
                '"shape":{"type":"rectangle","width":0.4,"length":2}}]}'),
    ("objects", '{"t":1,"objects":[{"id":1,"type":"chair","x":0,"y":0,"angle":0}]}'),
]
RAW_EDGE = [  # not valid UTF-8 / not text at all
    ("robot", b'{"t":1,"x":0,"y":0,"angle":0,"drive":"\xff"}'),
    ("robot", b'{"t":1,"x":0,"y":0,"angle":0,"junk":"\xff"}'),
    ("objects", b'{"t":1,"objects":[{"id":1,"type":"\xc3\x28","x":0,"y":0,"angle":0,'
                b'"shape":{"type":"circle","width":0.4,"length":0.4}}]}'),
    ("robot", b'\xef\xbb\xbf{"t":1,"x":0,"y":0,"angle":0}'),
    ("robot", b"\xff"),
]


def test_the_hot_streams_have_the_shortcut_and_typical_samples_take_it():
    assert FAST_STREAMS == frozenset(HOT)
    for stream in HOT:
        msg = decode_stream(stream, json.dumps(VALID[stream]).encode())
        assert isinstance(msg, msgspec.Struct), stream  # the shortcut itself, not the fallback
    for stream in set(STREAM_MODELS) - set(HOT):  # control streams: always the pydantic model
        assert isinstance(decode_stream(stream, json.dumps(VALID[stream]).encode()), BaseModel)


@pytest.mark.parametrize("stream, body", EDGE)
def test_edge_cases_agree(stream, body):
    assert_same(stream, body.encode("utf-8", "surrogatepass"))


@pytest.mark.parametrize("stream, payload", RAW_EDGE)
def test_undecodable_bytes_agree(stream, payload):
    assert assert_same(stream, payload) == "rejected"


def test_size_limit_agrees_and_is_checked_first():
    body = json.dumps(VALID["robot"]).encode()
    assert assert_same("robot", body, max_bytes=len(body)) == "ok"
    assert assert_same("robot", body, max_bytes=len(body) - 1) == "rejected"
    assert outcome(decode_stream, "robot", body, len(body) - 1)[1][2] == "oversize"


def test_the_wire_tests_strict_cases_agree():  # tests/test_wire.py test_strict_decoding_names_the_field
    for payload in (b'{"t": 1, "x": "1.5", "y": 0, "angle": 0}', b'{"t": 1, "x": true, "y": 0, "angle": 0}',
                    b'{"t": 1, "x": 1e999, "y": 0, "angle": 0}', b'{"t": 1, "y": 0, "angle": 0}',
                    b'{"t": 1, "x": 0, "y": 0, "angle": 0, "shape": {"type": "hexagon", "width": 1, "length": 1}}',
                    b'{"t": 1, "x": 0, "y": 0, "angle": 0, "v": 2}', b"[]", b"\xff"):
        assert assert_same("robot", payload) == "rejected"


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(payloads)
def test_the_hostile_corpus_agrees(item):  # the payload strategy of tests/test_hostile_input.py
    stream, payload = item
    assert_same(stream, payload)


numbers = st.one_of(st.floats(allow_nan=False, allow_infinity=False), st.integers(-2**60, 2**60),
                    st.sampled_from([0, -0.0, 1e12, -1e12, 1e12 + 1, 2**53, 2**53 + 1, 2**62, 2**62 + 1, 0.5, 100.0]))
anything = st.one_of(numbers, json_value, st.sampled_from(["circle", "rectangle", "differential", "go", None, True]))


def _field(draw: Any, good: Any) -> Any:
    return draw(st.one_of(st.just(good), numbers, anything)) if draw(st.booleans()) else good


@st.composite
def near_valid(draw):
    """Valid samples of the hot streams with a few fields replaced by numbers or anything (mostly still valid)."""
    stream = draw(st.sampled_from(HOT))
    if stream == "robot":
        body = {"t": draw(numbers), "x": draw(numbers), "y": draw(numbers), "angle": draw(numbers),
                "seq": draw(st.one_of(st.none(), st.integers(0, 2**62), numbers))}
        if draw(st.booleans()):
            body["shape"] = {"type": draw(st.sampled_from(["circle", "rectangle", "x"])), "width": draw(numbers),
                             "length": draw(numbers)}
        if draw(st.booleans()):
            body["drive"] = draw(st.sampled_from(["differential", "omnidirectional", "ackerman", "biomimetic",
                                                  "walk", None]))
    elif stream == "humans":
        body = {"t": draw(numbers), "people": [
            {"id": draw(st.one_of(st.integers(-2**54, 2**54), numbers)), "x": draw(numbers), "y": draw(numbers),
             "angle": draw(numbers),
             **({"keypoints": draw(st.lists(st.lists(numbers, min_size=2, max_size=4), max_size=20))}
                if draw(st.booleans()) else {})}
            for _ in range(draw(st.integers(0, 4)))]}
    else:
        body = {"t": draw(numbers), "objects": [
            {"id": draw(st.integers(-2**54, 2**54)), "type": draw(st.text(max_size=210)), "x": draw(numbers),
             "y": draw(numbers), "angle": draw(numbers),
             "shape": {"type": draw(st.sampled_from(["circle", "rectangle"])), "width": draw(numbers),
                       "length": draw(numbers)}}
            for _ in range(draw(st.integers(0, 3)))]}
    for k in list(body):
        body[k] = _field(draw, body[k])
    if draw(st.integers(0, 9)) == 0:
        body[draw(st.sampled_from(["v", "extra", "seq"]))] = draw(anything)
    text = json.dumps(body, allow_nan=True)
    return stream, text.encode("utf-8", "surrogatepass")


@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(near_valid())
def test_near_valid_samples_agree(item):
    stream, payload = item
    assert_same(stream, payload)


def test_fast_struct_mirrors_the_model_fields_and_defaults():
    for model in (RobotSample, HumansSample, ObjectsSample, ShapeMsg):
        info = msgspec.inspect.type_info(fast_struct(model))
        fields = {f.name: f for f in info.fields}
        assert set(fields) == set(model.model_fields)
        assert info.forbid_unknown_fields  # unknown fields: the model decides (it ignores them)
        for name, f in model.model_fields.items():
            assert fields[name].required == f.is_required(), name
            if not f.is_required():
                assert fields[name].default == f.default, name


def test_models_the_translation_does_not_know_are_refused():
    class WithValidator(BaseModel):
        model_config = {"strict": True}
        x: float

        @field_validator("x")
        @classmethod
        def _positive(cls, v: float) -> float:
            return abs(v)

    class WithDict(BaseModel):
        model_config = {"strict": True}
        grid: dict[str, Any]

    class WithPattern(BaseModel):
        model_config = {"strict": True}
        name: str = Field(pattern="^a")

    class Lax(BaseModel):
        x: float

    for model in (WithValidator, WithDict, WithPattern, Lax):
        with pytest.raises(Untranslatable):
            fast_struct(model)


def _builder_frames(items: list[tuple[str, bytes]], fast: bool) -> list[dict[str, Any]]:
    b = EpisodeBuilder("f", "r", "e", Rules())
    for stream, payload in items:
        msg = decode_stream(stream, payload) if fast else decode(STREAM_MODELS[stream], payload)
        b.add(stream, msg)
    return b.frames()


def test_packed_builder_frames_are_the_same_either_way_and_keep_every_value():
    items = [("task", b'{"t":0,"task_id":"a","x":5,"y":6}'),
             ("humans", b'{"t":0.95,"people":[{"id":9007199254740992,"x":1,"y":2,"angle":3},'
                        b'{"id":-7,"x":-0.0,"y":1e-300,"angle":2,"keypoints":[[1,2,3],[4,5,6]]}]}'),
             ("objects", b'{"t":0.9,"objects":[{"id":3,"type":"chair","x":1,"y":1,"angle":0,'
                         b'"shape":{"type":"rectangle","width":0.4,"length":0.8}}]}'),
             ("robot", b'{"t":1.0,"x":0.1,"y":0.2,"angle":0.3,"speed_x":0.4,"speed_y":0.5,"speed_a":0.6,'
                       b'"shape":{"type":"rectangle","width":0.45,"length":0.7},"drive":"differential"}'),
             ("robot", b'{"t":1.1,"x":1,"y":2,"angle":3}'),
             ("robot", b'{"t":1.1,"x":7,"y":8,"angle":9}'),  # same time: the one received last
             ("robot", b'{"t":1.05,"x":4,"y":4,"angle":4}'),  # out of order, within the reorder window
             ("robot", b'{"t":2.0,"x":5,"y":5,"angle":5}'),  # people 1.05 s old: stale, none
             ("robot", b'{"t":0.1,"x":5,"y":5,"angle":5}')]  # late: not used
    fast, slow = _builder_frames(items, True), _builder_frames(items, False)
    assert json.dumps(fast) == json.dumps(slow)
    assert [f["timestamp"] for f in fast] == [1.0, 1.05, 1.1, 2.0]
    first = fast[0]
    assert first["robot"] == {"x": 0.1, "y": 0.2, "angle": 0.3, "speed_x": 0.4, "speed_y": 0.5, "speed_a": 0.6,
                              "shape": {"type": "rectangle", "width": 0.45, "length": 0.7}, "drive": "differential"}
    assert first["people"] == [{"id": 9007199254740992, "x": 1.0, "y": 2.0, "angle": 3.0},
                               {"id": -7, "x": -0.0, "y": 1e-300, "angle": 2.0,
                                "keypoints": [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]}]
    assert type(first["people"][0]["id"]) is int and math.copysign(1, first["people"][1]["x"]) == -1
    assert first["objects"] == [{"id": 3, "type": "chair", "x": 1.0, "y": 1.0, "angle": 0.0,
                                 "shape": {"type": "rectangle", "width": 0.4, "length": 0.8}}]
    assert fast[2]["robot"]["x"] == 7.0 and fast[2]["robot"]["shape"]["length"] == 0.7
    assert fast[3]["people"] == [] and fast[3]["goal"]["x"] == 5.0
    # provisional deltas built in pieces are the same frames
    b = EpisodeBuilder("f", "r", "e", Rules())
    for stream, payload in items:
        b.add(stream, decode_stream(stream, payload))
    pieces, pos, shape = [], 0, {"type": "circle", "width": 0.5, "length": 0.5}
    for cut in (1.04, 1.1, 1.5, math.inf):
        part, pos, shape = b.frames_from(pos, cut, shape)
        pieces += part
    assert json.dumps(pieces) == json.dumps(fast)


def test_give_up_all_releases_what_waits_behind_every_gap_in_order():
    from socnav_stream.bus.advanced import CausalOrder
    from socnav_stream.bus.service import Inbound

    def item(robot: str, counter: int) -> Inbound:
        return Inbound("sample", f"socnav/f/{robot}/robot", b"", 0.0, 0, (robot.encode().ljust(8, b"_"), counter))

    order = CausalOrder(hold=3.0, settle=0.0)
    first = order.arrange([item("a", 0), item("a", 1), item("b", 0)], now=0.0)
    assert [(i.key, i.extra[1]) for i in first] == [("socnav/f/a/robot", 0), ("socnav/f/a/robot", 1),
                                                     ("socnav/f/b/robot", 0)]
    assert order.arrange([item("a", 3), item("a", 4), item("b", 2), item("b", 1)], now=1.0)[0].extra[1] == 1
    assert order.waiting() == 2  # a: 3, 4 behind the gap at 2 (b: 2 was released after 1)
    assert [i.extra[1] for i in order.arrange([item("b", 3)], now=1.1)] == [3]  # in order: at once
    out = order.give_up_all(now=1.2)
    assert [(i.key, i.extra[1]) for i in out] == [("socnav/f/a/robot", 3), ("socnav/f/a/robot", 4)]
    assert order.waiting() == 0 and order.give_up_all(now=1.3) == []
