"""Tolerant reading of the SocNav trajectory variants (SN26_SPEC §A.4–§A.7) and lossless canonical writing.

Every variant must be mapped onto the canonical value *and* leave a warning that names where it was found.
"""

from __future__ import annotations

import copy
import json
from typing import Any

import pytest
from conftest import EXAMPLE

from socnav_stream.errors import TrajectoryError
from socnav_stream.spec import Issue, Trajectory, parse_trajectory, read_trajectory, write_trajectory

# ---------------------------------------------------------------- helpers


def make_frame(t: float, **over: Any) -> dict[str, Any]:
    frame: dict[str, Any] = {
        "timestamp": t,
        "robot": {"x": 0.0, "y": 0.0, "angle": 0.0, "speed_x": 0.0, "speed_y": 0.0, "speed_a": 0.0,
                  "shape": {"type": "circle", "width": 0.5, "length": 0.5}},
        "goal": {"type": "go-to", "human": None, "x": 3.0, "y": 2.0, "angle": 0.5,
                 "pos_threshold": 0.3, "angle_threshold": 0.7},
        "people": [{"id": 1, "x": 1.0, "y": 2.0, "angle": 0.0}, {"id": 2, "x": -1.0, "y": 0.5, "angle": 1.0}],
        "objects": [{"id": 10, "type": "table", "x": 2.0, "y": -1.0, "angle": 0.0,
                     "shape": {"type": "rectangle", "width": 0.8, "length": 1.6}}],
    }
    frame.update(over)
    return frame


def make_traj(n: int = 3) -> dict[str, Any]:
    return {"sequence": [make_frame(round(0.1 * i, 3)) for i in range(n)], "walls": [[0.0, 0.0, 4.0, 0.0]]}


def parse_ok(raw: dict[str, Any]) -> tuple[Trajectory, list[Issue]]:
    traj, issues = parse_trajectory(raw)
    assert traj is not None, [i.format() for i in issues]
    assert not [i for i in issues if i.severity == "error"]
    return traj, issues


def warnings_at(issues: list[Issue], loc: str) -> list[Issue]:
    return [i for i in issues if i.severity == "warning" and i.location == loc]


def assert_warned(issues: list[Issue], loc: str, *words: str) -> None:
    found = warnings_at(issues, loc)
    assert found, f"no warning at {loc!r}; got {[i.format() for i in issues]}"
    text = " ".join(i.message for i in found)
    for w in words:
        assert w in text, (w, text)


def key_paths(value: Any, prefix: tuple = ()) -> set[tuple]:
    """Every dict-key path in a JSON value (list indices included), e.g. ('sequence', 0, 'robot', 'x')."""
    out: set[tuple] = set()
    if isinstance(value, dict):
        for k, v in value.items():
            out.add((*prefix, k))
            out |= key_paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out |= key_paths(v, (*prefix, i))
    return out


# ---------------------------------------------------------------- §A.5 shapes


@pytest.mark.parametrize("spelling", ["Circle", "CIRCLE", "cIrClE"])
def test_robot_shape_type_is_lower_cased(spelling):
    raw = make_traj()
    raw["sequence"][1]["robot"]["shape"]["type"] = spelling
    traj, issues = parse_ok(raw)
    assert traj.sequence[1].robot.shape.type == "circle"
    assert_warned(issues, "sequence[1].robot.shape.type", repr(spelling), "'circle'")
    assert traj.to_json_dict()["sequence"][1]["robot"]["shape"]["type"] == "circle"
    assert raw["sequence"][1]["robot"]["shape"]["type"] == spelling  # the caller's dict is not mutated


@pytest.mark.parametrize("spelling", ["RECTANGLE", "Rectangle"])
def test_object_shape_type_is_lower_cased(spelling):
    raw = make_traj()
    raw["sequence"][2]["objects"][0]["shape"]["type"] = spelling
    traj, issues = parse_ok(raw)
    assert traj.sequence[2].objects[0].shape.type == "rectangle"
    assert_warned(issues, "sequence[2].objects[0].shape.type", repr(spelling), "'rectangle'")


