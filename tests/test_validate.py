"""`socnav validate` and `socnav_stream.spec.validate` on a corpus of broken files, a 50 MB file and fuzzing.

Exit status: 0 valid, 1 invalid (or warnings with --strict), 2 unreadable. Every problem is one line with its
exact location; never a traceback.
"""

from __future__ import annotations

import copy
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import EXAMPLE
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from socnav_stream.cli import main
from socnav_stream.spec import parse_trajectory
from socnav_stream.spec.validate import EXIT_CODES, FileReport, validate_file

# ---------------------------------------------------------------- helpers

SENTINEL = 987654.125  # an exact binary float, replaced textually by NaN / Infinity / ... in the corpus


def make_frame(t: float, n_people: int = 5) -> dict[str, Any]:
    return {
        "timestamp": t,
        "robot": {"x": 0.1 * t, "y": 0.0, "angle": 0.0, "speed_x": 0.1, "speed_y": 0.0, "speed_a": 0.0,
                  "shape": {"type": "circle", "width": 0.5, "length": 0.5}},
        "goal": {"type": "go-to", "human": None, "x": 3.0, "y": 2.0, "angle": 0.5,
                 "pos_threshold": 0.3, "angle_threshold": 0.7},
        "people": [{"id": j + 1, "x": 1.0 + j, "y": 2.0, "angle": 0.0} for j in range(n_people)],
        "objects": [{"id": 100, "type": "chair", "x": 2.0, "y": -1.0, "angle": 0.0,
                     "shape": {"type": "rectangle", "width": 0.5, "length": 0.5}}],
    }


def make_traj(n: int = 15, n_people: int = 5) -> dict[str, Any]:
    return {"sequence": [make_frame(round(0.1 * i, 3), n_people) for i in range(n)], "walls": [[0, 0, 4, 0]]}


def with_literal(literal: str, frame: int = 12, person: int = 3, key: str = "x") -> bytes:
    raw = make_traj()
    raw["sequence"][frame]["people"][person][key] = SENTINEL
    text = json.dumps(raw)
    assert text.count(repr(SENTINEL)) == 1
    return text.replace(repr(SENTINEL), literal).encode()


def mutate(change) -> bytes:
    raw = make_traj()
    change(raw)
    return json.dumps(raw).encode()


def _truncated() -> tuple[bytes, str]:
    text = json.dumps(make_traj())[:-37]
    try:
        json.loads(text)
    except json.JSONDecodeError as e:
        return text.encode(), f"(file): invalid JSON at line {e.lineno} column {e.colno}: {e.msg}"
    raise AssertionError("not truncated")


def _not_utf8() -> tuple[bytes, str]:
    data = json.dumps(make_traj()).encode()
    pos = data.index(b'"chair"') + 2
    data = data[:pos] + b"\xff\xfe" + data[pos + 2:]
    return data, f"(file): not UTF-8 text (byte {pos})"


def _set(path: tuple, value: Any):
    def change(raw: dict[str, Any]) -> None:
        d = raw
        for p in path[:-1]:
            d = d[p]
        d[path[-1]] = value
    return change


def _timestamps(*ts: float):
    def change(raw: dict[str, Any]) -> None:
        raw["sequence"] = [make_frame(t) for t in ts]
    return change


def _duplicate_id(raw: dict[str, Any]) -> None:
    raw["sequence"][1]["people"][3]["id"] = raw["sequence"][1]["people"][1]["id"]


_TRUNC, _TRUNC_MSG = _truncated()
_BAD_UTF8, _BAD_UTF8_MSG = _not_utf8()
_NAN_LOC = "sequence[12].people[3].x: not a finite number"

