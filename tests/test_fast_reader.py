"""The bytes → arrays fast reader (`features.fast`) against the pydantic path, over the whole test corpus.

For every file: `load_episode(path)` and `episode_arrays(read_trajectory(path))` give identical arrays
(bit for bit, same dtypes) and the same context/label, or raise the same exception type with the same
message. The shortcut itself (`fast_episode`) must defer (None) on every file the pydantic path rejects,
and must really be taken on canonical valid files.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import EXAMPLE
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_validate import BASE, CORPUS, PATHS, json_values, make_traj

from socnav_stream.errors import SocnavError
from socnav_stream.features import episode_arrays
from socnav_stream.features.fast import ParsedEpisode, compiled_episode, fast_episode, load_episode, parse_episode
from socnav_stream.spec import read_trajectory

SETTINGS = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                             HealthCheck.function_scoped_fixture])


def slow(path: Path) -> ParsedEpisode:
    traj = read_trajectory(path)
    return ParsedEpisode(episode_arrays(traj), traj.context_description, traj.label, False)


def outcome(fn, path: Path) -> tuple[str, Any]:
    try:
        return "ok", fn(path)
    except (SocnavError, OverflowError, ValueError) as exc:
        return type(exc).__name__, str(exc)


def assert_same(path: Path) -> tuple[str, Any]:
    """Both paths agree on `path`, and so does each tier of the shortcut on its own (the compiled tier,
    when it does not defer, and the msgspec tier); returns the pydantic path's outcome."""
    kind_s, slow_out = outcome(slow, path)
    kind_f, fast_out = outcome(load_episode, path)
    assert kind_f == kind_s, (kind_f, fast_out, kind_s, slow_out)
    data = path.read_bytes() if path.is_file() else None
    if kind_s != "ok":
        assert fast_out == slow_out
        if data is not None:
            assert fast_episode(data) is None  # the shortcut never accepts a rejected file
            assert compiled_episode(data) is None
        return kind_s, slow_out
    assert_same_episode(fast_out, slow_out)
    if data is not None:
        for tier in (compiled_episode(data), fast_episode(data, compiled=False)):
            if tier is not None:
                assert_same_episode(tier, slow_out)
    return kind_s, slow_out