def test_unknown_shape_type_is_an_error_with_location():
    raw = make_traj()
    raw["sequence"][1]["objects"][0]["shape"]["type"] = "Triangle"
    traj, issues = parse_trajectory(raw)
    assert traj is None
    assert any(i.severity == "error" and i.location == "sequence[1].objects[0].shape.type" for i in issues)


@pytest.mark.parametrize("where", ["robot", "object"])
def test_shape_height_is_read_as_length(where):
    raw = make_traj()
    frame = raw["sequence"][2]
    shape = frame["robot"]["shape"] if where == "robot" else frame["objects"][0]["shape"]
    shape["height"] = shape.pop("length")
    traj, issues = parse_ok(raw)
    got = traj.sequence[2].robot.shape if where == "robot" else traj.sequence[2].objects[0].shape
    assert got.length == (0.5 if where == "robot" else 1.6)
    loc = "sequence[2].robot.shape.height" if where == "robot" else "sequence[2].objects[0].shape.height"
    assert_warned(issues, loc, "length")
    out = traj.to_json_dict()["sequence"][2]
    out_shape = out["robot"]["shape"] if where == "robot" else out["objects"][0]["shape"]
    assert "height" not in out_shape and out_shape["length"] == got.length


def test_height_beside_length_is_kept_as_an_extra_and_length_wins():
    raw = make_traj()
    raw["sequence"][0]["objects"][0]["shape"]["height"] = 9.0
    traj, issues = parse_ok(raw)
    shape = traj.sequence[0].objects[0].shape
    assert shape.length == 1.6
    assert traj.to_json_dict()["sequence"][0]["objects"][0]["shape"]["height"] == 9.0
    assert not warnings_at(issues, "sequence[0].objects[0].shape.height")


def test_old_robot_radius_becomes_circle_of_diameter_2r():
    raw = make_traj()
    robot = raw["sequence"][1]["robot"]
    del robot["shape"]
    robot["radius"] = 0.3
    traj, issues = parse_ok(raw)
    shape = traj.sequence[1].robot.shape
    assert (shape.type, shape.width, shape.length) == ("circle", 0.6, 0.6)
    assert_warned(issues, "sequence[1].robot.radius", "radius")


def test_old_object_size_becomes_a_shape():
    raw = make_traj()
    objs = raw["sequence"][0]["objects"]
    objs[:] = [
        {"id": 1, "type": "plant", "x": 0.0, "y": 0.0, "angle": 0.0, "size": [0.4, 0.4]},
        {"id": 2, "type": "table", "x": 1.0, "y": 0.0, "angle": 0.0, "size": [0.8, 1.6]},
    ]
    traj, issues = parse_ok(raw)
    s0, s1 = (o.shape for o in traj.sequence[0].objects)
    assert (s0.type, s0.width, s0.length) == ("circle", 0.4, 0.4)
    assert (s1.type, s1.width, s1.length) == ("rectangle", 0.8, 1.6)
    assert_warned(issues, "sequence[0].objects[0].size", "size")
    assert_warned(issues, "sequence[0].objects[1].size", "size")


# ---------------------------------------------------------------- §A.2 grid


def test_empty_grid_is_tolerated_with_a_warning_and_written_back():
    raw = make_traj()
    raw["grid"] = {}
    traj, issues = parse_ok(raw)
    assert traj.grid is not None
    assert_warned(issues, "grid", "empty")
    assert traj.to_json_dict()["grid"] == {}


def test_missing_grid_stays_missing():
    traj, issues = parse_ok(make_traj())
    assert traj.grid is None and "grid" not in traj.to_json_dict()
    assert not issues


# ---------------------------------------------------------------- goal


