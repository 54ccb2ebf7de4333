"""Trajectory JSON bytes straight to `EpisodeArrays`, without a pydantic object per frame.

The pydantic models (`socnav_stream.spec.trajectory`) stay the public contract and the validator's path;
this module is the scorer's, the worker's and the trainer's shortcut to the same arrays, in two tiers.

The compiled tier (`_reader.c`, built by setup.py when a C compiler is present; optional) reads ASCII
bytes in one pass straight into flat float64 buffers: no Python object per value. It takes only a strict
subset of what the msgspec tier takes, with the same rules, and defers to it on anything else (escapes in
keys or in the returned strings, duplicate keys, `null` for a value, other shape spellings, a polygon
object, nesting beyond 64 levels in an unknown key, a number its exact conversion cannot take). Numbers
are what `float()` gives for the token, bit for bit (Clinger's exact fast path, else Python's own
`PyOS_string_to_double`). ~4x faster than the msgspec tier on simulator files.

The msgspec tier: msgspec decodes the bytes into typed structs (in C) whose declarations mirror the
models field by field, with the same rules expressed as checks msgspec runs itself: finite numbers
(msgspec rejects NaN/Infinity and numbers beyond the float range), no booleans or strings for numbers,
strict integers in the grid, the same literals, required keys and `label` in [0, 1]. A short Python pass
then flattens the structs into per-column lists and numpy arrays.

Anything the shortcut is not sure about — invalid JSON or types, a value outside a rule, a file-format
variant that `spec.reading` repairs (missing root `walls`, threshold aliases, old `radius`/`size`/
`height`/goal layouts, the old grid origin), an empty sequence, a polygon object, a digit run long
enough to hit Python's int-parsing limit, bytes that are not UTF-8 — is handed to the pydantic path
(`trajectory_from_bytes` + `episode_arrays`), so every error message is exactly the one that path gives.
Neither tier ever accepts a file the pydantic path rejects (tests/test_fast_reader.py runs each tier and the
pydantic path over the test corpus, edge cases and fuzzed files, and compares arrays bit for bit).
It collects no warnings: use `read_trajectory(on_warning=...)` or `socnav validate` for those.

Known difference: JSON nested within a few levels of Python's recursion limit (~990 levels) inside an
unknown key can be accepted here where `json.loads` gives up; no trajectory file comes near that.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import msgspec
import numpy as np

from socnav_stream.errors import UnreadableFileError
from socnav_stream.features.arrays import CIRCLE, RECTANGLE, EpisodeArrays, episode_arrays

try:  # the optional compiled first tier (setup.py); without it the msgspec tier does everything
    from socnav_stream.features import _reader
except ImportError:  # pragma: no cover - a build without a C compiler
    _reader = None

PathLike = str | os.PathLike[str]

# msgspec's JSON decoder never yields a non-finite float: NaN/Infinity are not JSON, and numbers beyond
# the float range (1e400, 400-digit integers) are "out of range" errors, as they are errors for pydantic
Number = float
Unit = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
_SHAPES = frozenset(("circle", "rectangle", "polygon"))
_RECT_OR_CIRCLE = frozenset(("circle", "rectangle"))
_BOM = b"\xef\xbb\xbf"
# json.loads refuses integer literals longer than sys.get_int_max_str_digits() (4300); msgspec would skip
# them in unknown keys, so any digit run that long defers to the pydantic path (0 means no limit)
_DIGIT_LIMIT = sys.get_int_max_str_digits()
_DIGITS = bytes(49 if 48 <= i <= 57 else 48 for i in range(256))  # digit -> b"1", anything else -> b"0"
_LONG_RUN = b"1" * (_DIGIT_LIMIT + 1) if _DIGIT_LIMIT else b""
_PROBE = 32  # bytes either side of a probe (Python's smallest digit limit is 640)


class _Shape(msgspec.Struct, gc=False):
    type: str
    width: Number
    length: Number
    points: list[tuple[Number, Number]] | None = None


class _Robot(msgspec.Struct, gc=False):
    x: Number
    y: Number
    angle: Number
    shape: _Shape
    speed_x: Number = 0.0
    speed_y: Number = 0.0
    speed_a: Number = 0.0
    drive: Literal["differential", "omnidirectional", "ackerman", "biomimetic"] | None = None


class _Goal(msgspec.Struct, gc=False):  # `human` is Any in the model: left to msgspec's skipping
    x: Number
    y: Number
    angle: Number
    type: Literal["go-to", "guide-to", "follow", "interact-with"] = "go-to"
    pos_threshold: Number | None = None
    angle_threshold: Number | None = None


class _Person(msgspec.Struct, gc=False):
    id: Number
    x: Number
    y: Number
    angle: Number
    keypoints: list[tuple[Number, Number, Number]] | None = None


class _Object(msgspec.Struct, gc=False):
    id: Number
    type: str
    x: Number
    y: Number
    angle: Number
    shape: _Shape


class _Frame(msgspec.Struct, gc=False):
    timestamp: Number
    robot: _Robot
    goal: _Goal
    people: list[_Person] = []
    objects: list[_Object] = []


class _Grid(msgspec.Struct, gc=False):
    width: int | None = None
    height: int | None = None
    cell_size: Number | None = None
    x_orig: Number | msgspec.UnsetType | None = msgspec.UNSET
    y_orig: Number | None = None
    angle_orig: Number | None = None
    data: list[list[int]] | None = None
    origin: Any = None


class _Trajectory(msgspec.Struct, gc=False):
    sequence: list[_Frame]
    walls: list[tuple[Number, Number, Number, Number]] | msgspec.UnsetType = msgspec.UNSET
    grid: _Grid | None = None
    metadata: str | None = None
    context_description: str | None = None
    label: Unit | None = None
    area_semantics: str | None = None


_DECODER = msgspec.json.Decoder(_Trajectory)


@dataclass
class ParsedEpisode:
    """What scoring and training need from one trajectory file.

    arrays: the padded per-frame arrays (`features.arrays.EpisodeArrays`).
    context_description: the file's `context_description`, if any.
    label: the file's `label` (training data), if any.
    fast: True when built by the msgspec shortcut, False when it went through the pydantic models.
    """

    arrays: EpisodeArrays
    context_description: str | None
    label: float | None
    fast: bool = True


def _long_digit_run(data: bytes) -> bool:
    """Whether `data` holds a run of more than `_DIGIT_LIMIT` digits.

    Such a run covers a multiple of `_DIGIT_LIMIT`, so only those positions are probed: a probe whose digit
    run ends within `_PROBE` bytes on both sides is short; anything else gets the full C-speed scan of the
    bytes (a regex is 30x slower)."""
    for p in range(0, len(data), _DIGIT_LIMIT):
        if 48 <= data[p] <= 57:
            window = data[max(0, p - _PROBE):p + _PROBE + 1].translate(_DIGITS)
            mid = min(p, _PROBE)
            if (p > _PROBE and b"0" not in window[:mid]) or (p + _PROBE < len(data) and b"0" not in window[mid:]):
                return _LONG_RUN in data.translate(_DIGITS)
    return False


def plain_json(data: bytes) -> bytes | None:
    """`data` without a BOM if msgspec may decode it exactly as `json.loads` would, else None (a digit run
    beyond Python's int-parsing limit, bytes that are not UTF-8)."""
    if data.startswith(_BOM):
        data = data[3:]
    if _LONG_RUN and _long_digit_run(data):
        return None
    if not data.isascii():  # msgspec does not check the UTF-8 of strings it skips
        try:
            data.decode("utf-8")
        except UnicodeDecodeError:
            return None
    return data


def fast_episode(data: bytes, compiled: bool = True) -> ParsedEpisode | None:
    """The shortcut alone: the episode of plainly valid, canonical JSON bytes, or None to defer to pydantic.

    compiled: try the compiled tier (`_reader`, when built) before the msgspec tier."""
    plain = plain_json(data)
    return None if plain is None else plain_episode(plain, compiled)


def plain_episode(plain: bytes, compiled: bool = True) -> ParsedEpisode | None:
    """`fast_episode` of bytes `plain_json` has already passed (or a JSON value cut out of such bytes at
    token boundaries, e.g. an announcement's trajectory: it cannot hold a longer digit run or broken UTF-8)."""
    if compiled and (episode := _compiled(plain)) is not None:
        return episode
    try:
        raw = _DECODER.decode(plain)
    except (msgspec.DecodeError, RecursionError):  # msgspec.ValidationError is a DecodeError
        return None
    return episode_of(raw)


def compiled_episode(data: bytes) -> ParsedEpisode | None:
    """The compiled tier alone (None: it defers, or it is not built); for tests and benchmarks."""
    plain = plain_json(data)
    return None if plain is None else _compiled(plain)


def _compiled(plain: bytes) -> ParsedEpisode | None:
    if _reader is None or not plain.isascii():
        return None
    parsed = _reader.parse(plain)
    return None if parsed is None else _compiled_episode(parsed)


# the decoded struct, for decoders that hold a trajectory inside a larger message (the worker's announcement)
TrajectoryStruct = _Trajectory


def episode_of(raw: _Trajectory) -> ParsedEpisode | None:
    """The episode of a decoded `TrajectoryStruct`, or None to defer to pydantic (as `fast_episode`)."""
    if isinstance(raw.walls, msgspec.UnsetType) or not raw.sequence:
        return None
    grid = raw.grid
    if (grid is not None and isinstance(grid.x_orig, msgspec.UnsetType) and isinstance(grid.origin, list)
            and len(grid.origin) >= 3):
        return None  # the old origin array: reading.py maps it onto x_orig/y_orig/angle_orig first
    seq = raw.sequence
    n = len(seq)
    robots = [f.robot for f in seq]
    goals = [f.goal for f in seq]
    shapes = [r.shape for r in robots]
    if not {s.type for s in shapes} <= _SHAPES and not {s.type.lower() for s in shapes} <= _SHAPES:
        return None
    if any(g.pos_threshold is None or g.angle_threshold is None for g in goals):
        return None  # aliases or an error: reading.py decides
    # one list comprehension per column is several times faster than one loop appending tuples
    frame_cols = [[f.timestamp for f in seq], [r.x for r in robots], [r.y for r in robots],
                  [r.angle for r in robots], [s.length for s in shapes], [s.width for s in shapes],
                  [g.x for g in goals], [g.y for g in goals], [g.angle for g in goals],
                  [g.pos_threshold for g in goals], [g.angle_threshold for g in goals]]
    cols = np.array(frame_cols, dtype=float).reshape(11, n)
    people = [h for f in seq for h in f.people]
    n_people = [len(f.people) for f in seq]
    person_cols = [[h.id for h in people], [h.x for h in people], [h.y for h in people],
                   [h.angle for h in people]]
    objs = [o for f in seq for o in f.objects]
    n_objects = [len(f.objects) for f in seq]
    kinds = [o.shape.type for o in objs]
    if not set(kinds) <= _RECT_OR_CIRCLE:
        kinds = [k if k in _SHAPES else k.lower() for k in kinds]
        if not set(kinds) <= _RECT_OR_CIRCLE:
            return None  # an error, or a polygon the scorer rejects with its own message
    object_cols = [[o.x for o in objs], [o.y for o in objs], [o.angle for o in objs],
                   [o.shape.length for o in objs], [o.shape.width for o in objs],
                   [CIRCLE if k == "circle" else RECTANGLE for k in kinds]]
    people_a, people_mask = _pad(_rows(person_cols), n_people)
    objects_a, objects_mask = _pad(_rows(object_cols), n_objects)
    walls = np.asarray(raw.walls, dtype=float).reshape(-1, 4)
    circle = shapes[0].type.lower() == "circle"
    arrays = EpisodeArrays(cols[0].copy(), cols[1:6].T.copy(), cols[6:11].T.copy(), people_a, people_mask,
                           objects_a, objects_mask, walls, circle)
    return ParsedEpisode(arrays, raw.context_description, raw.label, True)


def _rows(columns: list[list[float]]) -> np.ndarray:
    """Per-entity columns (flat over frames) -> (entities, columns) array."""
    return np.array(columns, dtype=float).reshape(len(columns), -1).T


def _pad(rows: np.ndarray, counts: list[int] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-entity rows (flat over frames, in order) + per-frame counts -> (N, max count, width) and mask."""
    n, width = len(counts), rows.shape[1]
    m = int(max(counts)) if n else 0
    if len(rows) == n * m:  # the same number in every frame (none included): a reshape, no scatter
        return np.ascontiguousarray(rows.reshape(n, m, width)), np.ones((n, m), dtype=bool)
    mask = np.arange(m) < np.asarray(counts, dtype=np.int64)[:, None]
    out = np.zeros((n, m, width))
    out[mask] = rows  # row-major: frame by frame, in order
    return out, mask


def _compiled_episode(parsed: tuple[Any, ...]) -> ParsedEpisode:
    """The episode of `_reader.parse`'s flat float64 buffers (the same arrays `episode_of` builds, writable)."""
    frames_b, people_b, n_people_b, objects_b, n_objects_b, walls_b, circle, context, label = parsed
    frames = np.frombuffer(frames_b).reshape(-1, 11)
    people_a, people_mask = _pad(np.frombuffer(people_b).reshape(-1, 4), np.frombuffer(n_people_b).astype(np.int64))
    objects_a, objects_mask = _pad(np.frombuffer(objects_b).reshape(-1, 6),
                                   np.frombuffer(n_objects_b).astype(np.int64))
    arrays = EpisodeArrays(frames[:, 0].copy(), frames[:, 1:6].copy(), frames[:, 6:11].copy(), people_a,
                           people_mask, objects_a, objects_mask, np.frombuffer(walls_b).reshape(-1, 4).copy(),
                           bool(circle))
    return ParsedEpisode(arrays, context, label, True)


def parse_episode(data: bytes, name: str = "<input>") -> ParsedEpisode:
    """The episode of a trajectory file's bytes: the shortcut, else the pydantic path.

    data: the file's bytes (UTF-8 JSON, optionally with a BOM).
    name: prefix of error messages (a path, or a bus key).
    Raises what `trajectory_from_bytes` + `episode_arrays` raise: `UnreadableFileError`, `TrajectoryError`
    (invalid file) or `EpisodeRejected` (a polygon object), with the same messages.
    """
    fast = fast_episode(data)
    if fast is not None:
        return fast
    from socnav_stream.spec.reading import trajectory_from_bytes  # the pydantic path, only when needed

    traj = trajectory_from_bytes(data, name)
    return ParsedEpisode(episode_arrays(traj), traj.context_description, traj.label, False)


def read_episode_bytes(path: PathLike) -> bytes:
    """A trajectory file's bytes; raises the `UnreadableFileError` `read_trajectory` raises when it cannot."""
    try:
        with open(path, "rb") as fh:
            return fh.read()
    except OSError as exc:
        raise UnreadableFileError(f"{os.fspath(path)}: cannot read: {exc.strerror or exc}") from None


def load_episode(path: PathLike) -> ParsedEpisode:
    """`parse_episode` of a file; unreadable files raise the `UnreadableFileError` `read_trajectory` raises."""
    return parse_episode(read_episode_bytes(path), os.fspath(path))
