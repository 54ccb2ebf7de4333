"""Scene description, Foxglove channels (proven against the foxglove-sdk types) and the occupancy grid."""

from __future__ import annotations

import base64
import json
import math
from pathlib import Path
from typing import Any

import jsonschema
import pytest

from socnav_stream.scene import describe, occupancy_grid, with_grid
from socnav_stream.scene import foxglove as fx
from socnav_stream.scene.grid import cell_of
from socnav_stream.sim.example import example_trajectory

DATA = Path(__file__).parent / "data"
FORMAT_SCHEMA = DATA / "socnav3-format.schema.json"

fm = pytest.importorskip("foxglove.messages")

# field name -> foxglove-sdk class of its value (lists: of each element)
_CLASSES: dict[str, Any] = {
    "pose": fm.Pose, "position": fm.Vector3, "orientation": fm.Quaternion, "rotation": fm.Quaternion,
    "translation": fm.Vector3, "size": fm.Vector3, "scale": fm.Vector3, "color": fm.Color, "colors": fm.Color,
    "points": fm.Point3, "metadata": fm.KeyValuePair, "arrows": fm.ArrowPrimitive, "cubes": fm.CubePrimitive,
    "spheres": fm.SpherePrimitive, "cylinders": fm.CylinderPrimitive, "lines": fm.LinePrimitive,
    "triangles": fm.TriangleListPrimitive, "texts": fm.TextPrimitive, "models": fm.ModelPrimitive,
    "entities": fm.SceneEntity, "deletions": fm.SceneEntityDeletion, "transforms": fm.FrameTransform,
    "fields": fm.PackedElementField,
}
_ENUMS: dict[tuple[str, str], Any] = {
    ("LinePrimitive", "type"): fm.LinePrimitiveLineType, ("SceneEntityDeletion", "type"): fm.SceneEntityDeletionType,
    ("Log", "level"): fm.LogLevel, ("PackedElementField", "type"): fm.PackedElementFieldNumericType,
}
SDK_TYPES = {"foxglove.SceneUpdate": fm.SceneUpdate, "foxglove.FrameTransforms": fm.FrameTransforms,
             "foxglove.Log": fm.Log, "foxglove.Grid": fm.Grid}


def build(cls: Any, value: dict[str, Any]) -> Any:
    """An SDK object from a JSON message: keyword-only constructors reject unknown names and wrong types."""
    kwargs: dict[str, Any] = {}
    for name, v in value.items():
        enum = _ENUMS.get((cls.__name__, name))
        if enum is not None:
            kwargs[name] = next(m for m in vars(enum).values() if isinstance(m, enum) and m.value == v)
        elif name == "timestamp":
            kwargs[name] = fm.Timestamp(v["sec"], v["nsec"])
        elif name == "lifetime":
            kwargs[name] = fm.Duration(v["sec"], v["nsec"])
        elif name == "cell_size" and cls is fm.Grid:
            kwargs[name] = fm.Vector2(**v)
        elif name == "data" and cls in (fm.Grid, fm.ModelPrimitive):
            kwargs[name] = base64.b64decode(v)
        elif name in _CLASSES:
            sub = _CLASSES[name]
            kwargs[name] = [build(sub, x) for x in v] if isinstance(v, list) else build(sub, v)
        else:
            kwargs[name] = v
    return cls(**kwargs)


@pytest.fixture(scope="module")
def demo() -> dict[str, Any]:
    traj = example_trajectory()
    traj["metadata"] = json.dumps({"fleet": "fleetA", "robot": "r1", "episode": "ep1", "close_reason": "end"})
    traj["context_description"] = "A delivery robot is navigating in a museum."
    return with_grid(traj)


@pytest.fixture(scope="module")
def demo_messages(demo: dict[str, Any]) -> list[fx.Message]:
    return fx.messages(describe(demo), counts={"late": 2, "lost": 1, "rejected": 0}, time_base_ns=1_700_000_000 * 10**9)


def test_describe_example(demo: dict[str, Any]) -> None:
    scene = describe(demo)
    assert len(scene.frames) == len(demo["sequence"])
    assert len(scene.walls) == 4 and scene.context and scene.info["robot"] == "r1"
    f = scene.frames[50]
    assert {p.id for p in f.people} == {1, 2, 3}
    assert [o.shape.kind for o in f.objects] == ["rectangle", "circle"]
    assert f.robot.speed > 0 and f.person_distance is not None and f.wall_distance is not None
    # the last frame is at the goal (within its 0.3 m threshold; heading does not matter)
    assert scene.frames[-1].at_goal and not scene.frames[0].at_goal
    assert scene.path(3) == [(fr.robot.x, fr.robot.y) for fr in scene.frames[:4]]