@pytest.mark.parametrize("variant", ["missing", "null", "empty-list"])
def test_goal_human_variants_read_as_null(variant):
    raw = make_traj()
    goal = raw["sequence"][1]["goal"]
    if variant == "missing":
        del goal["human"]
    elif variant == "null":
        goal["human"] = None
    else:
        goal["human"] = []
    traj, issues = parse_ok(raw)
    assert traj.sequence[1].goal.human is None
    assert "human" in traj.to_json_dict()["sequence"][1]["goal"]
    if variant == "null":
        assert not warnings_at(issues, "sequence[1].goal.human")
    else:
        assert_warned(issues, "sequence[1].goal.human", "null")


def test_goal_human_id_is_kept():
    raw = make_traj()
    raw["sequence"][0]["goal"].update(type="follow", human=2)
    traj, _ = parse_ok(raw)
    assert traj.sequence[0].goal.human == 2 and traj.sequence[0].goal.type == "follow"


def test_threshold_aliases_used_when_full_names_absent():
    raw = make_traj()
    goal = raw["sequence"][2]["goal"]
    del goal["pos_threshold"], goal["angle_threshold"]
    goal["pos_th"], goal["angle_th"] = 0.25, 0.5
    traj, issues = parse_ok(raw)
    assert traj.sequence[2].goal.pos_threshold == 0.25
    assert traj.sequence[2].goal.angle_threshold == 0.5
    assert_warned(issues, "sequence[2].goal.pos_threshold", "'pos_th'")
    assert_warned(issues, "sequence[2].goal.angle_threshold", "'angle_th'")
    out = traj.to_json_dict()["sequence"][2]["goal"]
    assert out["pos_th"] == 0.25 and out["angle_th"] == 0.5  # the aliases are kept too


def test_threshold_full_names_win_over_aliases_without_warning():
    # the NP demo writes both pairs; only pos_threshold / angle_threshold are read (§A.4)
    raw = make_traj()
    raw["sequence"][0]["goal"].update(pos_threshold=0.0, angle_threshold=0.0, pos_th=0.1, angle_th=0.1)
    traj, issues = parse_ok(raw)
    assert traj.sequence[0].goal.pos_threshold == 0.0 and traj.sequence[0].goal.angle_threshold == 0.0
    assert not any("alias" in i.message for i in issues)


@pytest.mark.parametrize("name", ["pos_threshold", "angle_threshold"])
def test_threshold_and_alias_both_absent_is_an_error(name):
    raw = make_traj()
    del raw["sequence"][1]["goal"][name]
    traj, issues = parse_trajectory(raw)
    assert traj is None
    errs = [i for i in issues if i.severity == "error"]
    assert [i.location for i in errs] == [f"sequence[1].goal.{name}"]
    assert "required field missing" in errs[0].message
    with pytest.raises(TrajectoryError, match=rf"sequence\[1\]\.goal\.{name}: required field missing"):
        read_trajectory(raw)


def test_old_goal_inside_robot_becomes_go_to_goal():
    raw = make_traj()
    frame = raw["sequence"][1]
    del frame["goal"]
    frame["robot"].update(goal_x=3.0, goal_y=2.0, goal_angle=0.5, goal_pos_th=0.3, goal_angle_th=0.7)
    traj, issues = parse_ok(raw)
    goal = traj.sequence[1].goal
    assert (goal.type, goal.human, goal.x, goal.y, goal.angle) == ("go-to", None, 3.0, 2.0, 0.5)
    assert (goal.pos_threshold, goal.angle_threshold) == (0.3, 0.7)
    assert_warned(issues, "sequence[1].robot.goal_x", "goal")


# ---------------------------------------------------------------- §A.3 walls


def test_walls_inside_frames_move_to_the_root():
    raw = make_traj()
    walls = raw.pop("walls")
    for frame in raw["sequence"]:
        frame["walls"] = copy.deepcopy(walls)
    traj, issues = parse_ok(raw)
    assert [list(w) for w in traj.walls] == walls
    assert_warned(issues, "walls", "sequence[0].walls")
    for i in range(3):
        assert_warned(issues, f"sequence[{i}].walls", "dropped")
    out = traj.to_json_dict()
    assert out["walls"] == walls
    assert all("walls" not in f for f in out["sequence"])


