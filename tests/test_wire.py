"""The wire contract: ids, keys, strict decoding, and the generated JSON Schemas."""

from __future__ import annotations

import json

import jsonschema
import pytest

from socnav_stream.schemas import SCHEMAS
from socnav_stream.wire import (
    ALL_MESSAGES,
    EpisodeControl,
    ErrorRecord,
    HumansSample,
    InvalidId,
    Rejection,
    RobotSample,
    ScoreResult,
    Task,
    check_id,
    decode,
    encode,
    keys,
)


@pytest.mark.parametrize("good", ["fleetA", "robot-7", "r.1", "A_b-C.9", "x" * 64])
def test_good_ids(good):
    assert check_id(good) == good


@pytest.mark.parametrize("bad", ["", "..", "a..b", ".hidden", "-x", "a/b", "a b", "x" * 65, "é", "alive", "a*",
                                 "a$", "a#b", "@svc", "%2e%2e"])
def test_bad_ids(bad):
    with pytest.raises(InvalidId):
        check_id(bad)


def test_keys_round_trip():
    assert keys.stream("f", "r", "robot") == "socnav/f/r/robot"
    assert keys.parse("socnav/f/r/humans") == keys.ParsedKey("f", "r", "humans")
    p = keys.parse(keys.score("f", "r", "ep1"))
    assert (p.kind, p.episode) == ("score", "ep1")
    assert keys.parse("socnav/@svc/errors") is None and keys.parse("other/f/r/robot") is None
    assert keys.parse("socnav/f/r/unknown").kind == ""


def test_encode_decode_round_trip():
    msg = HumansSample(t=1.5, people=[{"id": 3, "x": 1.0, "y": 2.0, "angle": 0.5}])
    assert decode(HumansSample, encode(msg)) == msg
    res = ScoreResult(fleet="f", robot="r", episode="e", model_id="m", flavour="sn26-gru", training_data="x",
                      feature_mode="reference", score=None, error="too short")
    assert decode(ScoreResult, encode(res)).score is None  # None fields may be omitted on the wire


@pytest.mark.parametrize("payload, field, fragment", [
    (b'{"t": 1, "x": "1.5", "y": 0, "angle": 0}', "x", "not a number"),
    (b'{"t": 1, "x": true, "y": 0, "angle": 0}', "x", "not a number"),
    (b'{"t": 1, "x": 1e999, "y": 0, "angle": 0}', "x", "finite"),
    (b'{"t": 1, "y": 0, "angle": 0}', "x", "missing"),
    (b'{"t": 1, "x": 0, "y": 0, "angle": 0, "shape": {"type": "hexagon", "width": 1, "length": 1}}',
     "shape.type", "hexagon"),
    (b'{"t": 1, "x": 0, "y": 0, "angle": 0, "v": 2}', "v", ""),
    (b"[]", "", "JSON object"),
    (b"\xff", "", "not JSON"),
])
def test_strict_decoding_names_the_field(payload, field, fragment):
    with pytest.raises(Rejection) as err:
        decode(RobotSample, payload)
    assert err.value.field == field and fragment in err.value.reason


def test_size_and_list_limits():
    with pytest.raises(Rejection) as err:
        decode(RobotSample, b" " * 100, max_bytes=50)
    assert err.value.kind == "oversize"
    people = [{"id": i, "x": 0, "y": 0, "angle": 0} for i in range(501)]
    with pytest.raises(Rejection, match="people"):
        decode(HumansSample, json.dumps({"t": 0, "people": people}).encode())
    with pytest.raises(Rejection, match="context_values"):
        decode(Task, b'{"t": 0, "x": 1, "y": 1, "context_values": [1, 2]}')
    assert decode(EpisodeControl, b'{"t": 0, "action": "end", "reason": "done"}').reason == "done"


@pytest.mark.parametrize("name", sorted(ALL_MESSAGES))
def test_generated_schema_accepts_encoded_messages(name):
    schema = SCHEMAS[f"wire/{name}.schema.json"]()
    jsonschema.Draft202012Validator.check_schema(schema)
    examples = {
        "robot-sample": RobotSample(t=1.0, x=1.0, y=2.0, angle=0.0),
        "humans-sample": HumansSample(t=1.0, people=[]),
        "error-record": ErrorRecord(fleet="f", robot="r", key="socnav/f/r/robot", kind="invalid", field="x",
                                    reason="not a number"),
        "task": Task(t=0.0, x=1.0, y=1.0),
    }
    if name in examples:
        jsonschema.validate(json.loads(encode(examples[name])), schema)