def assert_same_episode(fast_out: ParsedEpisode, slow_out: ParsedEpisode) -> None:
    """Identical arrays (values, signs of zero, dtypes, shapes, C order, writable), context and label."""
    assert fast_out.context_description == slow_out.context_description
    assert fast_out.label == slow_out.label and type(fast_out.label) is type(slow_out.label)
    a, b = fast_out.arrays, slow_out.arrays
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(y, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape, f.name
            assert np.array_equal(x, y, equal_nan=True), f.name
            assert np.array_equal(np.signbit(x), np.signbit(y)), f.name  # -0.0 stays -0.0
            assert x.flags.c_contiguous and x.flags.writeable, f.name
        else:
            assert x == y, f.name


def write(tmp_path: Path, name: str, data: bytes | dict) -> Path:
    path = tmp_path / f"{name}.json"
    path.write_bytes(data if isinstance(data, bytes) else json.dumps(data).encode())
    return path


# ---------------------------------------------------------------- the corpus files


@pytest.mark.parametrize("name", sorted(CORPUS))
def test_validate_corpus(name, tmp_path):
    data, status, _ = CORPUS[name]
    kind, _ = assert_same(write(tmp_path, name, data))
    assert (kind == "ok") == (status == 0)


def test_example_file_takes_the_shortcut():
    data = EXAMPLE.read_bytes()
    assert fast_episode(data) is not None  # "Circle" and grid {} are within the shortcut
    assert_same(EXAMPLE)
    assert load_episode(EXAMPLE).fast


def test_simulator_episodes(tmp_path):
    from socnav_stream.sim.scenario import Scenario, run_episode

    for seed in (0, 1, 2):
        path = write(tmp_path, f"sim{seed}", run_episode(Scenario.from_seed(seed)))
        assert_same(path)
        assert load_episode(path).fast


def _frame_set(i: int, *keys: str, value: Any = None, delete: bool = False):
    def change(raw: dict) -> None:
        d = raw["sequence"][i]
        for k in keys[:-1]:
            d = d[k]
        if delete:
            d.pop(keys[-1])
        else:
            d[keys[-1]] = value
    return change


def _object_size(obj: dict) -> None:
    obj.pop("shape")
    obj["size"] = [1.0, 2.0]


def _root(key: str, value: Any = None, delete: bool = False):
    def change(raw: dict) -> None:
        if delete:
            raw.pop(key)
        else:
            raw[key] = value
    return change


# name -> change of make_traj(); the expected outcome is whatever the pydantic path says
VARIANTS = {
    "canonical": lambda raw: None,
    "robot_Circle": _frame_set(0, "robot", "shape", "type", value="Circle"),
    "robot_polygon": _frame_set(0, "robot", "shape", "type", value="polygon"),
    "robot_hexagon": _frame_set(0, "robot", "shape", "type", value="hexagon"),
    "object_RECTANGLE": _frame_set(1, "objects", 0, "shape", "type", value="RECTANGLE"),
    "object_polygon": _frame_set(1, "objects", 0, "shape", "type", value="polygon"),
    "object_Polygon": _frame_set(1, "objects", 0, "shape", "type", value="Polygon"),
    "object_no_type": _frame_set(1, "objects", 0, "type", delete=True),
    "object_size": lambda raw: _object_size(raw["sequence"][1]["objects"][0]),
    "shape_height": lambda raw: raw["sequence"][0]["robot"]["shape"].update(
        height=raw["sequence"][0]["robot"]["shape"].pop("length")),
    "robot_radius": lambda raw: raw["sequence"][0]["robot"].pop("shape") and
    raw["sequence"][0]["robot"].update(radius=0.3),
    "no_walls": _root("walls", delete=True),
    "null_walls": _root("walls", None),
    "frame_walls": lambda raw: raw["sequence"][0].update(walls=[[1, 1, 2, 2]]),
    "frame_walls_only": lambda raw: raw.pop("walls") and raw["sequence"][0].update(walls=[[1, 1, 2, 2]]),
    "bad_wall": _root("walls", [[0, 0, 1]]),
    "alias_thresholds": lambda raw: [f["goal"].update(pos_th=f["goal"].pop("pos_threshold")) for f in raw["sequence"]],
    "null_threshold": _frame_set(2, "goal", "angle_threshold", value=None),
    "no_thresholds": lambda raw: [f["goal"].pop("angle_threshold") for f in raw["sequence"]],
    "goal_in_robot": lambda raw: [f["robot"].update(goal_x=1.0, goal_y=2.0, goal_angle=0.0, goal_pos_th=0.2,
                                                    goal_angle_th=0.5) or f.pop("goal") for f in raw["sequence"]],
    "goal_human_list": _frame_set(0, "goal", "human", value=[]),
    "goal_human_missing": _frame_set(0, "goal", "human", delete=True),
    "goal_human_object": _frame_set(0, "goal", "human", value={"deep": [1, [2, [3]]]}),
    "goal_type_follow": _frame_set(0, "goal", "type", value="follow"),
    "goal_type_bad": _frame_set(0, "goal", "type", value="Go-To"),
    "no_people_key": _frame_set(1, "people", delete=True),
    "null_people": _frame_set(1, "people", value=None),
    "no_speed": _frame_set(1, "robot", "speed_x", delete=True),
    "bool_speed": _frame_set(1, "robot", "speed_x", value=True),
    "drive_ok": _frame_set(1, "robot", "drive", value="ackerman"),
    "drive_bad": _frame_set(1, "robot", "drive", value="legs"),
    "int_coordinates": _frame_set(1, "robot", "x", value=3),
    "big_int_coordinate": _frame_set(1, "robot", "x", value=2**63 + 1),
    "huge_int_coordinate": _frame_set(1, "robot", "x", value=10**400),
    "float_id": _frame_set(1, "people", 0, "id", value=2.5),
    "big_int_id": _frame_set(1, "people", 0, "id", value=2**60 + 3),
    "huge_int_id": _frame_set(1, "people", 0, "id", value=10**400),
    "bool_id": _frame_set(1, "people", 0, "id", value=False),
    "string_id": _frame_set(1, "people", 0, "id", value="7"),
    "keypoints_ok": _frame_set(0, "people", 0, "keypoints", value=[[0, 1, 2]] * 18),
    "keypoints_short": _frame_set(0, "people", 0, "keypoints", value=[[0, 1]]),
    "points_ok": _frame_set(0, "robot", "shape", "points", value=[[0, 1], [1, 0], [0, 0]]),
    "negative_zero": _frame_set(0, "robot", "y", value=-0.0),
    "tiny_float": _frame_set(0, "robot", "y", value=5e-324),
    "label_ok": _root("label", 1),
    "label_bool": _root("label", True),
    "label_high": _root("label", 1.0000001),
    "context": _root("context_description", "A robot in a museum."),
    "context_number": _root("context_description", 3),
    "metadata_list": _root("metadata", ["a"]),
    "grid_empty": _root("grid", {}),
    "grid_null": _root("grid", None),
    "grid_list": _root("grid", []),
    "grid_ok": _root("grid", {"width": 2, "height": 1, "cell_size": 0.1, "x_orig": 0, "y_orig": 0,
                              "angle_orig": 0, "data": [[0, 1]]}),
    "grid_float_width": _root("grid", {"width": 2.0}),
    "grid_bad_cell": _root("grid", {"data": [[0, True]]}),
    "grid_origin": _root("grid", {"origin": [1.0, 2.0, 0.0]}),
    "grid_origin_bad": _root("grid", {"origin": ["a", 2.0, 0.0]}),
    "grid_origin_and_x": _root("grid", {"origin": ["a", 2.0, 0.0], "x_orig": None}),
    "grid_shape_mismatch": _root("grid", {"width": 3, "height": 1, "data": [[0, 1]]}),
    "frame_not_object": lambda raw: raw["sequence"].append(None),
    "empty_sequence": _root("sequence", []),
    "one_frame": lambda raw: raw.update(sequence=raw["sequence"][:1]),
    "extra_keys_everywhere": lambda raw: [raw.update(zz={"a": [1, None, "x"]}),
                                         raw["sequence"][0].update(zz=1),
                                         raw["sequence"][0]["robot"].update(zz=[]),
                                         raw["sequence"][0]["people"][0].update(zz="q")],
    "duplicate_person_id": lambda raw: raw["sequence"][1]["people"].append(dict(raw["sequence"][1]["people"][0])),
    "no_people_anywhere": lambda raw: [f.update(people=[]) for f in raw["sequence"]],
    # the padding: the same count in every frame is a reshape, varying counts a masked scatter
    "people_vary": lambda raw: [f.update(people=f["people"][: (i * 2) % 5]) for i, f in enumerate(raw["sequence"])],
    "people_vary_last_empty": lambda raw: raw["sequence"][-1].update(people=[]),
    "objects_vary": lambda raw: [f.update(objects=f["objects"] * (i % 3)) for i, f in enumerate(raw["sequence"])],
    "no_objects_anywhere": lambda raw: [f.update(objects=[]) for f in raw["sequence"]],
}


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_variants(name, tmp_path):
    raw = make_traj(4)
    VARIANTS[name](raw)
    assert_same(write(tmp_path, name, raw))


def _text_case(extra: str) -> bytes:
    text = json.dumps(make_traj(3))
    return (text[:-1] + ", " + extra + "}").encode()


BYTES_CASES = {
    "bom": b"\xef\xbb\xbf" + json.dumps(make_traj(3)).encode(),
    "double_bom": b"\xef\xbb\xbf\xef\xbb\xbf" + json.dumps(make_traj(3)).encode(),
    "nan_in_unknown_key": _text_case('"zz": NaN'),
    "infinity_in_unknown_key": _text_case('"zz": [Infinity, -Infinity]'),
    "1e400_in_unknown_key": _text_case('"zz": 1e400'),
    "digits_4300_in_unknown_key": _text_case('"zz": ' + "7" * 4300),
    "digits_4301_in_unknown_key": _text_case('"zz": ' + "7" * 4301),
    "digits_4301_in_a_string": _text_case('"zz": "' + "7" * 4301 + '"'),
    "long_float_mantissa": _text_case('"zz": 1.' + "0" * 5000 + "1"),
    "lone_surrogate": _text_case('"zz": "\\ud800"'),
    "control_char": _text_case('"zz": "a\tb"'),
    "deep_700_unknown": _text_case('"zz": ' + "[" * 700 + "]" * 700),
    "deep_5000_unknown": _text_case('"zz": ' + "[" * 5000 + "]" * 5000),
    "duplicate_key_last_wins": _text_case('"walls": [[9, 9, 8, 8]]'),
    "duplicate_label": _text_case('"label": 0.25, "label": 2'),
    "trailing_garbage": json.dumps(make_traj(3)).encode() + b" x",
    "trailing_whitespace": json.dumps(make_traj(3)).encode() + b" \n\t",
    "latin1": json.dumps(make_traj(3)).replace('"chair"', '"ch\\u00e4ir"').encode("utf-8"),
    "invalid_utf8_in_unknown_key": _text_case('"zz": "\xff"').replace(b"\xc3\xbf", b"\xff"),
    "utf16": json.dumps(make_traj(3)).encode("utf-16"),
    "exponent_floats": json.dumps(make_traj(3)).replace('"x": 2.0', '"x": 2E0').encode(),
    # the compiled tier's own edges (it defers on all but the first three; the result must not change)
    "escapes_in_unused_strings": _text_case('"metadata": "{\\"a\\": \\"b\\\\n\\u00e9\\/\\t\\b\\f\\r\\"}"'),
    "minus_zero_integer": json.dumps(make_traj(3)).replace('"x": 2.0', '"x": -0').encode(),
    "minus_zero_float": json.dumps(make_traj(3)).replace('"x": 2.0', '"x": -0.0e0').encode(),
    "escape_in_context_description": _text_case('"context_description": "a\\nb"'),
    "escaped_key_duplicate": json.dumps(make_traj(3)).replace('"x": 2.0', '"x": 2.0, "\\u0078": 5').encode(),
    "escaped_shape_type": json.dumps(make_traj(3)).replace('"type": "circle"', '"type": "circl\\u0065"').encode(),
    "invalid_escape": _text_case('"zz": "a\\qb"'),
    "short_unicode_escape": _text_case('"zz": "a\\u00e"'),
    "nul_in_a_string": _text_case('"zz": "a\u0000b"'),  # a raw NUL byte
    "nul_after_the_document": json.dumps(make_traj(3)).encode() + b"\x00",
    "duplicate_key_in_a_frame": json.dumps(make_traj(3)).replace('"timestamp": 0.1',
                                                                 '"timestamp": 0.1, "timestamp": 0.15').encode(),
    "deep_63_unknown": _text_case('"zz": ' + "[" * 63 + "]" * 63),
    "deep_65_unknown": _text_case('"zz": ' + "[" * 65 + "]" * 65),
    "subnormal": json.dumps(make_traj(3)).replace('"x": 2.0', '"x": 4.9e-324').encode(),
    "underflow_to_zero": json.dumps(make_traj(3)).replace('"x": 2.0', '"x": -1e-400').encode(),
    "grid_strict_ints": _text_case('"grid": {"width": 2, "height": 1, "cell_size": 0.5, "x_orig": 0, "y_orig": 0, '
                                   '"angle_orig": 0, "data": [[0, -1]]}'),
    "grid_float_in_data": _text_case('"grid": {"width": 2, "height": 1, "data": [[0, 1.0]]}'),
    "grid_null_in_data": _text_case('"grid": {"width": 2, "height": 1, "data": [[0, null]]}'),
    "leading_zero": json.dumps(make_traj(3)).replace('"x": 2.0', '"x": 02.0').encode(),
    "trailing_comma": json.dumps(make_traj(3)).replace('"x": 2.0', '"x": 2.0,').encode(),
    # the digit-run check probes every 4300th byte: runs just over and at the limit, at several offsets
    **{f"digits_{n}_after_{pad}_spaces": ('{' + " " * pad + '"zz": ' + "7" * n + ", "
                                          + json.dumps(make_traj(3))[1:]).encode()
       for n in (4300, 4301, 9000) for pad in (0, 1, 31, 32, 33, 4290)},
}


@pytest.mark.parametrize("name", sorted(BYTES_CASES))
def test_bytes_cases(name, tmp_path):
    assert_same(write(tmp_path, name, BYTES_CASES[name]))


# ---------------------------------------------------------------- the compiled tier (features/_reader.c)


def test_the_compiled_tier_is_built():
    from socnav_stream.features import fast

    assert fast._reader is not None, "socnav_stream.features._reader is not built (pip install -e . needs a C compiler)"


@pytest.mark.parametrize("name", ["escapes_in_unused_strings", "minus_zero_integer", "minus_zero_float",
                                  "grid_strict_ints", "subnormal", "underflow_to_zero", "deep_63_unknown"])
def test_the_compiled_tier_takes_these(name):
    assert compiled_episode(BYTES_CASES[name]) is not None


def test_the_compiled_tier_takes_simulator_files_and_the_fuzz_base():
    from socnav_stream.sim.scenario import Scenario, run_episode

    for seed in (0, 1):
        data = json.dumps(run_episode(Scenario.from_seed(seed))).encode()
        assert compiled_episode(data) is not None
        assert_same_episode(compiled_episode(data), fast_episode(data, compiled=False))
    assert compiled_episode(json.dumps(BASE).encode()) is not None


_NUMBER = st.from_regex(r"-?(0|[1-9][0-9]{0,24})(\.[0-9]{1,24})?([eE][+-]?[0-9]{1,3})?", fullmatch=True)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(_NUMBER | st.floats(allow_nan=False, allow_infinity=False).map(repr).map(lambda t: t.replace("inf", "1"))
       | st.tuples(st.floats(allow_nan=False, allow_infinity=False), st.integers(0, 25), st.sampled_from("efg"))
       .map(lambda a: f"{a[0]:.{a[1]}{a[2]}}"))
def test_compiled_numbers_are_float_of_the_token(tmp_path, token):
    # any JSON number token, as text: the compiled tier gives float() of what json.loads reads, bit for bit
    try:
        expected = float(json.loads(token))
    except ValueError:  # e.g. "nan" from a format, or not JSON: the tier must then defer
        expected = None
    text = json.dumps(make_traj(3)).replace('"x": 2.0', f'"x": {token}', 1)
    got = compiled_episode(text.encode())
    if got is not None:
        assert expected is not None and math.isfinite(expected)
        value = float(got.arrays.people[0, 1, 1])  # the first '"x": 2.0' is frame 0's second person
        assert value == expected and math.copysign(1, value) == math.copysign(1, expected), (token, value)
    assert_same(write(tmp_path, "tok", text.encode()))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([1, 3, 31, 32, 33, 64, 65, 4299, 4300, 4301, 4302, 9000]),
                          st.sampled_from([b",", b" ", b"a", b".", b"-"])), max_size=12),
       st.integers(0, 40))