# name -> (file bytes, exit status, one exact `location: message` the report must contain)
CORPUS: dict[str, tuple[bytes, int, str]] = {
    "truncated": (_TRUNC, 2, _TRUNC_MSG),
    "empty": (b"", 2, "(file): empty file"),
    "blank": (b" \n\t\n", 2, "(file): empty file"),
    "not_utf8": (_BAD_UTF8, 2, _BAD_UTF8_MSG),
    "digits5000": (with_literal("1" * 5000), 2, "(file): invalid JSON: Exceeds the limit (4300 digits)"),
    "deep": (b"[" * 100_000 + b"]" * 100_000, 2, "(file): JSON nested too deeply"),
    "deep_in_object": (b'{"sequence": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", 2,
                       "(file): JSON nested too deeply"),
    "string_x": (mutate(_set(("sequence", 12, "people", 3, "x"), "abc")), 1,
                 "sequence[12].people[3].x: not a number (got 'abc')"),
    "object_sequence": (mutate(_set(("sequence",), {"0": {}})), 1, "sequence: not an array"),
    "string_walls": (mutate(_set(("walls",), "none")), 1, "walls: not an array (got 'none')"),
    "list_robot": (mutate(_set(("sequence", 4, "robot"), [1, 2])), 1, "sequence[4].robot: not an object"),
    "frame_not_object": (mutate(_set(("sequence", 2), 7)), 1, "sequence[2]: not an object (got 7)"),
    "missing_robot_x": (mutate(lambda r: r["sequence"][5]["robot"].pop("x")), 1,
                        "sequence[5].robot.x: required field missing"),
    "missing_timestamp": (mutate(lambda r: r["sequence"][0].pop("timestamp")), 1,
                          "sequence[0].timestamp: required field missing"),
    "bad_goal_type": (mutate(_set(("sequence", 3, "goal", "type"), "wander")), 1,
                      "sequence[3].goal.type: 'wander' is not one of"),
    "label_out_of_range": (mutate(_set(("label",), 1.5)), 1, "label: out of range (got 1.5)"),
    "nan": (with_literal("NaN"), 1, f"{_NAN_LOC} (got nan)"),
    "infinity": (with_literal("Infinity"), 1, f"{_NAN_LOC} (got inf)"),
    "minus_infinity": (with_literal("-Infinity"), 1, f"{_NAN_LOC} (got -inf)"),
    "1e400": (with_literal("1e400"), 1, f"{_NAN_LOC} (got inf)"),
    "-1e400": (with_literal("-1e400"), 1, f"{_NAN_LOC} (got -inf)"),
    "nan_id": (with_literal("NaN", frame=7, person=0, key="id"), 1, "sequence[7].people[0].id: not a finite number"),
    "root_array": (json.dumps([make_traj()]).encode(), 1, "(root): expected a JSON object, got list"),
    "root_string": (b'"hello"', 1, "(root): expected a JSON object, got str"),
    "root_null": (b"null", 1, "(root): expected a JSON object, got NoneType"),
    "empty_sequence": (mutate(_set(("sequence",), [])), 1, "sequence: empty: an episode needs at least 2 frames"),
    "one_frame": (mutate(_timestamps(0.0)), 0, "warning: sequence: only 1 frame: the metric needs at least 2"),
    "duplicate_person": (mutate(_duplicate_id), 0, "warning: sequence[1].people[3].id: duplicate person id 2"),
    "gap_exactly_half": (mutate(_timestamps(0.0, 0.25, 0.75, 0.875)), 0,
                         "warning: sequence[2].timestamp: gap of 0.500 s (>= 0.5 s)"),
    "gap_long": (mutate(_timestamps(1.0, 1.1, 3.6)), 0, "warning: sequence[2].timestamp: gap of 2.500 s (>= 0.5 s)"),
    "decreasing": (mutate(_timestamps(0.0, 0.1, 0.2, 0.15, 0.3)), 0,
                   "warning: sequence[3].timestamp: not increasing (0.15 after 0.2)"),
    "repeated": (mutate(_timestamps(0.0, 0.1, 0.1, 0.2)), 0,
                 "warning: sequence[2].timestamp: not increasing (0.1 after 0.1)"),
    "angle_threshold_zero": (mutate(_set(("sequence", 6, "goal", "angle_threshold"), 0)), 0,
                             "warning: sequence[6].goal.angle_threshold: 0.0 makes success impossible"),
    "pos_threshold_zero": (mutate(_set(("sequence", 6, "goal", "pos_threshold"), 0.0)), 0,
                           "warning: sequence[6].goal.pos_threshold: 0.0: only the undocumented +0.1 m offset"),
    "utf8_bom": (b"\xef\xbb\xbf" + json.dumps(make_traj()).encode(), 0, "valid, 15 frames, 0 error(s), 0 warning(s)"),
}


def write_case(directory: Path, name: str) -> Path:
    data, _, _ = CORPUS[name]
    path = directory / f"{name}.json"
    path.write_bytes(data)
    return path


def run_cli(capsys, *args: str) -> tuple[int, str, str]:
    rc = main(["validate", *args])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