def test_describe_variants() -> None:
    traj = example_trajectory(duration=1.0)
    f = traj["sequence"][0]
    f["objects"][0]["shape"] = {"type": "Rectangle", "width": 0.8, "height": 1.4}
    del f["robot"]["shape"]
    f["robot"]["radius"] = 0.3
    fr = describe(traj).frames[0]
    assert fr.objects[0].shape.kind == "rectangle" and fr.objects[0].shape.length == 1.4
    assert fr.robot.shape.kind == "circle" and fr.robot.shape.length == pytest.approx(0.6)


def test_every_message_builds_through_foxglove_sdk(demo_messages: list[fx.Message]) -> None:
    topics: dict[str, int] = {}
    checkers: dict[bytes, jsonschema.Draft202012Validator] = {}
    for topic, schema_name, schema_enc, schema_data, msg_enc, log_ns, data in demo_messages:
        topics[topic] = topics.get(topic, 0) + 1
        assert (schema_enc, msg_enc) == ("jsonschema", "json")
        assert schema_name == fx.TOPICS[topic]
        msg = json.loads(data)
        checker = checkers.setdefault(schema_data, jsonschema.Draft202012Validator(json.loads(schema_data)))
        checker.validate(msg)
        fx.SCHEMA_MODELS[schema_name].model_validate(msg)
        stamps = [msg["timestamp"]] if "timestamp" in msg else [t["timestamp"] for t in msg.get("transforms", [])]
        stamps += [e["timestamp"] for e in msg.get("entities", [])]
        for s in stamps:
            assert s["sec"] * 10**9 + s["nsec"] == log_ns
        if schema_name in SDK_TYPES:
            obj = build(SDK_TYPES[schema_name], msg)
            assert obj.encode()  # protobuf encoding through the vendor's types
            assert SDK_TYPES[schema_name].get_schema().name == schema_name
    frames = len(example_trajectory()["sequence"])
    assert topics["/scene"] == topics["/tf"] == topics["/metrics"] == frames
    assert topics["/events"] == 3 and topics["/grid"] == 1
    assert topics["/scene/trail"] == 15 and topics["/scene/static"] == 2  # every 1 s and 10 s of 13.9 s
    assert [m[5] for m in demo_messages] == sorted(m[5] for m in demo_messages)


def test_scene_content(demo_messages: list[fx.Message]) -> None:
    scenes = [json.loads(m[6]) for m in demo_messages if m[0] == "/scene"]
    last = {e["id"]: e for e in scenes[-1]["entities"]}
    assert set(last) == {"robot", "person/1", "person/2", "person/3"}
    # between /scene/trail updates the frame carries the trail since the last one; at one, it is deleted
    assert {e["id"] for e in scenes[-2]["entities"]} == {*last, "trail/recent"}
    assert [d["id"] for d in scenes[-1]["deletions"]] == ["trail/recent"]
    robot = last["robot"]
    assert robot["cylinders"] and robot["arrows"] and robot["texts"][0]["text"] == "r1"
    trail = [json.loads(m[6]) for m in demo_messages if m[0] == "/scene/trail"][-1]["entities"][0]
    points = trail["lines"][0]["points"]
    assert trail["id"] == "trail" and len(points) >= 2 and (points[-1]["x"], points[-1]["y"]) == (
        last["robot"]["cylinders"][0]["pose"]["position"]["x"], last["robot"]["cylinders"][0]["pose"]["position"]["y"])
    static = {e["id"]: e for e in json.loads(next(m[6] for m in demo_messages if m[0] == "/scene/static"))["entities"]}
    assert set(static) == {"object/1", "object/2", "walls"}
    assert static["object/1"]["cubes"][0]["size"]["x"] == 1.4  # table: length along its heading
    q = static["object/1"]["cubes"][0]["pose"]["orientation"]
    assert 2 * math.atan2(q["z"], q["w"]) == pytest.approx(0.3, abs=1e-3)
    assert static["object/2"]["cylinders"][0]["size"]["x"] == 0.5  # plant: a circle of 0.5 m diameter
    walls = static["walls"]["lines"][0]
    assert walls["type"] == fx.LineType.LINE_LIST and len(walls["points"]) == 8
    assert last["person/3"]["texts"][0]["text"] == "3" and last["person/3"]["arrows"]
    goals = [json.loads(m[6])["entities"] for m in demo_messages if m[0] == "/scene/goal"]
    assert len(goals) == 2 and goals[0][0]["id"] == "goal"  # at the start and after 10 s (it never moves)
    assert goals[0][0]["cylinders"][0]["size"]["x"] == pytest.approx(0.6)  # threshold circle: 2 × 0.3 m
    assert not goals[0][0]["arrows"]  # angle_threshold π: the heading does not matter
    events = [json.loads(m[6])["message"] for m in demo_messages if m[0] == "/events"]
    assert "start" in events[0] and "context: A delivery robot" in events[0]
    assert "goal reached" in events[1]
    assert "closed: end" in events[2] and "late 2" in events[2] and "lost 1" in events[2]
    tf = json.loads(next(m[6] for m in demo_messages if m[0] == "/tf"))["transforms"][0]
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "robot")