def test_long_digit_run_probe_equals_the_full_scan(runs, lead):
    from socnav_stream.features import fast

    data = b" " * lead + b"".join(b"7" * n + sep for n, sep in runs)
    for d in (data, data.rstrip(b", a.-")):
        assert fast._long_digit_run(d) == (fast._LONG_RUN in d.translate(fast._DIGITS))


def test_unreadable_path_same_error(tmp_path):
    assert_same(tmp_path / "missing.json")
    assert_same(tmp_path)  # a directory


def test_parse_episode_names_its_input():
    with pytest.raises(SocnavError) as a:
        parse_episode(b"{", "socnav/fleet/r1/episodes/e1")
    assert str(a.value).startswith("socnav/fleet/r1/episodes/e1: invalid JSON")


# ---------------------------------------------------------------- fuzzing: mutated trajectories and raw values


@SETTINGS
@given(st.sampled_from(PATHS), json_values, st.booleans())
def test_fuzz_mutated_trajectory(tmp_path, path, value, delete):
    raw = copy.deepcopy(BASE)
    parent = raw
    for p in path[:-1]:
        parent = parent[p]
    if delete and isinstance(parent, dict):
        del parent[path[-1]]
    else:
        parent[path[-1]] = value
    assert_same(write(tmp_path, "mut", json.dumps(raw, allow_nan=True).encode()))