# ---------------------------------------------------------------- the corpus, in process


@pytest.mark.parametrize("name", sorted(CORPUS))
def test_corpus_cli_exit_status_and_exact_location(name, tmp_path, capsys):
    _, status, expected = CORPUS[name]
    path = write_case(tmp_path, name)
    rc, out, err = run_cli(capsys, str(path))
    assert rc == status, out
    lines = out.splitlines()
    assert any(line.startswith(f"{path}: {expected}") for line in lines), out
    word = {0: "valid", 1: "invalid", 2: "unreadable"}[status]
    assert lines[-1].startswith(f"{path}: {word}")
    assert "Traceback" not in err and "Traceback" not in out
    assert "internal error" not in err


@pytest.mark.parametrize("name", sorted(CORPUS))
def test_corpus_validate_file_report(name, tmp_path):
    _, status, expected = CORPUS[name]
    report = validate_file(write_case(tmp_path, name))
    assert isinstance(report, FileReport)
    assert EXIT_CODES[report.status] == status
    if status == 0:
        assert report.trajectory is not None and not report.errors
    else:
        assert report.trajectory is None and report.errors
    if not expected.startswith("valid"):
        assert any(i.format().startswith(expected) for i in report.issues), [i.format() for i in report.issues]


def test_nan_error_is_reported_once_at_its_place(tmp_path, capsys):
    path = write_case(tmp_path, "nan")
    rc, out, _ = run_cli(capsys, str(path))
    assert rc == 1
    assert out.splitlines() == [f"{path}: {_NAN_LOC} (got nan)", f"{path}: invalid, 1 error(s), 0 warning(s)"]


def test_gap_just_below_half_a_second_is_fine(tmp_path, capsys):
    path = tmp_path / "gap.json"
    path.write_bytes(mutate(_timestamps(0.0, 0.25, 0.74)))
    rc, out, _ = run_cli(capsys, str(path))
    assert rc == 0 and out.splitlines() == [f"{path}: valid, 3 frames, 0 error(s), 0 warning(s)"]


def test_missing_and_directory_paths_are_unreadable(tmp_path, capsys):
    missing = tmp_path / "nope.json"
    rc, out, err = run_cli(capsys, str(missing))
    assert rc == 2 and f"{missing}: (file): cannot read: No such file or directory" in out
    rc, out, err = run_cli(capsys, str(tmp_path))
    assert rc == 2 and f"{tmp_path}: (file): cannot read:" in out
    assert "Traceback" not in err


def test_several_files_exit_with_the_worst_status(tmp_path, capsys):
    ok = write_case(tmp_path, "utf8_bom")
    bad = write_case(tmp_path, "nan")
    broken = write_case(tmp_path, "truncated")
    assert run_cli(capsys, str(ok))[0] == 0
    assert run_cli(capsys, str(ok), str(bad))[0] == 1
    rc, out, _ = run_cli(capsys, str(broken), str(ok), str(bad))
    assert rc == 2
    summary = [line for line in out.splitlines() if line.endswith("warning(s)")]
    assert summary == [f"{broken}: unreadable, 1 error(s), 0 warning(s)",
                       f"{ok}: valid, 15 frames, 0 error(s), 0 warning(s)",
                       f"{bad}: invalid, 1 error(s), 0 warning(s)"]


def test_many_errors_are_capped_by_max_issues(tmp_path, capsys):
    raw = make_traj(40)
    for f in raw["sequence"]:
        f["robot"]["x"] = "bad"
    path = tmp_path / "many.json"
    path.write_text(json.dumps(raw))
    rc, out, _ = run_cli(capsys, str(path), "--max-issues", "5")
    assert rc == 1
    lines = out.splitlines()
    assert lines[0] == f"{path}: sequence[0].robot.x: not a number (got 'bad')"
    assert f"{path}: ... and 35 more problem(s)" in out and len(lines) == 7


# ---------------------------------------------------------------- subprocess