def test_people_leaving_are_deleted() -> None:
    traj = example_trajectory(duration=1.0)
    for f in traj["sequence"][5:]:
        f["people"] = f["people"][:1]
    scenes = [json.loads(m[6]) for m in fx.messages(describe(traj)) if m[0] == "/scene"]
    assert [d["id"] for d in scenes[5]["deletions"]] == ["person/2", "person/3"]
    assert all(d["id"] == "trail/recent" for i, s in enumerate(scenes) if i != 5 for d in s["deletions"])


def test_max_rate_and_relative_times() -> None:
    traj = example_trajectory(duration=3.0, rate=30.0)
    msgs = fx.messages(describe(traj), max_rate=10.0)
    scene_ns = [m[5] for m in msgs if m[0] == "/scene"]
    assert len(scene_ns) == 31 and scene_ns[0] == 0  # relative timestamps start at 0
    assert len([m for m in fx.messages(describe(traj), max_rate=0) if m[0] == "/scene"]) == 90


def test_schemas_are_self_contained_and_named() -> None:
    for name in fx.SCHEMA_MODELS:
        schema = fx.json_schema(name)
        assert schema["title"] == name and "$ref" not in json.dumps(schema)
        jsonschema.Draft202012Validator.check_schema(schema)
    entity = fx.json_schema("foxglove.SceneUpdate")["properties"]["entities"]["items"]
    assert set(entity["required"]) == {"timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata",
                                       "arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts",
                                       "models"}


def test_grid_rules(demo: dict[str, Any]) -> None:
    g = occupancy_grid(demo)
    assert g["cell_size"] == 0.1 and g["angle_orig"] == 0.0
    # walls span x in [-4, 4], y in [-3, 3]: plus 2 m padding on every side
    assert g["x_orig"] == pytest.approx(-6.0) and g["y_orig"] == pytest.approx(-5.0)
    assert (g["width"], g["height"]) == (120, 100)
    assert len(g["data"]) == g["height"] and all(len(r) == g["width"] for r in g["data"])
    assert {v for r in g["data"] for v in r} <= {-1, 0, 1}

    def at(x: float, y: float) -> int:
        rc = cell_of(g, x, y)
        assert rc is not None
        return g["data"][rc[0]][rc[1]]

    assert at(-4.0, 0.0) == 1 and at(0.0, 3.0) == 1  # walls
    assert at(-1.5, 0.5) == 1 and at(2.2, -1.8) == 1  # table and plant (static objects)
    assert at(0.0, 0.0) == 0 and at(-5.5, 0.0) == 0  # free inside and in the padding
    assert at(-1.5 + 0.65 * math.cos(0.3), 0.5 + 0.65 * math.sin(0.3)) == 1  # the table's rotated length
    assert at(-1.5, 0.5 + 0.6) == 0  # beyond its 0.8 m width
    # row 0 is at the top: the top wall (y = 3) is near row (5 - 3) / 0.1 from the top
    assert 1 in g["data"][19] or 1 in g["data"][20]