def test_root_walls_win_over_frame_walls():
    raw = make_traj()
    raw["sequence"][1]["walls"] = [[9.0, 9.0, 9.0, 9.0]]
    traj, issues = parse_ok(raw)
    assert [list(w) for w in traj.walls] == [[0.0, 0.0, 4.0, 0.0]]
    assert_warned(issues, "sequence[1].walls", "dropped")


def test_missing_walls_read_as_empty_not_phantom_zero_walls():
    raw = make_traj()
    del raw["walls"]
    traj, issues = parse_ok(raw)
    assert traj.walls == []
    assert_warned(issues, "walls", "[]")
    assert traj.to_json_dict()["walls"] == []


def test_empty_walls_are_fine_without_warning():
    raw = make_traj()
    raw["walls"] = []
    traj, issues = parse_ok(raw)
    assert traj.walls == [] and not issues


@pytest.mark.parametrize("bad, expected", [
    ([[0, 0, 1]], "walls[0][3]: required field missing"),
    ([[0, 0, 1, 1, 2]], "walls[0]: expected 4 items"),
    ([[0, 0, 1, "a"]], "walls[0][3]: not a number (got 'a')"),
    ([5], "walls[0]: not an array (got 5)"),
    ({"a": 1}, "walls: not an array"),
])
def test_malformed_wall_is_an_error_with_location(bad, expected):
    raw = make_traj()
    raw["walls"] = bad
    traj, issues = parse_trajectory(raw)
    assert traj is None
    assert [i.format() for i in issues] == [expected]


# ---------------------------------------------------------------- missing frame lists / speeds


@pytest.mark.parametrize("key", ["people", "objects"])
def test_missing_people_or_objects_read_as_empty(key):
    raw = make_traj()
    del raw["sequence"][2][key]
    traj, issues = parse_ok(raw)
    assert getattr(traj.sequence[2], key) == []
    assert_warned(issues, f"sequence[2].{key}", "[]")


def test_missing_robot_speed_read_as_zero():
    raw = make_traj()
    del raw["sequence"][0]["robot"]["speed_a"]
    traj, issues = parse_ok(raw)
    assert traj.sequence[0].robot.speed_a == 0.0
    assert_warned(issues, "sequence[0].robot.speed_a", "0")


# ---------------------------------------------------------------- ids


def test_person_ids_stay_ints_through_a_round_trip(tmp_path):
    raw = make_traj()
    raw["sequence"][0]["people"][0]["id"] = 123456789012345678901234567890
    traj, _ = parse_ok(raw)
    ids = [p.id for p in traj.sequence[0].people]
    assert ids == [123456789012345678901234567890, 2]
    assert all(type(i) is int for i in ids)
    out = tmp_path / "t.json"
    write_trajectory(traj, out)
    text = out.read_text()
    assert '"id": 123456789012345678901234567890' in text and '"id": 2,' in text
    back = json.loads(text)
    assert all(type(p["id"]) is int for f in back["sequence"] for p in f["people"])


def test_float_person_ids_stay_floats():
    raw = make_traj()
    raw["sequence"][0]["people"][0]["id"] = 3.5
    traj, _ = parse_ok(raw)
    assert traj.sequence[0].people[0].id == 3.5
    assert traj.to_json_dict()["sequence"][0]["people"][0]["id"] == 3.5


@pytest.mark.parametrize("bad", ["3", True, None, [3]])
def test_non_number_person_id_is_an_error(bad):
    raw = make_traj()
    raw["sequence"][1]["people"][1]["id"] = bad
    traj, issues = parse_trajectory(raw)
    assert traj is None
    assert "sequence[1].people[1].id" in [i.location for i in issues]


# ---------------------------------------------------------------- unknown keys