@pytest.mark.parametrize("name", ["nan", "truncated", "one_frame"])
def test_corpus_as_subprocess(name, tmp_path):
    _, status, expected = CORPUS[name]
    path = write_case(tmp_path, name)
    proc = subprocess.run([sys.executable, "-m", "socnav_stream.cli", "validate", str(path)],
                          capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode == status, proc.stderr
    assert f"{path}: {expected}" in proc.stdout
    assert "Traceback" not in proc.stderr and proc.stderr.strip() == ""


def test_subprocess_json_output(tmp_path):
    paths = [write_case(tmp_path, n) for n in ("utf8_bom", "nan", "deep")]
    proc = subprocess.run([sys.executable, "-m", "socnav_stream.cli", "validate", "--json", *map(str, paths)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    reports = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [r["status"] for r in reports] == ["valid", "invalid", "unreadable"]
    assert "Traceback" not in proc.stderr


# ---------------------------------------------------------------- --strict, --json, --fix


def test_strict_turns_warnings_into_exit_1(tmp_path, capsys):
    for name in ("one_frame", "duplicate_person", "gap_long", "decreasing", "angle_threshold_zero"):
        path = write_case(tmp_path, name)
        assert run_cli(capsys, str(path))[0] == 0
        rc, out, _ = run_cli(capsys, str(path), "--strict")
        assert rc == 1, name
        assert out.splitlines()[-1].startswith(f"{path}: invalid")


def test_strict_leaves_clean_and_unreadable_files_alone(tmp_path, capsys):
    clean = tmp_path / "clean.json"
    grid = {"width": 1, "height": 1, "cell_size": 0.1, "x_orig": 0.0, "y_orig": 0.0, "angle_orig": 0.0, "data": [[0]]}
    clean.write_text(json.dumps({**make_traj(), "grid": grid}))
    assert run_cli(capsys, str(clean), "--strict")[0] == 0
    clean.write_text(json.dumps(make_traj()))  # no grid: the format's schema requires one (issue 13)
    assert run_cli(capsys, str(clean))[0] == 0 and run_cli(capsys, str(clean), "--strict")[0] == 1
    assert run_cli(capsys, str(write_case(tmp_path, "empty")), "--strict")[0] == 2
    assert run_cli(capsys, str(write_case(tmp_path, "nan")), "--strict")[0] == 1


def test_strict_on_the_real_example(shared_data, capsys):
    rc, out, _ = run_cli(capsys, str(EXAMPLE))
    assert rc == 0
    assert f"{EXAMPLE}: warning: sequence[*].robot.shape.type: 'Circle' read as 'circle' (132 places)" in out
    assert f"{EXAMPLE}: warning: grid: empty object tolerated" in out
    assert run_cli(capsys, str(EXAMPLE), "--strict")[0] == 1


def test_json_one_object_per_file(tmp_path, capsys, shared_data):
    names = ["utf8_bom", "nan", "truncated", "one_frame"]
    paths = [write_case(tmp_path, n) for n in names] + [EXAMPLE]
    rc, out, err = run_cli(capsys, "--json", *map(str, paths))
    assert rc == 2 and "Traceback" not in err
    lines = out.splitlines()
    assert len(lines) == len(paths)
    reports = [json.loads(line) for line in lines]
    assert [r["path"] for r in reports] == [str(p) for p in paths]
    assert [r["status"] for r in reports] == ["valid", "invalid", "unreadable", "valid", "valid"]
    for r in reports:
        assert set(r) >= {"path", "status", "issues"}
        for issue in r["issues"]:
            assert set(issue) == {"severity", "location", "message", "count"}
    assert reports[0]["frames"] == 15 and reports[0]["issues"] == []
    assert reports[1]["frames"] is None
    assert reports[1]["issues"] == [{"severity": "error", "location": "sequence[12].people[3].x",
                                     "message": "not a finite number (got nan)", "count": 1}]
    assert reports[2]["issues"][0]["location"] == "(file)"
    assert reports[3]["issues"][0]["severity"] == "warning" and reports[3]["issues"][0]["location"] == "sequence"
    circle = [i for i in reports[4]["issues"] if i["location"] == "sequence[*].robot.shape.type"]
    assert circle and circle[0]["count"] == 132 and reports[4]["frames"] == 132


def test_json_with_strict_reports_strict_status(tmp_path, capsys):
    path = write_case(tmp_path, "one_frame")
    rc, out, _ = run_cli(capsys, "--json", "--strict", str(path))
    assert rc == 1 and json.loads(out)["status"] == "invalid"


def _variant_file(path: Path) -> None:
    raw = make_traj(5)
    raw["grid"] = {"width": 1, "height": 1, "cell_size": 1.0, "x_orig": 0.0, "y_orig": 0.0, "angle_orig": 0.0,
                   "data": [[0]]}
    for f in raw["sequence"]:
        f["robot"]["shape"]["type"] = "Circle"
        obj = f["objects"][0]["shape"]
        obj["type"] = "RECTANGLE"
        obj["height"] = obj.pop("length")
        f["goal"].pop("human")
    raw["x_unknown"] = {"kept": True}
    path.write_text(json.dumps(raw))


def test_fix_writes_canonical_files_that_validate_cleanly(tmp_path, capsys, shared_data):
    variant = tmp_path / "in" / "variant.json"
    variant.parent.mkdir()
    _variant_file(variant)
    broken = write_case(variant.parent, "truncated")
    invalid = write_case(variant.parent, "nan")
    out_dir = tmp_path / "fixed"
    rc, out, _ = run_cli(capsys, str(variant), str(EXAMPLE), str(broken), str(invalid), "--fix", str(out_dir))
    assert rc == 2
    assert "read as 'circle'" in out and "read as 'length'" in out
    assert sorted(p.name for p in out_dir.iterdir()) == ["example_trajectory.json", "variant.json"]

    fixed = out_dir / "variant.json"
    rc, out, _ = run_cli(capsys, str(fixed), "--strict")
    assert rc == 0, out
    assert out.splitlines() == [f"{fixed}: valid, 5 frames, 0 error(s), 0 warning(s)"]
    data = json.loads(fixed.read_text())
    assert data["x_unknown"] == {"kept": True}
    for f in data["sequence"]:
        assert f["robot"]["shape"]["type"] == "circle"
        assert f["objects"][0]["shape"] == {"type": "rectangle", "width": 0.5, "length": 0.5}
        assert f["goal"]["human"] is None

    fixed_example = out_dir / "example_trajectory.json"
    rc, out, _ = run_cli(capsys, "--json", str(fixed_example))
    assert rc == 0
    messages = " ".join(i["message"] for i in json.loads(out)["issues"])
    assert "'Circle'" not in messages and "height" not in messages and "read as" not in messages


def test_fix_does_not_touch_the_input(tmp_path, capsys):
    src = tmp_path / "v.json"
    _variant_file(src)
    before = src.read_bytes()
    assert run_cli(capsys, str(src), "--fix", str(tmp_path / "o"))[0] == 0
    assert src.read_bytes() == before


# ---------------------------------------------------------------- 50 MB


def _big_file(path: Path, target: int = 50 * 10**6) -> int:
    objects = ('[{"id": 100, "type": "table", "x": 2.5, "y": -1.25, "angle": 0.0, '
               '"shape": {"type": "rectangle", "width": 0.8, "length": 1.6}}]')
    chunks: list[str] = ['{"walls": [[0, 0, 10, 0], [10, 0, 10, 10]], "grid": {}, "sequence": [']
    size, i = len(chunks[0]), 0
    while size < target:
        people = ", ".join(
            f'{{"id": {j}, "x": {1.0 + j * 0.5123456789 + i * 1.2345678901234567e-4!r}, '
            f'"y": {-2.0 + j * 0.25987654321 - i * 1.1111111111111111e-4!r}, "angle": {0.123456789012345 + j!r}}}'
            for j in range(10))
        frame = (f'{{"timestamp": {round(i * 0.1, 6)!r}, "robot": {{"x": {i * 0.001!r}, "y": 0.5, "angle": 0.25, '
                 '"speed_x": 0.1, "speed_y": 0.0, "speed_a": 0.0, "shape": {"type": "circle", "width": 0.5, '
                 '"length": 0.5}}, "goal": {"type": "go-to", "human": null, "x": 5.0, "y": 5.0, "angle": 0.0, '
                 f'"pos_threshold": 0.3, "angle_threshold": 0.7}}, "people": [{people}], "objects": {objects}}}')
        chunks.append(("," if i else "") + frame)
        size += len(chunks[-1])
        i += 1
    chunks.append("]}")
    path.write_text("".join(chunks))
    return i


def test_50_megabyte_file_is_valid(tmp_path, capsys):
    path = tmp_path / "big.json"
    frames = _big_file(path)
    assert path.stat().st_size >= 50 * 10**6
    start = time.perf_counter()
    rc, out, err = run_cli(capsys, str(path))
    elapsed = time.perf_counter() - start
    assert rc == 0, out
    assert out.splitlines()[-1] == f"{path}: valid, {frames} frames, 0 error(s), 1 warning(s)"
    assert elapsed < 60 and "Traceback" not in err


# ---------------------------------------------------------------- hypothesis

VOCAB = ["sequence", "walls", "grid", "timestamp", "robot", "goal", "people", "objects", "x", "y", "angle",
         "shape", "type", "width", "length", "height", "id", "human", "pos_threshold", "angle_threshold",
         "pos_th", "angle_th", "radius", "size", "data", "origin", "label", "points", "keypoints"]

primitives = (st.none() | st.booleans() | st.integers() | st.integers(-3, 3)
              | st.floats(allow_nan=True, allow_infinity=True)
              | st.sampled_from(["circle", "Circle", "RECTANGLE", "polygon", "go-to", "follow", ""])
              | st.text(max_size=6))
json_values = st.recursive(
    primitives,
    lambda children: st.lists(children, max_size=5)
    | st.dictionaries(st.sampled_from(VOCAB) | st.text(max_size=5), children, max_size=6),
    max_leaves=25,
)

STATUSES = {"valid", "invalid", "unreadable"}
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _base() -> dict[str, Any]:
    raw = make_traj(3, n_people=2)
    raw["grid"] = {"width": 2, "height": 1, "cell_size": 0.1, "x_orig": 0.0, "y_orig": 0.0, "angle_orig": 0.0,
                   "data": [[0, 1]]}
    raw["label"] = 0.5
    raw["context_description"] = "ctx"
    raw["sequence"][1]["goal"]["pos_th"] = 0.2
    return raw


BASE = _base()


def _paths(value: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix] if prefix else []
    if isinstance(value, dict):
        for k, v in value.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out += _paths(v, (*prefix, i))
    return out


PATHS = _paths(BASE)


def _check_parse(raw: Any) -> None:
    traj, issues = parse_trajectory(raw)
    assert isinstance(issues, list)
    for issue in issues:
        assert issue.severity in ("error", "warning")
        assert isinstance(issue.location, str) and issue.location
        assert isinstance(issue.message, str)
        issue.format("f.json")
    has_error = any(i.severity == "error" for i in issues)
    assert (traj is None) == has_error
    if traj is not None:
        # what `--fix` would write must be strict JSON
        json.dumps(traj.to_json_dict(), allow_nan=False)


def _check_file(path: Path, data: bytes) -> FileReport:
    path.write_bytes(data)
    report = validate_file(path)
    assert report.status in STATUSES
    assert (report.trajectory is not None) == (report.status == "valid")
    json.dumps(report.as_dict())
    json.dumps(report.as_dict(strict=True))
    return report


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


@FUZZ
@given(json_values)
def test_fuzz_any_json_value(fuzz_dir, value):
    _check_parse(value)
    _check_parse({"sequence": value})
    report = _check_file(fuzz_dir / "any.json", json.dumps(value).encode())
    assert report.status != "unreadable"


@FUZZ
@given(st.sampled_from(PATHS), json_values, st.booleans())
def test_fuzz_mutated_trajectory(fuzz_dir, path, value, delete):
    raw = copy.deepcopy(BASE)
    parent = raw
    for p in path[:-1]:
        parent = parent[p]
    if delete and isinstance(parent, dict):
        del parent[path[-1]]
    else:
        parent[path[-1]] = value
    _check_parse(raw)
    report = _check_file(fuzz_dir / "mut.json", json.dumps(raw).encode())
    assert report.status != "unreadable"


BASE_BYTES = json.dumps(BASE).encode()


@settings(max_examples=100, deadline=None)
@given(st.integers(0, len(BASE_BYTES)), st.binary(max_size=8), st.integers(0, 8))
def test_fuzz_corrupted_bytes(fuzz_dir, pos, insert, drop):
    data = BASE_BYTES[:pos] + insert + BASE_BYTES[pos + drop:]
    _check_file(fuzz_dir / "bytes.json", data)


def test_validate_file_does_not_raise_on_moderately_deep_unknown_value(tmp_path):
    # json.loads accepts ~900 levels; the report must still be a report
    text = json.dumps(make_traj(3))[:-1] + ', "x_deep": ' + "[" * 700 + "]" * 700 + "}"
    report = _check_file(tmp_path / "deep.json", text.encode())
    assert report.status in STATUSES