def test_grid_bounded_and_moving_objects_skipped() -> None:
    traj = example_trajectory(duration=2.0)
    for k, f in enumerate(traj["sequence"]):
        f["objects"][1]["x"] = 2.2 - 0.1 * k  # the plant moves: not static
    g = occupancy_grid(traj, max_cells=2000)
    assert g["width"] * g["height"] <= 2000 and g["cell_size"] > 0.1
    g = occupancy_grid(traj)
    rc = cell_of(g, 2.2, -1.8)
    assert rc is not None and g["data"][rc[0]][rc[1]] == 0


def test_archived_trajectory_with_grid_validates_against_format_schema(tmp_path: Path, demo: dict[str, Any]) -> None:
    """The dataset format's own JSON Schema (tests/data copy, grid required) accepts an archived file."""
    from socnav_stream.archive import EpisodeWriter, Layout, read_episode

    schema = json.loads(FORMAT_SCHEMA.read_text())
    traj = example_trajectory()
    traj["metadata"] = json.dumps({"fleet": "fleetA", "robot": "r1", "episode": "ep1"})
    with pytest.raises(jsonschema.ValidationError, match="grid"):
        jsonschema.validate(traj, schema)
    with_grid(traj)
    layout = Layout(tmp_path)
    ref = layout.claim("fleetA", "r1", "ep1", 1_700_000_000.0)
    w = EpisodeWriter(layout, ref)
    mcap_path, json_path = w.close(traj, {"reason": "end"},
                                   extra_messages=fx.messages(describe(traj), reason="end", counts={"late": 0}))
    assert json_path is not None
    jsonschema.validate(json.loads(json_path.read_bytes()), schema)
    read = read_episode(mcap_path)
    assert read.trajectory is not None
    jsonschema.validate(read.trajectory, schema)
    topics = {t for t, _, _ in read.foreign}
    assert topics == {"scene", "scene/trail", "scene/static", "scene/goal", "tf", "events", "grid", "metrics"}

    from mcap.reader import make_reader

    with open(mcap_path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    names = {summary.channels[c].topic: summary.schemas[summary.channels[c].schema_id].name
             for c in summary.channels if summary.channels[c].schema_id}
    assert names["/scene"] == "foxglove.SceneUpdate" and names["/tf"] == "foxglove.FrameTransforms"
    assert names["/events"] == "foxglove.Log" and names["/grid"] == "foxglove.Grid"


def test_validate_strict_warns_without_grid(tmp_path: Path) -> None:
    from socnav_stream.spec.validate import validate_file

    path = tmp_path / "t.json"
    path.write_text(json.dumps(example_trajectory()))
    assert not any(i.location == "grid" for i in validate_file(path).issues)
    strict = validate_file(path, strict=True)
    assert any(i.location == "grid" for i in strict.warnings) and strict.strict_status() == "invalid"
    path.write_text(json.dumps(with_grid(example_trajectory())))
    assert not validate_file(path, strict=True).warnings


def test_layout_file() -> None:
    """The shipped layout is what the foxglove-sdk layout types build: top-down 3D, plot, log panel."""
    from socnav_stream.scene.layout import foxglove_layout

    path = Path(__file__).resolve().parents[1] / "deploy" / "foxglove-layout.json"
    assert path.read_text() == foxglove_layout()
    layout = json.loads(path.read_text())
    panels: dict[str, dict[str, Any]] = {}

    def walk(node: dict[str, Any]) -> None:
        if node["type"] == "panel":
            panels[node["panelType"]] = node["config"]
        for item in node.get("items", []):
            walk(item["content"])

    walk(layout["content"])
    assert set(panels) == {"ThreeDee", "Plot", "Log"}
    three_d = panels["ThreeDee"]
    assert three_d["cameraState"]["perspective"] is False and three_d["topics"]["/scene"]["visible"]
    assert {p["value"] for p in panels["Plot"]["paths"]} >= {"/metrics.speed", "/metrics.person_distance"}
    assert panels["Log"]["topicToRender"] == "/events"


def test_scene_as_dict_for_a_canvas(demo: dict[str, Any]) -> None:
    d = describe(demo).as_dict()
    json.dumps(d, allow_nan=False)
    assert len(d["frames"]) == len(demo["sequence"]) and d["robot_shape"] == ["circle", 0.5, 0.5]
    f = d["frames"][0]
    assert f["robot"][:2] == [-3.0, -2.0] and [p[0] for p in f["people"]] == [1, 2, 3]
    assert f["objects"][0][:2] == [1, "table"] and f["goal"][:2] == [3.0, 2.0]