def add_unknown_keys(raw: dict[str, Any]) -> dict[str, Any]:
    raw["x_root"] = {"nested": [1, 2, {"deep": None}]}
    raw["grid"] = {"width": 1, "height": 1, "cell_size": 0.1, "x_orig": 0.0, "y_orig": 0.0, "angle_orig": 0.0,
                   "data": [[0]], "x_grid": "g"}
    frame = raw["sequence"][1]
    frame["x_frame"] = [1, "two", 3.5]
    frame["robot"]["x_robot"] = "r"
    frame["robot"]["shape"]["x_shape"] = 7
    frame["people"][0]["x_person"] = {"k": True}
    frame["people"][0]["keypoints"] = [[0.0, 0.0, 1.7]] * 18
    frame["objects"][0]["x_object"] = -1
    frame["goal"]["x_goal"] = False
    raw["metadata"] = "Converted from SiT: seq"
    raw["context_description"] = "A delivery robot is navigating in a museum."
    raw["label"] = 0.75
    raw["area_semantics"] = "indoor"
    return raw


EXTRA_PATHS = [
    ("x_root",),
    ("grid", "x_grid"),
    ("sequence", 1, "x_frame"),
    ("sequence", 1, "robot", "x_robot"),
    ("sequence", 1, "robot", "shape", "x_shape"),
    ("sequence", 1, "people", 0, "x_person"),
    ("sequence", 1, "objects", 0, "x_object"),
    ("sequence", 1, "goal", "x_goal"),
]


def get_path(d: Any, path: tuple) -> Any:
    for p in path:
        d = d[p]
    return d


def test_unknown_keys_preserved_at_every_level_in_to_json_dict():
    raw = add_unknown_keys(make_traj())
    traj, issues = parse_ok(raw)
    assert not issues
    out = traj.to_json_dict()
    for path in EXTRA_PATHS:
        assert get_path(out, path) == get_path(raw, path), path
    assert out == raw  # nothing added, nothing lost, nothing changed


def test_unknown_keys_preserved_by_write_trajectory(tmp_path):
    raw = add_unknown_keys(make_traj())
    traj, _ = parse_ok(raw)
    out = tmp_path / "out.json"
    write_trajectory(traj, out, indent=1)
    back = json.loads(out.read_text(encoding="utf-8"))
    for path in EXTRA_PATHS:
        assert get_path(back, path) == get_path(raw, path), path
    assert back == raw
    assert not (tmp_path / "out.json.tmp").exists()
    again, issues = parse_ok(back)
    assert again.to_json_dict() == back and not issues


def test_all_variants_at_once_lose_no_field(tmp_path):
    """An old-layout file with unknown keys: every key survives except the documented renames/moves."""
    raw = add_unknown_keys(make_traj(4))
    walls = raw.pop("walls")
    for f in raw["sequence"]:
        f["walls"] = walls
    raw["grid"] = {}
    f0, f1, f2, f3 = raw["sequence"]
    f0["robot"]["shape"]["type"] = "Circle"
    f1["objects"][0]["shape"]["type"] = "RECTANGLE"
    f1["objects"][0]["shape"]["height"] = f1["objects"][0]["shape"].pop("length")
    del f2["goal"]["human"]
    f3["goal"]["human"] = []
    g = f2["goal"]
    g["pos_th"], g["angle_th"] = g.pop("pos_threshold"), g.pop("angle_threshold")
    traj, issues = parse_ok(raw)
    out = tmp_path / "canon.json"
    write_trajectory(traj, out)
    back = json.loads(out.read_text())
    removed = {("sequence", i, "walls") for i in range(4)} | {("sequence", 1, "objects", 0, "shape", "height")}
    missing = key_paths(raw) - removed - key_paths(back)
    assert not missing
    assert back["walls"] == walls
    assert back["sequence"][1]["objects"][0]["shape"]["length"] == 1.6
    assert back["sequence"][2]["goal"]["pos_threshold"] == 0.3
    assert back["sequence"][3]["goal"]["human"] is None
    locs = {i.location for i in issues}
    assert {"walls", "grid", "sequence[0].robot.shape.type", "sequence[1].objects[0].shape.type",
            "sequence[1].objects[0].shape.height", "sequence[2].goal.human", "sequence[3].goal.human",
            "sequence[2].goal.pos_threshold", "sequence[2].goal.angle_threshold"} <= locs