@SETTINGS
@given(st.sampled_from([p for p in PATHS if p[-1] in ("x", "y", "angle", "timestamp", "id", "width", "length",
                                                     "pos_threshold", "angle_threshold", "label")]),
       st.floats(allow_nan=False, allow_infinity=False) | st.integers(-2**70, 2**70))
def test_fuzz_numbers_bit_for_bit(tmp_path, path, value):
    raw = copy.deepcopy(BASE)
    parent = raw
    for p in path[:-1]:
        parent = parent[p]
    parent[path[-1]] = value
    assert_same(write(tmp_path, "num", raw))


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(0, len(json.dumps(BASE))), st.binary(max_size=8), st.integers(0, 8))
def test_fuzz_corrupted_bytes(tmp_path, pos, insert, drop):
    data = json.dumps(BASE).encode()
    assert_same(write(tmp_path, "bytes", data[:pos] + insert + data[pos + drop:]))


def test_fuzz_base_takes_the_shortcut():
    # the file the fuzzing above mutates is valid and within the shortcut (an unused alias beside the full name)
    episode = fast_episode(json.dumps(BASE).encode())
    assert episode is not None and episode.label == 0.5 and episode.context_description == "ctx"
    assert math.isfinite(parse_episode(json.dumps(BASE).encode()).arrays.t[0])


