"""Reference mode rounds to float32 exactly where the reference does (SN26_SPEC §B.1), so it is bit-faithful.

The example file must give the shipped reference matrix bit for bit. The hand-built cases sit exactly on
the edges where the rounding decides: headings of exactly ±π, angle_threshold = π, positions on the
threshold circle. Each expected value is derived here from the float32 rule with `np.float32` and `math`
(never read back from the implementation); clean mode keeps plain float64 semantics.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import CONTEXT_CSV, EXAMPLE, MUSEUM, REFERENCE_NPY

from socnav_stream import load_table
from socnav_stream.features import compute_features, compute_steps, feature_matrix
from socnav_stream.features.fast import load_episode, parse_episode
from socnav_stream.features.names import INDEX
from socnav_stream.spec import read_trajectory

PI = math.pi
CTX = [40.0, 65.0, 35.0, 70.0, 85.0, 35.0, 70.0, 10.0, 5.0, 85.0]


def f32(v: float) -> float:
    """The §B.1 rounding point: float32 and back."""
    return float(np.float32(v))


def wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def norm(v: float, m: float) -> np.float32:
    return np.float32(min(max(v, -m), m) / m)


# ---------------------------------------------------------------- the shipped reference matrix


def test_example_equals_the_reference_matrix_bit_for_bit():
    museum = load_table(CONTEXT_CSV).lookup(MUSEUM)
    ref = np.load(REFERENCE_NPY)
    x = compute_features(read_trajectory(EXAMPLE), museum)
    assert x.dtype == np.float32 and x.shape == ref.shape == (84, 47)
    assert np.array_equal(x, ref), np.argwhere(x != ref)[:10].tolist()


def test_example_from_bytes_equals_the_reference_matrix_bit_for_bit():
    museum = load_table(CONTEXT_CSV).lookup(MUSEUM)
    episode = load_episode(EXAMPLE)
    assert episode.fast
    x = feature_matrix(compute_steps(episode.arrays), museum)
    assert np.array_equal(x, np.load(REFERENCE_NPY))


def test_every_rounding_point_matters_on_the_example():
    # float64 throughout (the pipeline before the correction) is close but not identical
    museum = load_table(CONTEXT_CSV).lookup(MUSEUM)
    ref = np.load(REFERENCE_NPY)
    x = compute_features(read_trajectory(EXAMPLE), museum)
    import socnav_stream.features.steps as steps_mod

    original = steps_mod.round32
    try:
        steps_mod.round32 = lambda a: np.asarray(a, dtype=np.float64)
        y = compute_features(read_trajectory(EXAMPLE), museum)
    finally:
        steps_mod.round32 = original
    assert np.array_equal(x, ref) and not np.array_equal(y, ref)
    assert np.abs(y - ref).max() <= 1e-6


# ---------------------------------------------------------------- hand-built edge cases


def frame(t: float, x: float, y: float, a: float, *, goal=(0.0, 0.0, 0.0), pos_th=0.3, ang_th=0.7) -> dict:
    gx, gy, ga = goal
    return {
        "timestamp": t,
        "robot": {"x": x, "y": y, "angle": a, "shape": {"type": "circle", "width": 0.5, "length": 0.5}},
        "goal": {"type": "go-to", "human": None, "x": gx, "y": gy, "angle": ga, "pos_threshold": pos_th,
                 "angle_threshold": ang_th},
        "people": [],
        "objects": [],
    }


def episode(last: dict, **kw) -> bytes:
    """Three frames 0.25 s apart (all kept): two far from the goal, then `last`."""
    import json

    frames = [frame(0.0, 5.0, 5.0, 0.0, **kw), frame(0.25, 4.0, 4.0, 0.0, **kw), {**last, "timestamp": 0.5}]
    return json.dumps({"sequence": frames, "walls": []}).encode()


def features(data: bytes, mode: str) -> np.ndarray:
    return feature_matrix(compute_steps(parse_episode(data).arrays, mode), CTX)  # type: ignore[arg-type]


@pytest.mark.parametrize("heading", [PI, -PI])
def test_heading_of_exactly_pi_wraps_like_the_reference(heading):
    data = episode(frame(0, 1.0, 0.0, heading))
    # reference: the stored heading is float32(±π), which lies just beyond ±π, so it wraps to the other side
    a32 = f32(heading)
    assert abs(a32) > PI
    expected_ref = norm(wrap(a32 - f32(0.0)), PI)
    assert expected_ref == (-1.0 if heading > 0 else 1.0)
    # clean: float64 ±π stays where atan2 puts it (sin(π) is a tiny positive number: +π; sin(-π): -π)
    expected_clean = norm(wrap(heading), PI)
    assert expected_clean == (1.0 if heading > 0 else -1.0)
    assert features(data, "reference")[-1, INDEX["robot_a"]] == expected_ref
    assert features(data, "clean")[-1, INDEX["robot_a"]] == expected_clean


@pytest.mark.parametrize("heading", [PI, -PI])
def test_angle_threshold_pi_with_heading_pi_succeeds_in_reference_only(heading):
    data = episode(frame(0, 0.0, 0.0, heading, ang_th=PI), ang_th=PI)
    # reference: |wrap(float32(±π))| = π - 8.7e-8 < float32(π) (the threshold is rounded too, upwards)
    err_ref = abs(wrap(f32(heading)))
    assert err_ref < PI < f32(PI)
    ref_success = float(0.0 < f32(0.3 + 0.1) and err_ref < f32(PI))
    assert ref_success == 1.0
    # clean: the angle error is exactly π, and π < π is false (strict test, §B.11)
    clean_success = float(abs(wrap(heading)) < PI)
    assert clean_success == 0.0
    ref, clean = features(data, "reference"), features(data, "clean")
    assert ref[-1, INDEX["success"]] == ref_success
    assert clean[-1, INDEX["success"]] == clean_success
    assert ref[-1, INDEX["goal_angle_threshold"]] == norm(f32(PI), PI) == 1.0


@pytest.mark.parametrize("x, y", [(0.3, 0.0), (0.3 - 1e-9, 0.0), (0.29999999, 0.0), (0.0, -0.3), (0.18, 0.24),
                                  (-0.24, 0.18), (0.3000000119, 0.0)])
def test_position_on_the_threshold_circle(x, y):
    pos_th = 0.2  # th_p = 0.2 + 0.1 = 0.30000000000000004 in float64
    data = episode(frame(0, x, y, 0.0, pos_th=pos_th), pos_th=pos_th)
    # reference: pose and goal rounded, the threshold rounded after the +0.1, then float64 arithmetic
    dx, dy = f32(x) - f32(0.0), f32(y) - f32(0.0)
    dist_ref = math.sqrt(dx * dx + dy * dy)
    th_ref = f32(pos_th + 0.1)
    expected_ref = float(dist_ref < th_ref)
    # clean: no rounding and no +0.1
    expected_clean = float(math.sqrt(x * x + y * y) < pos_th)
    ref, clean = features(data, "reference"), features(data, "clean")
    assert ref[-1, INDEX["success"]] == expected_ref
    assert ref[-1, INDEX["dist_goal"]] == norm(dist_ref, 10.0)
    assert ref[-1, INDEX["goal_pos_threshold"]] == norm(th_ref, 10.0)
    assert clean[-1, INDEX["success"]] == expected_clean


def test_threshold_circle_cases_really_straddle_the_rounding():
    # 0.3 in float32 is 0.30000001192..., which equals float32(0.2 + 0.1): on the circle, so no success,
    # although the float64 pipeline (0.3 < 0.30000000000000004) called it a success
    assert f32(0.3) == f32(0.2 + 0.1) and 0.3 < 0.2 + 0.1
    data = episode(frame(0, 0.3, 0.0, 0.0, pos_th=0.2), pos_th=0.2)
    assert features(data, "reference")[-1, INDEX["success"]] == 0.0
    data = episode(frame(0, 0.29999999, 0.0, 0.0, pos_th=0.2), pos_th=0.2)
    assert features(data, "reference")[-1, INDEX["success"]] == 1.0


def test_context_values_are_rounded_in_reference_mode_only():
    data = episode(frame(0, 1.0, 1.0, 0.0))
    ctx = [33.3] * 10
    ref = feature_matrix(compute_steps(parse_episode(data).arrays, "reference"), ctx)
    clean = feature_matrix(compute_steps(parse_episode(data).arrays, "clean"), ctx)
    assert ref[0, 37] == np.float32(f32(33.3) / 100.0)
    assert clean[0, 37] == np.float32(33.3 / 100.0)


# ---------------------------------------------------------------- §E.3: noise before the per-step metrics


def test_reference_noise_recomputes_the_pose_metrics():
    from socnav_stream.features.matrix import raw_matrix
    from socnav_stream.training import transforms

    steps = compute_steps(load_episode(EXAMPLE).arrays)
    m = raw_matrix(steps, CTX)
    rng = np.random.default_rng(5)
    out = transforms.random_noise(m, steps.t, rng, "reference", path_length=steps.path_length)
    assert np.all(out[:, 0] >= m[:, 0]) and np.all(out[:, 0] - m[:, 0] < 0.1)
    dist = np.hypot(out[:, 0], out[:, 1])
    np.testing.assert_allclose(out[:, INDEX["dist_goal"]], dist, rtol=1e-12)
    assert not np.allclose(out[:, INDEX["dist_goal"]], m[:, INDEX["dist_goal"]])
    success = (dist < m[:, INDEX["goal_pos_threshold"]]) & (np.abs(np.arctan2(np.sin(out[:, 2]), np.cos(out[:, 2])))
                                                            < m[:, INDEX["goal_angle_threshold"]])
    np.testing.assert_array_equal(out[:, INDEX["success"]], success.astype(float))
    with np.errstate(divide="ignore"):  # step 0: nothing travelled yet, d/0 = inf -> 1
        expected_eff = np.clip(dist[0] / steps.path_length, 0.0, 1.0)
    np.testing.assert_allclose(out[:, INDEX["path_efficiency_ratio"]], expected_eff, rtol=1e-12)
    untouched = [j for j in range(47) if j not in (0, 1, 2, INDEX["dist_goal"], INDEX["success"],
                                                   INDEX["path_efficiency_ratio"])]
    np.testing.assert_array_equal(out[:, untouched], m[:, untouched])  # velocities too (the reference's bug)


def test_noise_can_flip_success():
    from socnav_stream.features.matrix import raw_matrix
    from socnav_stream.training import transforms

    # the robot ends 0.05 m outside the success radius (0.3 + 0.1) on the -x side: +U·0.1 m on x can carry it in
    data = episode(frame(0, -0.45, 0.0, 0.0, pos_th=0.3), pos_th=0.3)
    steps = compute_steps(parse_episode(data).arrays)
    m = raw_matrix(steps, CTX)
    assert m[-1, INDEX["success"]] == 0.0
    flips = 0
    for seed in range(20):
        out = transforms.random_noise(m, steps.t, np.random.default_rng(seed), "reference",
                                      path_length=steps.path_length)
        flips += int(out[-1, INDEX["success"]] == 1.0)
    assert 0 < flips < 20