# ---------------------------------------------------------------- the real example file


def canonical_example(raw: dict[str, Any]) -> dict[str, Any]:
    """The documented normalisations applied by hand: shape types lower-cased (§A.7 step 1)."""
    want = copy.deepcopy(raw)
    for frame in want["sequence"]:
        frame["robot"]["shape"]["type"] = frame["robot"]["shape"]["type"].lower()
        for obj in frame["objects"]:
            obj["shape"]["type"] = obj["shape"]["type"].lower()
    return want


def test_example_round_trip_loses_nothing(shared_data, tmp_path):
    raw = json.loads(EXAMPLE.read_text())
    seen: list[Issue] = []
    traj = read_trajectory(EXAMPLE, on_warning=seen.append)
    assert len(traj.sequence) == 132 and len(traj.walls) == 4
    assert {i.location for i in seen} == {"grid", "sequence[*].robot.shape.type"}
    circle = next(i for i in seen if i.location == "sequence[*].robot.shape.type")
    assert circle.count == 132 and "'Circle' read as 'circle'" in circle.message
    out = tmp_path / "example.json"
    write_trajectory(traj, out)
    back = json.loads(out.read_text())
    assert back == canonical_example(raw)
    assert key_paths(back) == key_paths(raw)
    assert all(type(p["id"]) is int for f in back["sequence"] for p in f["people"])
    # and the canonical file reads back to the same thing, now without the case warning
    seen2: list[Issue] = []
    assert read_trajectory(out, on_warning=seen2.append).to_json_dict() == back
    assert {i.location for i in seen2} == {"grid"}


def test_example_numbers_are_unchanged(shared_data):
    raw = json.loads(EXAMPLE.read_text())
    traj = read_trajectory(EXAMPLE)
    for f_raw, f in zip(raw["sequence"], traj.sequence, strict=True):
        assert f.timestamp == f_raw["timestamp"]
        assert (f.robot.x, f.robot.y, f.robot.angle) == (f_raw["robot"]["x"], f_raw["robot"]["y"],
                                                          f_raw["robot"]["angle"])
        assert [(p.id, p.x, p.y, p.angle) for p in f.people] == [
            (p["id"], p["x"], p["y"], p["angle"]) for p in f_raw["people"]]


def test_read_trajectory_from_dict_and_errors_are_one_line():
    raw = make_traj()
    raw["sequence"][1]["people"][0]["x"] = float("nan")
    with pytest.raises(TrajectoryError) as exc:
        read_trajectory(raw)
    msg = str(exc.value)
    assert msg.startswith("<dict>: ") and "sequence[1].people[0].x: not a finite number" in msg
    assert "\n" not in msg


# ---------------------------------------------------------------- bugs found


def test_numeric_string_for_a_number_is_not_silently_accepted():
    raw = make_traj()
    raw["sequence"][1]["robot"]["x"] = "1.5"
    traj, issues = parse_trajectory(raw)
    assert traj is None or warnings_at(issues, "sequence[1].robot.x")


def test_boolean_for_a_number_is_not_silently_accepted():
    raw = make_traj()
    raw["sequence"][2]["timestamp"] = True
    traj, issues = parse_trajectory(raw)
    assert traj is None
    assert "sequence[2].timestamp" in [i.location for i in issues]


def test_parse_trajectory_does_not_raise_on_deep_unknown_value():
    raw = make_traj()
    deep: list[Any] = []
    for _ in range(900):
        deep = [deep]
    raw["x_deep"] = deep
    traj, issues = parse_trajectory(raw)  # must return, not raise
    assert traj is not None or issues


def test_parse_trajectory_does_not_raise_on_huge_int():
    raw = make_traj()
    raw["sequence"][0]["robot"]["x"] = 10**5000
    traj, issues = parse_trajectory(raw)
    assert traj is None and "sequence[0].robot.x" in [i.location for i in issues]