# ---------------------------------------------------------------- the Scorer's bytes API


def test_scorer_scores_bytes_like_trajectories(small_model):
    from socnav_stream.sn26 import Scorer

    path, _ = small_model
    scorer = Scorer(path, threads=1)
    ctx = [40.0, 65.0, 35.0, 70.0, 85.0, 35.0, 70.0, 10.0, 5.0, 85.0]
    data = EXAMPLE.read_bytes()
    by_model = scorer.score(read_trajectory(EXAMPLE), ctx)
    by_bytes = scorer.score_bytes(data, ctx, name="ep1")
    assert by_bytes.ok and by_bytes.value == by_model.value and by_bytes.steps == by_model.steps == 84
    assert by_bytes.metrics == by_model.metrics
    mixed = scorer.score_many([(data, ctx), (b"{", ctx), (load_episode(EXAMPLE), ctx), (read_trajectory(EXAMPLE), ctx)],
                              names=["a", "bad", "c", "d"])
    assert [r.value for r in mixed] == [by_model.value, None, by_model.value, by_model.value]
    assert mixed[1].error.startswith("bad: invalid JSON")  # never raised: the error is in the result
    with pytest.raises(SocnavError, match=r"^bad: invalid JSON"):
        scorer.score(b"{", ctx, name="bad")
