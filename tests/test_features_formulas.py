"""Hand-computed checks of the SN26 per-step feature formulas (SN26_SPEC §B.1–§B.13, §G.3, §I).

Every expected value below is worked out by hand from the spec formulas (the derivation is in the
comment next to it), never pasted from the implementation. Trajectories are tiny and hand-made; the
only external data is the shared example file (§B.2 / §J.1 acceptance checks).

Conventions used in the comments:
  * RECT robot = rectangle, length 0.6, width 0.8  ->  r_d = 0.6/2 = 0.3 (distances, §B.4) and
    R = 0.3 + sqrt(0.6² + 0.8²)/2 = 0.3 + 0.5 = 0.8 (TTC, §B.5).  Human edge distance = |C| − 0.6.
  * DISC robot = circle of diameter 0.5  ->  r_d = 0.25; edge distance to a human = |C| − 0.55.
  * The reference 64-gon (shapely `Point.buffer`, 16 segments per quarter) has vertices at world angles
    k·π/32, so a direction k·π/32 from the centre hits a vertex (exact radius) and k·π/32 + π/64 hits an
    edge midpoint (apothem r·cos(π/64)).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from socnav_stream.errors import ContextError, EpisodeRejected
from socnav_stream.features import (
    FEATURE_MAXIMA,
    FEATURE_NAMES,
    analytic_metrics,
    compute_features,
    compute_steps,
    episode_arrays,
    normalise,
    subsample,
)
from socnav_stream.features.steps import SOCIAL_B
from socnav_stream.spec import Trajectory, read_trajectory

PI = math.pi
INF = math.inf
COL = {name: j for j, name in enumerate(FEATURE_NAMES)}
DATA = Path(__file__).resolve().parent / "data"  # the project's copy of the shared example (tests/data/README.md)
CTX = [0.0, 5.0, 10.0, 25.0, 50.0, 75.0, 90.0, 95.0, 99.0, 100.0]


# --------------------------------------------------------------------------------------------------
# builders


def shape(kind: str = "circle", length: float = 0.5, width: float | None = None) -> dict:
    return {"type": kind, "width": length if width is None else width, "length": length}


DISC = shape("circle", 0.5)
RECT = shape("rectangle", 0.6, 0.8)


# A far-away bystander (>= 90 m from every robot pose used here, so no threshold, cap or count ever sees
# it). `frame()` adds it unless `people` is given (it was a workaround for a since-fixed crash on episodes
# with nobody at all, which the tests at the end now cover); tests that need "nobody" at a step pass
# people=() for that frame.
FAR = (99, 60.0, 80.0)


def frame(t, x=0.0, y=0.0, a=0.0, *, people=None, objects=(), goal=(5.0, 5.0, 0.0), pos_th=0.3, ang_th=0.7,
          robot=DISC) -> dict:
    gx, gy, ga = goal
    if people is None:
        people = [FAR]
    return {
        "timestamp": t,
        "robot": {"x": x, "y": y, "angle": a, "speed_x": 0.0, "speed_y": 0.0, "speed_a": 0.0, "shape": robot},
        "goal": {"type": "go-to", "human": None, "x": gx, "y": gy, "angle": ga,
                 "pos_threshold": pos_th, "angle_threshold": ang_th},
        "people": [{"id": pid, "x": px, "y": py, "angle": 0.0} for pid, px, py in people],
        "objects": list(objects),
    }


def circle_obj(x, y, length, width=None) -> dict:
    return {"id": 1, "type": "plant", "x": x, "y": y, "angle": 0.0, "shape": shape("circle", length, width)}


def rect_obj(x, y, angle, length, width) -> dict:
    return {"id": 2, "type": "table", "x": x, "y": y, "angle": angle, "shape": shape("rectangle", length, width)}


def traj(frames, walls=()) -> Trajectory:
    return Trajectory.model_validate({"sequence": frames, "walls": [list(w) for w in walls]})


def steps(frames, mode="reference", walls=()):
    return compute_steps(episode_arrays(traj(frames, walls)), mode)


def v(st, name) -> list[float]:
    return st.values[name].tolist()


def approx(x, rel=3e-7, abs=1e-7):
    # reference mode stores the stage-2 quantities as float32 (SN26_SPEC §B.1): a few float32 ulps, and
    # float32(π/2) etc. leave ~1e-7 where a float64 rotation gives 0 (bit-level checks: test_features_float32)
    return pytest.approx(x, rel=rel, abs=abs)


# --------------------------------------------------------------------------------------------------
# §B.2 sub-sampling


def test_subsample_float_fragile_ge():
    # 0.1 - (-inf) keeps 0; 0.2-0.1 = 0.1 >= 0.1 keeps 1; 0.3-0.2 = 0.09999999999999998 < 0.1 skips 2;
    # 0.4 is the last frame (kept anyway; 0.4-0.2 = 0.2).
    t = np.array([0.1, 0.2, 0.3, 0.4])
    assert 0.3 - 0.2 < 0.1  # the IEEE fact the reference trips over
    assert subsample(t).tolist() == [0, 1, 3]
    # clean mode: 1e-9 tolerance keeps every ~0.1 s frame
    assert subsample(t, mode="clean").tolist() == [0, 1, 2, 3]


def test_subsample_longer_float_sequence():
    # 0 keep; .1-0=.1 keep; .2-.1=.1 keep; .3-.2=.0999.. skip; .4-.2=.2 keep; .5-.4=.0999.. skip; .6 last.
    t = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    assert subsample(t).tolist() == [0, 1, 2, 4, 6]
    assert subsample(t, mode="clean").tolist() == list(range(7))


def test_subsample_first_and_last_always_kept():
    # 0.05 and 0.08 are both < 0.1 after t=0, but the last raw frame is always kept (short last Δt).
    assert subsample(np.array([0.0, 0.05, 0.08])).tolist() == [0, 2]
    assert subsample(np.array([5.0, 5.01])).tolist() == [0, 1]
    # exactly 0.1 passes (>=); 0.15-0.1 = 0.04999.. skips; 0.25 last
    assert subsample(np.array([0.0, 0.1, 0.15, 0.25])).tolist() == [0, 1, 3]
    st = steps([frame(0.0), frame(0.05), frame(0.08)])
    assert st.index.tolist() == [0, 2]
    assert st.t.tolist() == [0.0, 0.08]


def test_example_trajectory_keeps_84_steps():
    path = DATA / "example_trajectory.json"
    tr = read_trajectory(path)  # robot shape "Circle" (capitalised) must be accepted
    st = compute_steps(episode_arrays(tr), "reference")
    assert st.n == 84
    assert st.index[0] == 0 and st.index[-1] == 131
    gaps = np.diff(st.t)
    assert int(np.sum(gaps < 0.15)) == 35 and int(np.sum(gaps > 0.15)) == 48
    assert v(st, "wall_exists") == [1.0] * 84
    assert v(st, "hum_exists") == [1.0] * 84
    assert st.values["speed_x"][0] == 0.0 and st.values["speed_y"][0] == 0.0 and st.values["speed_a"][0] == 0.0
    assert st.values["step_ratio"][-1] == 1.0
    assert v(st, "episode_end") == [0.0] * 83 + [1.0]


def test_example_trajectory_matches_reference_matrix():
    path, ref = DATA / "example_trajectory.json", DATA / "example_trajectory.reference-features.npy"
    # "A delivery robot is navigating in a museum." row of anthropic_claude_context.csv
    with open(DATA / "anthropic_claude_context.csv", newline="") as fh:
        wanted = "A delivery robot is navigating in a museum."
        row = next(r for r in csv.DictReader(fh) if r["context"].rstrip() == wanted)
    ctx = [float(row[name]) for name in FEATURE_NAMES[37:]]
    assert ctx == [40, 65, 35, 70, 85, 35, 70, 10, 5, 85]
    got = compute_features(read_trajectory(path), ctx, "reference")
    expected = np.load(ref)
    assert got.shape == expected.shape == (84, 47)
    np.testing.assert_allclose(got, expected, atol=1e-5, rtol=0)


# --------------------------------------------------------------------------------------------------
# §B.3 velocities, §B.8 accelerations

# t = 0, 0.05, 0.1, 0.15 -> kept raw [0, 2, 3] (0.05 < 0.1 skipped, 0.1-0 = 0.1 kept, 0.15 last).
# goal (5, 0, 0): the goal frame is the world frame shifted by -5 in x (c = 1, s = -0).
VEL_FRAMES = [
    frame(0.00, 0.00, 0.00, 0.0, goal=(5.0, 0.0, 0.0)),
    frame(0.05, 0.01, 0.02, 0.1, goal=(5.0, 0.0, 0.0)),
    frame(0.10, 0.03, 0.02, 3.1, goal=(5.0, 0.0, 0.0)),
    frame(0.15, 0.04, 0.00, -3.1, goal=(5.0, 0.0, 0.0)),
]


def test_velocity_reference_uses_previous_raw_frame():
    st = steps(VEL_FRAMES, "reference")
    assert st.index.tolist() == [0, 2, 3]
    # step 0: Δt = t0 - (-inf) = inf -> exactly 0
    assert st.values["speed_x"][0] == 0.0 and st.values["speed_y"][0] == 0.0 and st.values["speed_a"][0] == 0.0
    # step 1 (raw 2, raw prev = raw 1, Δt = 0.05): vx = (0.03-0.01)/0.05 = 0.4, vy = 0, ω = wrap(3.0)/0.05 = 60
    # step 2 (raw 3, raw prev = raw 2, Δt = 0.05): vx = 0.01/0.05 = 0.2, vy = -0.02/0.05 = -0.4,
    #   ω = wrap(-3.1 - 3.1)/0.05 = (2π - 6.2)/0.05 = 1.66370614...
    assert v(st, "speed_x") == approx([0.0, 0.4, 0.2])
    assert v(st, "speed_y") == approx([0.0, 0.0, -0.4])
    assert v(st, "speed_a") == approx([0.0, 60.0, (2 * PI - 6.2) / 0.05])
    # a_0 = 0; a_k = Δv/Δt over KEPT steps: t = 0, 0.1, 0.15
    # ax = [0, (0.4-0)/0.1 = 4, (0.2-0.4)/0.05 = -4]; ay = [0, 0, (-0.4-0)/0.05 = -8]
    assert v(st, "acceleration_x") == approx([0.0, 4.0, -4.0])
    assert v(st, "acceleration_y") == approx([0.0, 0.0, -8.0])
    # goal frame: x' = x - 5
    assert v(st, "robot_x") == approx([-5.0, -4.97, -4.96])
    assert v(st, "robot_y") == approx([0.0, 0.02, 0.0])


def test_velocity_clean_uses_previous_kept_frame():
    st = steps(VEL_FRAMES, "clean")
    assert st.index.tolist() == [0, 2, 3]
    # step 1 (prev kept raw 0, Δt = 0.1): vx = 0.03/0.1 = 0.3, vy = 0.02/0.1 = 0.2, ω = 3.1/0.1 = 31
    # step 2 (prev kept raw 2): same as reference
    assert v(st, "speed_x") == approx([0.0, 0.3, 0.2])
    assert v(st, "speed_y") == approx([0.0, 0.2, -0.4])
    assert v(st, "speed_a") == approx([0.0, 31.0, (2 * PI - 6.2) / 0.05])
    # ax = [0, 0.3/0.1 = 3, (0.2-0.3)/0.05 = -2]; ay = [0, 0.2/0.1 = 2, (-0.4-0.2)/0.05 = -12]
    assert v(st, "acceleration_x") == approx([0.0, 3.0, -2.0])
    assert v(st, "acceleration_y") == approx([0.0, 2.0, -12.0])


def test_first_step_velocity_exactly_zero_with_nonzero_pose():
    st = steps([frame(0.0, 3.0, -2.0, 2.5), frame(1.0, 4.0, -2.0, 2.5)])
    for name in ("speed_x", "speed_y", "speed_a", "acceleration_x", "acceleration_y"):
        assert st.values[name][0] == 0.0
    assert st.values["speed_x"][1] == approx(1.0)


# --------------------------------------------------------------------------------------------------
# §B.7 goal frame


def test_goal_frame_rotated_goal_nonzero_position():
    # goal g = (1, 2, π/2): c = cos(-π/2) ≈ 0, s = sin(-π/2) = -1; x' = dy, y' = -dx (dx = x-1, dy = y-2)
    g = (1.0, 2.0, PI / 2)
    frames = [
        frame(0.0, 0.0, 2.0, -3.0, goal=g),
        frame(0.5, 0.0, 2.5, -3.0, goal=g),
        frame(1.0, 1.0, 3.0, 2.0, goal=g),
    ]
    st = steps(frames)
    # step0: d = (-1, 0) -> (0, 1);  step1: d = (-1, 0.5) -> (0.5, 1);  step2: d = (0, 1) -> (1, 0)
    assert v(st, "robot_x") == approx([0.0, 0.5, 1.0])
    assert v(st, "robot_y") == approx([1.0, 1.0, 0.0])
    # θ' = wrap(θ - π/2): wrap(-3 - π/2) = 3π/2 - 3 = 1.71238898...; wrap(2 - π/2) = 0.42920367...
    assert v(st, "robot_a") == approx([1.5 * PI - 3.0, 1.5 * PI - 3.0, 2.0 - PI / 2])
    # world v: step1 (0, 0.5/0.5) = (0, 1) -> v' = (vx c - vy s, vx s + vy c) = (1, 0)
    #          step2 (1/0.5, 0.5/0.5) = (2, 1) -> v' = (1, -2)
    assert v(st, "speed_x") == approx([0.0, 1.0, 1.0])
    assert v(st, "speed_y") == approx([0.0, 0.0, -2.0])
    # ω is not rotated: step2 ω = wrap(2 - (-3))/0.5 = (5 - 2π)/0.5 = -2.56637...
    assert v(st, "speed_a") == approx([0.0, 0.0, (5.0 - 2 * PI) / 0.5])
    # accelerations of the goal-frame velocities: ax' = [0, 1/0.5 = 2, 0]; ay' = [0, 0, -2/0.5 = -4]
    assert v(st, "acceleration_x") == approx([0.0, 2.0, 0.0], abs=1e-6)  # float32(π/2): ~2e-7 (§B.1)
    assert v(st, "acceleration_y") == approx([0.0, 0.0, -4.0], abs=1e-6)
    # dist_goal = |(x', y')| = [1, sqrt(1.25), 1]
    assert v(st, "dist_goal") == approx([1.0, math.sqrt(1.25), 1.0])
    # normalised: robot_x / 10, robot_a / π, speed_y / 2 (-1 at step 2), acceleration_y clamped to -3 -> -1
    m = compute_features(traj(frames), CTX)
    assert m[:, COL["robot_x"]].tolist() == approx([0.0, 0.05, 0.1], rel=1e-6, abs=1e-7)
    assert m[:, COL["robot_a"]].tolist() == approx([(1.5 * PI - 3) / PI] * 2 + [(2 - PI / 2) / PI], rel=1e-6)
    assert m[:, COL["speed_y"]].tolist() == approx([0.0, 0.0, -1.0], rel=1e-6, abs=1e-7)
    assert m[:, COL["acceleration_x"]].tolist() == approx([0.0, 2.0 / 3.0, 0.0], rel=1e-6, abs=1e-7)
    assert m[:, COL["acceleration_y"]].tolist() == approx([0.0, 0.0, -1.0], rel=1e-6, abs=1e-7)


def test_goal_frame_uses_each_steps_goal_and_wraps_angle():
    # step1 goal (10, 0, π): c = -1, s ≈ 0; robot (9, 1): d = (-1, 1) -> x' = 1, y' = -1
    # θ' = wrap(0.5 - π) = 0.5 - π; world v = (8, 0)/1 -> v' = (8c, 8s) = (-8, 0)
    st = steps([frame(0.0, 1.0, 1.0, 0.0, goal=(0.0, 0.0, 0.0)), frame(1.0, 9.0, 1.0, 0.5, goal=(10.0, 0.0, PI))])
    assert v(st, "robot_x") == approx([1.0, 1.0])
    assert v(st, "robot_y") == approx([1.0, -1.0])
    assert v(st, "robot_a") == approx([0.0, 0.5 - PI])
    assert v(st, "speed_x") == approx([0.0, -8.0])
    assert v(st, "speed_y") == approx([0.0, 0.0], abs=1e-6)  # 8 · sin(-float32(π)) = 7e-7 in reference mode
    # robot_a wrap the other way: θ = 3.0, g_θ = -1.0 -> 4.0 - 2π = -2.2831853
    st = steps([frame(0.0, a=3.0, goal=(1.0, 0.0, -1.0)), frame(1.0, a=3.0, goal=(1.0, 0.0, -1.0))])
    assert v(st, "robot_a") == approx([4.0 - 2 * PI] * 2)


# --------------------------------------------------------------------------------------------------
# §B.4 human distances


def test_human_distance_edge_to_edge_rectangular_robot_width_ignored():
    robot = shape("rectangle", 0.6, 2.0)  # r_d = 0.3 (width 2.0 ignored; width/2 would give 0.7)
    st = steps([
        frame(0.0, people=[(1, 2.0, 0.0)], robot=robot),
        frame(1.0, people=[(1, 0.5, 0.0), (2, 0.0, 1.5)], robot=robot),
    ])
    # step0: 2 - (0.3 + 0.3) = 1.4;  step1: max(0, 0.5 - 0.6) = 0 (and the other one 1.5 - 0.6 = 0.9)
    assert v(st, "dist_nearest_hum") == approx([1.4, 0.0])
    assert v(st, "hum_collision_flag") == [0.0, 1.0]


# --------------------------------------------------------------------------------------------------
# §B.4 object distances

PHI = PI / 64  # a mid-edge direction of the 64-gon
CP, SP = math.cos(PHI), math.sin(PHI)
# robot DISC r = 0.25 at the origin, one object per frame.
OBJECT_CASES = [
    # circle: length is the DIAMETER (r_o = 0.2), width ignored; along +x both 64-gons meet vertex to
    # vertex: 1 - 0.25 - 0.2 = 0.55 in both modes
    (circle_obj(1.0, 0.0, 0.4, width=1.0), 0.55, 0.55),
    # circle at angle π/64, centre distance 1: both 64-gons face each other with parallel mid-edges at
    # their apothems -> 1 - (0.25 + 0.2)·cos(π/64); exact 0.55
    (circle_obj(CP, SP, 0.4), 1.0 - 0.45 * CP, 0.55),
    # axis-aligned rectangle, near face x = 0.8, robot vertex at (0.25, 0): 0.55 both
    (rect_obj(1.0, 0.0, 0.0, 0.4, 0.2), 0.55, 0.55),
    # rectangle at angle π/64 facing the robot: near face at 0.8 along φ; robot mid-edge at 0.25·cos(π/64)
    # -> gap larger than exact by 0.25·(1 - cos(π/64)) = 3.01e-4
    (rect_obj(CP, SP, PHI, 0.4, 0.2), 0.8 - 0.25 * CP, 0.55),
    # rotated by π/2: the length (2.0) now runs along world y, width 0.4 along x: near face x = 0.8 -> 0.55
    (rect_obj(1.0, 0.0, PI / 2, 2.0, 0.4), 0.55, 0.55),
    # the same rectangle unrotated reaches x = 0 -> overlaps the robot -> 0
    (rect_obj(1.0, 0.0, 0.0, 2.0, 0.4), 0.0, 0.0),
    # unit square rotated 45° at (2, 0): nearest corner (2 - √2/2, 0) on the +x axis -> vertex to corner
    (rect_obj(2.0, 0.0, PI / 4, 1.0, 1.0), 2.0 - math.sqrt(0.5) - 0.25, 2.0 - math.sqrt(0.5) - 0.25),
    # circle overlapping the robot -> 0
    (circle_obj(0.3, 0.0, 0.2), 0.0, 0.0),
    # along -y: robot vertex k=48 and object vertex k=16 -> 1 - 0.25 - 0.25 = 0.5 both
    (circle_obj(0.0, -1.0, 0.5), 0.5, 0.5),
    # rectangle (1.5, 0.5), angle 0.3, L 1, W 0.4: origin in local coords lx = -(1.5cos.3 + .5sin.3),
    # ly = 1.5 sin.3 - .5 cos.3 = -0.0344 (inside ±0.2), so the near face is the -x face at distance
    # D = 1.5cos.3 + .5sin.3 - 0.5 along direction 0.3. Exact: D - 0.25. 64-gon support along 0.3 is the
    # vertex k = 3 (3π/32 = 0.2945): 0.25·cos(0.3 - 3π/32).
    (rect_obj(1.5, 0.5, 0.3, 1.0, 0.4),
     1.5 * math.cos(0.3) + 0.5 * math.sin(0.3) - 0.5 - 0.25 * math.cos(0.3 - 3 * PI / 32),
     1.5 * math.cos(0.3) + 0.5 * math.sin(0.3) - 0.5 - 0.25),
]


@pytest.mark.parametrize("mode", ["reference", "clean"])
def test_object_distances(mode):
    frames = [frame(float(k), objects=[case[0]]) for k, case in enumerate(OBJECT_CASES)]
    st = steps(frames, mode)
    expected = [c[1] if mode == "reference" else c[2] for c in OBJECT_CASES]
    rel = 1.2e-7 if mode == "reference" else 1e-9  # reference: distances stored as float32 (§B.1)
    assert v(st, "dist_nearest_obj") == approx(expected, rel=rel, abs=1e-12)
    assert v(st, "object_collision_flag") == [1.0 if e == 0.0 else 0.0 for e in expected]


def test_reference_object_distance_exceeds_exact_by_64gon_gap():
    st_ref = steps([frame(0.0, objects=[OBJECT_CASES[3][0]]), frame(1.0)], "reference")
    st_cln = steps([frame(0.0, objects=[OBJECT_CASES[3][0]]), frame(1.0)], "clean")
    gap = st_ref.values["dist_nearest_obj"][0] - st_cln.values["dist_nearest_obj"][0]
    assert gap == approx(0.25 * (1 - math.cos(PI / 64)), rel=0, abs=1e-7)  # 3.0114e-4 m (reference: float32)
    # no object in frame 1 -> +inf -> normalised 1.0
    assert st_ref.values["dist_nearest_obj"][1] == INF


def test_object_polygon_rejected_and_case_folded_types_accepted():
    base = {"walls": [], "sequence": [frame(0.0), frame(1.0)]}
    poly = json.loads(json.dumps(base))
    poly["sequence"][0]["objects"] = [{"id": 1, "type": "table", "x": 1.0, "y": 0.0, "angle": 0.0,
                                       "shape": {"type": "polygon", "width": 1.0, "length": 1.0,
                                                 "points": [[0, 0], [1, 0], [0, 1]]}}]
    with pytest.raises(EpisodeRejected):
        compute_steps(episode_arrays(read_trajectory(poly)))
    with pytest.raises(EpisodeRejected):
        compute_features(read_trajectory(poly), CTX, "clean")
    caps = json.loads(json.dumps(base))
    caps["sequence"][0]["objects"] = [dict(circle_obj(1.0, 0.0, 0.4), shape=shape("Circle", 0.4))]
    caps["sequence"][0]["robot"]["shape"]["type"] = "Circle"
    st = compute_steps(episode_arrays(read_trajectory(caps)))
    assert st.values["dist_nearest_obj"][0] == approx(0.55)


# --------------------------------------------------------------------------------------------------
# §B.4 walls

WALL_X1 = [1.0, -10.0, 1.0, 10.0]  # vertical wall x = 1
WALL_FAR = [-10.0, 5.0, 10.0, 5.0]  # y = 5, 4.75 m away: never the minimum


def test_wall_distance_rounding_and_collision():
    xs = [0.0, 0.0133, 0.746, 0.7, 0.9, 0.2]
    st_ref = steps([frame(float(k), x) for k, x in enumerate(xs)], "reference", walls=[WALL_X1, WALL_FAR])
    st_cln = steps([frame(float(k), x) for k, x in enumerate(xs)], "clean", walls=[WALL_X1, WALL_FAR])
    # the 64-gon vertex at angle 0 touches the wall first, so unrounded = exact = 1 - x - 0.25:
    # [0.75, 0.7367, 0.004, 0.05, -0.15 -> 0, 0.55]; reference rounds to 0.01: 0.7367 -> 0.74, 0.004 -> 0
    assert v(st_ref, "dist_wall") == approx([0.75, 0.74, 0.0, 0.05, 0.0, 0.55])
    assert v(st_cln, "dist_wall") == approx([0.75, 0.7367, 0.004, 0.05, 0.0, 0.55])
    # clearance < 5 mm is a wall collision in reference mode only
    assert v(st_ref, "wall_collision_flag") == [0.0, 0.0, 1.0, 0.0, 1.0, 0.0]
    assert v(st_cln, "wall_collision_flag") == [0.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    assert v(st_ref, "wall_exists") == [1.0] * 6


def test_wall_distance_64gon_before_rounding():
    # wall perpendicular to direction π/64 at distance D = 0.9548 from the robot centre (DISC r = 0.25)
    # exact 0.9548 - 0.25 = 0.7048; 64-gon mid-edge: 0.9548 - 0.25·cos(π/64) = 0.705101 -> rounds to 0.71
    d = 0.9548
    px, py = d * CP, d * SP
    wall = [px + 2 * SP, py - 2 * CP, px - 2 * SP, py + 2 * CP]
    st_ref = steps([frame(0.0), frame(1.0)], "reference", walls=[wall])
    st_cln = steps([frame(0.0), frame(1.0)], "clean", walls=[wall])
    assert v(st_ref, "dist_wall") == approx([0.71, 0.71])
    assert v(st_cln, "dist_wall") == approx([0.7048, 0.7048])


def test_no_walls():
    st = steps([frame(0.0), frame(1.0)])
    assert v(st, "wall_exists") == [0.0, 0.0]
    assert v(st, "dist_wall") == [INF, INF]
    assert v(st, "wall_collision_flag") == [0.0, 0.0]
    m = compute_features(traj([frame(0.0), frame(1.0)]), CTX)
    assert m[:, COL["dist_wall"]].tolist() == [1.0, 1.0]
    assert m[:, COL["wall_exists"]].tolist() == [0.0, 0.0]


# --------------------------------------------------------------------------------------------------
# §B.5 TTC, fear, panic
# RECT robot moves (-0.5, 0) -> (0, 0) in 0.5 s: v_r = (1, 0); R = 0.8; person id 1 from prev -> cur.
# V = v_r - v_h, C = p_h - p_r.

TTC_CASES = {
    # |C|² = 0.49 < 0.64: overlap -> ttc 0, fear 10 (edge distance 0.7 - 0.6 = 0.1 is not a collision)
    "overlap": ((0.7, 0.0), (0.7, 0.0), 0.0, 10.0, 0.0),
    # still overlapping with R = 0.8 (not 0.6 = r_d + r_h): |C|² = 0.6241 < 0.64
    "overlap-ttc-radius": ((0.79, 0.0), (0.79, 0.0), 0.0, 10.0, 0.0),
    # static person ahead: C·V = 3, f = 9 - (9 - 0.64) = 0.64, ttc = (3 - 0.8)/1 = 2.2
    "hit-static": ((3.0, 0.0), (3.0, 0.0), 2.2, 1 / 2.2, 0.0),
    # person walking at -1 m/s: V = (2, 0), C·V = 6, V·V = 4, f = 36 - 4·8.36 = 2.56, ttc = (6 - 1.6)/4 = 1.1
    "hit-both-moving": ((3.5, 0.0), (3.0, 0.0), 1.1, 1 / 1.1, 0.0),
    # oblique: C = (3, 0.5): C·C = 9.25, f = 9 - 8.61 = 0.39, ttc = 3 - √0.39
    "hit-oblique": ((3.0, 0.5), (3.0, 0.5), 3.0 - math.sqrt(0.39), 1 / (3.0 - math.sqrt(0.39)), 0.0),
    # pass-by: C = (3, 1): f = 9 - 9.36 < 0; g = √(10 - 9) = 1; margin 1 - 0.8 = 0.2 > 0.01;
    # panic = √(1/10)·1/0.2 = 5/√10
    "pass-by-panic": ((3.0, 1.0), (3.0, 1.0), INF, 0.0, 5 / math.sqrt(10)),
    # pass-by with margin 0.805 - 0.8 = 0.005 <= EPS: no panic
    "pass-by-no-panic": ((3.0, 0.805), (3.0, 0.805), INF, 0.0, 0.0),
    # moving away: C·V = -3 < 0 -> ttc -1 -> min ttc = +inf
    "moving-away": ((-3.0, 0.0), (-3.0, 0.0), INF, 0.0, 0.0),
    # perpendicular: C·V = 0 (not > 0) -> -1
    "perpendicular": ((0.0, 3.0), (0.0, 3.0), INF, 0.0, 0.0),
    # ttc = 0.85 - 0.8 = 0.05: 0.01 < ttc -> fear = 1/0.05 = 20 (> 10; clamped only by normalisation)
    "fear-above-10": ((0.85, 0.0), (0.85, 0.0), 0.05, 20.0, 0.0),
    # ttc = 0.805 - 0.8 = 0.005 <= EPS (and >= 0) -> fear 10
    "fear-eps": ((0.805, 0.0), (0.805, 0.0), 0.005, 10.0, 0.0),
}


@pytest.mark.parametrize("case", list(TTC_CASES))
def test_ttc_fear_panic(case):
    prev, cur, ttc, fear, panic = TTC_CASES[case]
    frames = [frame(0.0, -0.5, 0.0, people=[(1, *prev)], robot=RECT),
              frame(0.5, 0.0, 0.0, people=[(1, *cur)], robot=RECT)]
    st = steps(frames)
    assert st.values["min_time_to_collision"][1] == approx(ttc, rel=1e-9, abs=1e-12)
    assert st.values["min_time_to_collision2"][1] == approx(ttc * ttc, rel=1e-9, abs=1e-12)
    assert st.values["max_fear"][1] == approx(fear, rel=1e-9, abs=1e-12)
    assert st.values["max_panic"][1] == approx(panic, rel=1e-9, abs=1e-12)
    # step 0: V = 0, so only an overlap could give a value, and no prev position overlaps the robot at
    # (-0.5, 0) (|C| >= 1.2 > 0.8) -> ttc -1 -> +inf, fear 0, panic 0
    assert st.values["min_time_to_collision"][0] == INF
    assert st.values["max_fear"][0] == 0.0
    assert st.values["max_panic"][0] == 0.0
    # normalisation: min(ttc, 10)/10, fear and panic clamped to 10, inf -> 1.0
    m = compute_features(traj(frames), CTX)
    assert m[1, COL["min_time_to_collision"]] == approx(min(ttc, 10.0) / 10.0, rel=1e-6, abs=1e-7)
    assert m[1, COL["min_time_to_collision2"]] == approx(min(ttc * ttc, 100.0) / 100.0, rel=1e-6, abs=1e-7)
    assert m[1, COL["max_fear"]] == approx(min(fear, 10.0) / 10.0, rel=1e-6, abs=1e-7)
    assert m[1, COL["max_panic"]] == approx(min(panic, 10.0) / 10.0, rel=1e-6, abs=1e-7)


def test_ttc_radius_is_half_diagonal_plus_human_radius():
    # DISC robot (diameter 0.5): R = 0.3 + √(0.5² + 0.5²)/2 = 0.6536; person at 0.6: 0.36 < R² = 0.4271
    # -> overlap (ttc 0, fear 10) at step 0 although the edge distance is 0.6 - 0.55 = 0.05.
    frames = [frame(0.0, people=[(1, 0.6, 0.0)]), frame(1.0, people=[(1, 0.6, 0.0)])]
    st = steps(frames, "reference")
    assert v(st, "min_time_to_collision") == [0.0, 0.0]
    assert v(st, "max_fear") == [10.0, 10.0]
    assert v(st, "dist_nearest_hum") == approx([0.05, 0.05])
    # clean mode uses one radius (0.25 + 0.3 = 0.55): 0.36 > 0.3025 and V = 0 -> no ttc
    st = steps(frames, "clean")
    assert v(st, "min_time_to_collision") == [INF, INF]
    assert v(st, "max_fear") == [0.0, 0.0]


def test_ttc_uses_previous_kept_frame_for_robot_and_person():
    # t = 0, 0.05, 0.5 -> kept [0, 2]. The skipped raw frame has the person far away and the robot still.
    # TTC: v_r = 0.5/0.5 = 1, v_h = (3 - 3.5)/0.5 = -1 -> V = 2 -> ttc 1.1 (as "hit-both-moving").
    frames = [
        frame(0.0, -0.5, people=[(7, 3.5, 0.0)], robot=RECT),
        frame(0.05, -0.5, people=[(7, 100.0, 100.0)], robot=RECT),
        frame(0.5, 0.0, people=[(7, 3.0, 0.0)], robot=RECT),
    ]
    st = steps(frames)
    assert st.index.tolist() == [0, 2]
    assert st.values["min_time_to_collision"][1] == approx(1.1)
    # ...while the robot speed feature (reference) uses the raw frame: 0.5/0.45
    assert st.values["speed_x"][1] == approx(0.5 / 0.45)
    assert steps(frames, "clean").values["speed_x"][1] == approx(1.0)


def test_person_velocity_matched_by_id():
    # absent in the previous kept frame (another id there) -> v_h = 0 -> ttc = 2.2 (not 1.1)
    st = steps([frame(0.0, -0.5, people=[(8, 3.5, 0.0)], robot=RECT),
                frame(0.5, 0.0, people=[(9, 3.0, 0.0)], robot=RECT)])
    assert st.values["min_time_to_collision"][1] == approx(2.2)
    # the matching is by id, not by slot: id 1 is in slot 1 of the previous frame
    st = steps([frame(0.0, -0.5, people=[(2, 50.0, 50.0), (1, 3.5, 0.0)], robot=RECT),
                frame(0.5, 0.0, people=[(1, 3.0, 0.0)], robot=RECT)])
    assert st.values["min_time_to_collision"][1] == approx(1.1)
    # id 0 absent in the previous frame must not match a padded slot (padded at (0, 0) with id 0):
    # v_h = 0 -> ttc 2.2 (a padded match would give v_h = 6, V = -5 -> moving away -> inf)
    st = steps([frame(0.0, -0.5, people=[(1, 50.0, 50.0)], robot=RECT),
                frame(0.5, 0.0, people=[(0, 3.0, 0.0), (1, 50.0, 50.0)], robot=RECT)])
    assert st.values["min_time_to_collision"][1] == approx(2.2)


def test_duplicate_ids_use_first_entry_and_all_entries_count():
    # previous frame has id 5 twice: the FIRST (3.5, 0) gives v_h = -1 -> ttc 1.1; the second (3, 0)
    # would give v_h = 0 -> ttc 2.2.
    st = steps([frame(0.0, -0.5, people=[(5, 3.5, 0.0), (5, 3.0, 0.0)], robot=RECT),
                frame(0.5, 0.0, people=[(5, 3.0, 0.0)], robot=RECT)])
    assert st.values["min_time_to_collision"][1] == approx(1.1)
    # duplicates in the current frame are both kept for distances and counts:
    # (0.95, 0): d = 0.35 (A, B, C); (0, 1.1): d = 0.5 (B, C)
    st = steps([frame(0.0, people=[(5, 0.95, 0.0), (5, 0.0, 1.1)], robot=RECT),
                frame(1.0, people=[(5, 0.95, 0.0), (5, 0.0, 1.1)], robot=RECT)])
    assert v(st, "num_near_humansA") == [1.0, 1.0]
    assert v(st, "num_near_humansB") == [2.0, 2.0]
    assert v(st, "num_near_humansC") == [2.0, 2.0]
    assert v(st, "dist_nearest_hum") == approx([0.35, 0.35])
    # step 1, second entry (0, 1.1): C·V = 0 (both static) -> -1; first: V = 0 -> -1
    assert v(st, "min_time_to_collision") == [INF, INF]
    # at step 0 prev_frame is the frame itself and Δt = 0, so v_h = 0 even for a duplicate whose "first
    # entry" sits elsewhere: id 5 at (3, 0) and (2, 0), static robot -> V = 0 -> no ttc. (Differencing the
    # second entry against the first would give v_h = (-1, 0), V = (1, 0) and ttc = 2 - 0.8 = 1.2.)
    st = steps([frame(0.0, people=[(5, 3.0, 0.0), (5, 2.0, 0.0)], robot=RECT),
                frame(1.0, people=[(5, 3.0, 0.0), (5, 2.0, 0.0)], robot=RECT)])
    assert st.values["min_time_to_collision"][0] == INF


# --------------------------------------------------------------------------------------------------
# §B.6 masks


def test_people_and_objects_appear_and_disappear():
    # DISC robot static at the origin; P = 2 and O = 1, so padded slots sit at (0, 0) inside the robot.
    frames = [
        frame(0.0, people=()),
        frame(1.0, people=[(1, 2.0, 0.0), (2, 0.0, 3.0)], objects=[circle_obj(0.0, -1.0, 0.5)]),
        frame(2.0, people=[(2, 0.0, 1.0)]),
        frame(3.0, people=()),
    ]
    st = steps(frames)
    assert v(st, "hum_exists") == [0.0, 1.0, 1.0, 0.0]
    # step1: min(2 - 0.55, 3 - 0.55) = 1.45; step2: 1 - 0.55 = 0.45
    assert v(st, "dist_nearest_hum") == approx([INF, 1.45, 0.45, INF])
    assert v(st, "global_dist_nearest_hum") == approx([INF, 1.45, 0.45, 0.45])
    assert v(st, "hum_collision_flag") == [0.0] * 4
    assert v(st, "num_near_humansA") == [0.0] * 4  # 0.45 is not < 0.4
    assert v(st, "num_near_humansB") == [0.0, 0.0, 1.0, 0.0]
    assert v(st, "num_near_humansC") == [0.0, 0.0, 1.0, 0.0]
    assert v(st, "social_space_intrusionA") == [0.0] * 4
    assert v(st, "social_space_intrusionC") == [0.0, 0.0, 1.0, 0.0]
    # step2: id 2 moved (0, 3) -> (0, 1) in 1 s: v_h = (0, -2), robot static, V = (0, 2), C = (0, 1):
    # collinear hit -> ttc = (|C| - R)/|V| = (1 - (0.3 + √0.5/2))/2 = 0.17322; fear = 1/ttc.
    # step1: both people are new (v_h = 0) and the robot is static (V = 0) -> no ttc.
    ttc = (1.0 - (0.3 + math.sqrt(0.5) / 2)) / 2
    assert v(st, "min_time_to_collision") == approx([INF, INF, ttc, INF])
    assert v(st, "max_fear") == approx([0.0, 0.0, 1 / ttc, 0.0])
    # object only at step 1, straight below (-y): vertex to vertex 1 - 0.25 - 0.25 = 0.5
    assert v(st, "dist_nearest_obj") == approx([INF, 0.5, INF, INF])
    assert v(st, "object_collision_flag") == [0.0] * 4
    m = compute_features(traj(frames), CTX)
    assert m[:, COL["dist_nearest_hum"]].tolist() == approx([1.0, 0.145, 0.045, 1.0], rel=1e-6)
    assert m[:, COL["hum_exists"]].tolist() == [0.0, 1.0, 1.0, 0.0]
    assert m[:, COL["min_time_to_collision"]].tolist() == approx([1.0, 1.0, ttc / 10, 1.0], rel=1e-6)


# --------------------------------------------------------------------------------------------------
# §B.8 social space


def test_social_thresholds_counts_and_intrusions():
    assert SOCIAL_B == 0.4 * 1.5 == 0.6000000000000001
    # RECT robot (r_d = 0.3): edge distance = centre distance - 0.6
    frames = [
        # d = 0.1, 0.5, 0.7, 1.0 -> A: 1, B: 2, C: 3
        frame(0.0, people=[(1, 0.7, 0.0), (2, 0.0, 1.1), (3, -1.3, 0.0), (4, 0.0, -1.6)], robot=RECT),
        # d = 1.2 - 0.6 = 0.6 exactly (IEEE) -> < B = 0.6000000000000001 counts, < A does not; but the
        # reference stores d as float32(0.6) = 0.6000000238 (§B.1), which is not < B: B counts it in clean only
        frame(1.0, people=[(5, 1.2, 0.0)], robot=RECT),
        frame(2.0, people=[(6, 1.35, 0.0)], robot=RECT),  # d = 0.75: only C
        frame(3.0, people=[(7, 1.45, 0.0)], robot=RECT),  # d = 0.85: none
    ]
    st = steps(frames)
    assert st.values["dist_nearest_hum"][1] == float(np.float32(0.6)) > SOCIAL_B
    assert v(st, "num_near_humansA") == [1.0, 0.0, 0.0, 0.0]
    assert v(st, "num_near_humansB") == [2.0, 0.0, 0.0, 0.0]
    assert v(st, "num_near_humansC") == [3.0, 1.0, 1.0, 0.0]
    assert v(st, "num_near_humansA2") == [1.0, 0.0, 0.0, 0.0]
    assert v(st, "num_near_humansB2") == [4.0, 0.0, 0.0, 0.0]
    assert v(st, "num_near_humansC2") == [9.0, 1.0, 1.0, 0.0]
    assert v(st, "social_space_intrusionA") == [1.0, 0.0, 0.0, 0.0]
    assert v(st, "social_space_intrusionB") == [1.0, 0.0, 0.0, 0.0]
    assert v(st, "social_space_intrusionC") == [1.0, 1.0, 1.0, 0.0]
    clean = steps(frames, "clean")  # RECT robot: clean uses one radius (half-diagonal 0.5), so d = 0.4 there
    assert clean.values["dist_nearest_hum"][1] == approx(1.2 - 0.8, rel=1e-12)
    m = compute_features(traj(frames), CTX)
    assert m[:, COL["num_near_humansC"]].tolist() == approx([0.3, 0.1, 0.1, 0.0], rel=1e-6)
    assert m[:, COL["num_near_humansC2"]].tolist() == approx([0.09, 0.01, 0.01, 0.0], rel=1e-6)


# --------------------------------------------------------------------------------------------------
# §B.11 success

SUCCESS_CASES = [
    # (pos_threshold, angle_threshold, robot pose (goal at origin, angle 0), reference, clean)
    (0.2, 0.5, (0.25, 0.0, 0.0), 1.0, 0.0),  # 0.25 < 0.2 + 0.1 (reference only)
    (0.4, 0.5, (0.5, 0.0, 0.0), 0.0, 0.0),  # 0.4 + 0.1 = 0.5 exactly; 0.5 < 0.5 is false
    (0.4, 0.5, (0.49, 0.0, 0.0), 1.0, 0.0),
    (0.4, 0.5, (0.0, 0.0, 0.5), 0.0, 0.0),  # angle error 0.5, strict < 0.5 fails
    (0.4, 0.5, (0.0, 0.0, -0.49), 1.0, 1.0),
    # error exactly π, threshold π: fails in clean; the reference stores float32(π) > π for both the heading
    # and the threshold, and the wrapped error π - 8.7e-8 < float32(π) passes (§B.1)
    (0.4, PI, (0.0, 0.0, PI), 1.0, 0.0),
    (0.4, PI, (0.0, 0.1, 3.0), 1.0, 1.0),  # threshold π: any error < π passes
    (0.4, 3.5, (0.0, 0.0, PI), 1.0, 1.0),  # threshold > π: always passes the angle test
    (0.4, 0.0, (0.0, 0.0, 0.0), 0.0, 0.0),  # angle_threshold 0 never succeeds, even exactly on the goal
]


@pytest.mark.parametrize("pos_th, ang_th, pose, ref, clean", SUCCESS_CASES)
def test_success(pos_th, ang_th, pose, ref, clean):
    frames = [frame(float(k), *pose, goal=(0.0, 0.0, 0.0), pos_th=pos_th, ang_th=ang_th) for k in range(2)]
    st_ref, st_cln = steps(frames, "reference"), steps(frames, "clean")
    assert v(st_ref, "success") == [ref, ref]
    assert v(st_cln, "success") == [clean, clean]
    assert v(st_ref, "goal_pos_threshold") == approx([pos_th + 0.1] * 2)
    assert v(st_cln, "goal_pos_threshold") == approx([pos_th] * 2)
    assert v(st_ref, "goal_angle_threshold") == [float(np.float32(ang_th))] * 2
    m = compute_features(traj(frames), CTX)
    assert m[0, COL["goal_angle_threshold"]] == approx(min(ang_th, PI) / PI, rel=1e-6)
    assert m[0, COL["goal_pos_threshold"]] == approx((pos_th + 0.1) / 10, rel=1e-6)


def test_success_with_moving_goal_frame():
    # goal (2, 1, π/2), pos 0.2 -> 0.3; robot (2, 1.25) at angle π/2 + 0.3: dist 0.25, error 0.3 < 0.5
    g = (2.0, 1.0, PI / 2)
    st = steps([frame(0.0, 0.0, 0.0, 0.0, goal=g, pos_th=0.2, ang_th=0.5),
                frame(1.0, 2.0, 1.25, PI / 2 + 0.3, goal=g, pos_th=0.2, ang_th=0.5)])
    assert v(st, "success") == [0.0, 1.0]
    assert v(st, "dist_goal") == approx([math.sqrt(5.0), 0.25])


# --------------------------------------------------------------------------------------------------
# §B.8 path efficiency, step ratio, episode end, running minimum


def test_path_efficiency():
    # goal at the origin, d0 = 3; travelled: 0, 0, 2, 2, 2 -> cumsum 0, 0, 2, 4, 6
    # ratio clamp(3/Σ, 0, 1): 3/0 = inf -> 1 (also while not moved), 3/2 -> 1, 3/4, 3/6
    xs = [(3.0, 0.0), (3.0, 0.0), (3.0, 2.0), (3.0, 4.0), (3.0, 6.0)]
    st = steps([frame(float(k), x, y, goal=(0.0, 0.0, 0.0)) for k, (x, y) in enumerate(xs)])
    assert v(st, "path_efficiency_ratio") == approx([1.0, 1.0, 1.0, 0.75, 0.5])
    assert st.flags == ()


def test_path_efficiency_start_on_goal():
    # d0 = 0: 0/0 = NaN while the robot has not moved, then 0/1 = 0
    frames = [frame(0.0, goal=(0.0, 0.0, 0.0)), frame(1.0, goal=(0.0, 0.0, 0.0)), frame(2.0, 1.0, goal=(0.0, 0.0, 0.0))]
    st = steps(frames, "reference")
    pe = st.values["path_efficiency_ratio"]
    assert np.isnan(pe[0]) and np.isnan(pe[1]) and pe[2] == 0.0
    assert "path-efficiency-nan" in st.flags
    m = compute_features(traj(frames), CTX, "reference")
    assert np.isnan(m[0, COL["path_efficiency_ratio"]])  # NaN survives normalisation
    st = steps(frames, "clean")
    assert v(st, "path_efficiency_ratio") == [1.0, 1.0, 0.0]
    assert "path-efficiency-nan" not in st.flags


def test_step_ratio_episode_end_running_minimum():
    # VEL_FRAMES: kept raw [0, 2, 3] of N = 4 -> step_ratio = [0, 2/3, 1]
    st = steps(VEL_FRAMES)
    assert v(st, "step_ratio") == approx([0.0, 2 / 3, 1.0])
    assert v(st, "episode_end") == [0.0, 0.0, 1.0]
    # running minimum of the nearest-human distance: [2, 1, 1.5] -> [2, 1, 1] (DISC: centre - 0.55)
    st = steps([frame(float(k), people=[(1, x, 0.0)]) for k, x in enumerate([2.55, 1.55, 2.05])])
    assert v(st, "dist_nearest_hum") == approx([2.0, 1.0, 1.5])
    assert v(st, "global_dist_nearest_hum") == approx([2.0, 1.0, 1.0])


# --------------------------------------------------------------------------------------------------
# §B.9–§B.10 normalisation


def test_feature_maxima_match_spec_table():
    pi = PI
    expected = (
        [10, 10, pi, 2, 2, pi, 3, 3]  # robot 0-7
        + [1, 1, 1, 10, 10, 10, 10, 1, 1, 1, 1, 1, 1, 10, 10, 10, 100, 100, 100, 10, 100, 10, 10, 10, 1, 1, 1]
        + [10, pi] + [100] * 10
    )
    assert list(FEATURE_MAXIMA) == expected
    assert FEATURE_NAMES[:3] == ("robot_x", "robot_y", "robot_a")
    assert FEATURE_NAMES[27] == "min_time_to_collision" and FEATURE_NAMES[36] == "goal_angle_threshold"
    assert FEATURE_NAMES[37] == "urgency" and FEATURE_NAMES[46] == "predictability"


def test_normalise_clamp():
    maxima = np.asarray(FEATURE_MAXIMA)
    raw = np.stack([np.full(47, INF), np.full(47, -INF), 2 * maxima, -maxima / 2, np.full(47, np.nan)])
    out = normalise(raw)
    assert out[0].tolist() == [1.0] * 47
    assert out[1].tolist() == [-1.0] * 47
    assert out[2].tolist() == [1.0] * 47
    assert out[3].tolist() == approx([-0.5] * 47)
    assert np.isnan(out[4]).all()


def test_compute_features_shape_dtype_and_context():
    frames = [frame(float(k), 0.1 * k, goal=(0.0, 0.0, 0.0)) for k in range(4)]
    m = compute_features(traj(frames), CTX)
    assert m.dtype == np.float32 and m.shape == (4, 47)
    for j, c in enumerate(CTX):
        assert m[:, 37 + j].tolist() == approx([c / 100] * 4, rel=1e-7)
    # robot_x = x'/10 = 0.1k/10; speed_x = 0.1/2 = 0.05 from step 1; dist_goal/10
    assert m[:, COL["robot_x"]].tolist() == approx([0.0, 0.01, 0.02, 0.03], rel=1e-6)
    assert m[:, COL["speed_x"]].tolist() == approx([0.0, 0.05, 0.05, 0.05], rel=1e-6)
    assert m[:, COL["step_ratio"]].tolist() == approx([0.0, 1 / 3, 2 / 3, 1.0], rel=1e-6)
    # only the far bystander, no objects, no walls: distances (∞ or ~100 m) -> 1.0; no ttc (pass-by) -> 1.0
    for name in ("dist_nearest_hum", "dist_nearest_obj", "dist_wall", "global_dist_nearest_hum",
                 "min_time_to_collision", "min_time_to_collision2"):
        assert m[:, COL[name]].tolist() == [1.0] * 4
    with pytest.raises(ContextError):
        compute_features(traj(frames), CTX[:9])


# --------------------------------------------------------------------------------------------------
# §B.13 rejections


@pytest.mark.parametrize("mode", ["reference", "clean"])
def test_reject_empty_and_single_frame(mode):
    empty = Trajectory.model_validate({"sequence": [], "walls": []})
    with pytest.raises(EpisodeRejected):
        compute_steps(episode_arrays(empty), mode)
    with pytest.raises(EpisodeRejected):
        compute_features(empty, CTX, mode)
    with pytest.raises(EpisodeRejected):
        compute_steps(episode_arrays(traj([frame(0.0)])), mode)


def test_reject_duplicate_final_timestamp_reference_only():
    frames = [frame(0.0), frame(0.5, 0.1), frame(0.5, 0.2)]
    with pytest.raises(EpisodeRejected):
        steps(frames, "reference")
    # clean drops the duplicate and keeps going with 2 frames
    st = steps(frames, "clean")
    assert st.n == 2 and st.t.tolist() == [0.0, 0.5]
    assert st.values["speed_x"][1] == approx(0.2)  # (0.1 - 0)/0.5: the first frame at 0.5 is kept
    # clean: two equal timestamps only -> 1 frame left -> rejected
    with pytest.raises(EpisodeRejected):
        steps([frame(0.0), frame(0.0)], "clean")


def test_reject_missing_goal_thresholds():
    raw = {"walls": [], "sequence": [frame(0.0), frame(1.0)]}
    del raw["sequence"][1]["goal"]["angle_threshold"]
    with pytest.raises(EpisodeRejected):
        compute_steps(episode_arrays(Trajectory.model_validate(raw)))


def test_unknown_mode_is_an_error():
    with pytest.raises(ValueError):
        compute_steps(episode_arrays(traj([frame(0.0), frame(1.0)])), "fixed")  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------------
# clocks


def test_epoch_clock_binary_exact_matches_relative_clock():
    # 1.7e9 + k/8 is exact in binary, so every Δt is exactly 0.125 (all frames kept) and the features
    # equal those of the same episode on a relative clock, bit for bit.
    xs = [0.0, 0.1, 0.25, 0.3, 0.5]
    rel = steps([frame(k * 0.125, x, 0.0, 0.1 * k) for k, x in enumerate(xs)])
    epo = steps([frame(1_700_000_000.0 + k * 0.125, x, 0.0, 0.1 * k) for k, x in enumerate(xs)])
    assert epo.index.tolist() == rel.index.tolist() == [0, 1, 2, 3, 4]
    for name in rel.values:
        np.testing.assert_array_equal(epo.values[name], rel.values[name], err_msg=name)
    # vx = Δx/0.125
    assert v(epo, "speed_x") == approx([0.0, 0.8, 1.2, 0.4, 1.6])


def test_epoch_clock_10hz_is_fragile():
    # At 1.7e9 the double spacing is 2.4e-7 s, so nominal 0.1 s gaps come out as
    # S = 0.09999990463256836 or L = 0.10000014305114746: S L S L S S L S L S S.
    t = [1_700_000_000.0 + 0.1 * k for k in range(12)]
    d = [t[i + 1] - t[i] for i in range(11)]
    S, L = 0.09999990463256836, 0.10000014305114746
    assert d == [S, L, S, L, S, S, L, S, L, S, S]
    # keep 0; 1 (S) skip; 2 (S+L) keep; 3 (S) skip; 4 (S+L) keep; 5 (S) skip; 6 (S+S = 0.1999998) keep;
    # 7 (L) keep; 8 (S) skip; 9 (S+L) keep; 10 (S) skip; 11 last keep
    kept = [0, 2, 4, 6, 7, 9, 11]
    assert subsample(np.asarray(t)).tolist() == kept
    xs = [0.1 * k for k in range(12)]
    st = steps([frame(ti, x) for ti, x in zip(t, xs, strict=True)])
    assert st.index.tolist() == kept
    # reference velocity at raw 2 from raw 1: (0.2 - 0.1)/L; at raw 7 from raw 6: (0.7 - 0.6)/L
    assert st.values["speed_x"][1] == approx((xs[2] - xs[1]) / L)
    assert st.values["speed_x"][4] == approx((xs[7] - xs[6]) / L)
    assert v(st, "step_ratio") == approx([k / 11 for k in kept])


def test_jittered_clock():
    # t = 0, .098, .21, .3, .395, .52: keep 0; .098 skip; .21 keep; .3-.21 = .09 skip; .395-.21 = .185 keep;
    # .52 last -> [0, 2, 4, 5]
    t = [0.0, 0.098, 0.21, 0.3, 0.395, 0.52]
    xs = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
    frames = [frame(ti, x) for ti, x in zip(t, xs, strict=True)]
    st = steps(frames)
    assert st.index.tolist() == [0, 2, 4, 5]
    # reference (raw prev): 0.1/0.112, 0.1/0.095, 0.1/0.125
    vref = [0.0, 0.1 / 0.112, 0.1 / 0.095, 0.1 / 0.125]
    assert v(st, "speed_x") == approx(vref)
    # a = Δv/Δt over kept steps (Δt = 0.21, 0.185, 0.125)
    assert v(st, "acceleration_x") == approx(
        [0.0, vref[1] / 0.21, (vref[2] - vref[1]) / 0.185, (vref[3] - vref[2]) / 0.125])
    assert v(st, "step_ratio") == approx([0.0, 0.4, 0.8, 1.0])
    # clean (prev kept): 0.2/0.21, 0.2/0.185, 0.1/0.125
    assert v(steps(frames, "clean"), "speed_x") == approx([0.0, 0.2 / 0.21, 0.2 / 0.185, 0.8])


# --------------------------------------------------------------------------------------------------
# §G.3 analytic metrics

def _episode_e():
    """RECT robot moving +x at 1 m/s (kept Δt 0.5), goal (1, 0, 0), pos 0.2 (+0.1), angle 0.5.

    people: id1 static (2.35, 0); id2 at step 1 (0.5, 0.5) and step 3 (1.5, -1.05); id3 static (3.5, 1).
    objects: circle (0.5, -1) diameter 0.4 always; square 0.4 at (1.9, 0) at step 3 only. wall y = -2.
    """
    ppl = {0: [(1, 2.35, 0.0), (3, 3.5, 1.0)],
           1: [(1, 2.35, 0.0), (2, 0.5, 0.5), (3, 3.5, 1.0)],
           2: [(1, 2.35, 0.0), (3, 3.5, 1.0)],
           3: [(1, 2.35, 0.0), (2, 1.5, -1.05), (3, 3.5, 1.0)]}
    heading = [0.0, 3.0, 0.2, -3.0]
    frames = []
    for k in range(4):
        objs = [circle_obj(0.5, -1.0, 0.4)] + ([rect_obj(1.9, 0.0, 0.0, 0.4, 0.4)] if k == 3 else [])
        frames.append(frame(0.5 * k, 0.5 * k, 0.0, heading[k], people=ppl[k], objects=objs, goal=(1.0, 0.0, 0.0),
                            pos_th=0.2, ang_th=0.5, robot=RECT))
    return traj(frames, walls=[[-5.0, -2.0, 5.0, -2.0]])


def test_episode_e_per_step_values():
    st = compute_steps(episode_arrays(_episode_e()))
    # nearest human: step0 min(2.35-.6, √13.25-.6) = 1.75; step1 id2 |C| = 0.5 -> 0; step2 1.35-.6 = 0.75;
    # step3 min(0.85-.6 = 0.25, 1.05-.6 = 0.45, √5-.6)
    assert v(st, "dist_nearest_hum") == approx([1.75, 0.0, 0.75, 0.25])
    # ttc id1 = |C| - 0.8: step1 1.05, step2 0.55, step3 0.05; id2 overlap at step1 -> 0
    assert v(st, "min_time_to_collision") == approx([INF, 0.0, 0.55, 0.05])
    assert v(st, "max_fear") == approx([0.0, 10.0, 1 / 0.55, 20.0])
    # id3 passes by with g = 1 at every moving step: panic = (1/|C|)/0.2, |C|² = 10, 7.25, 5
    assert v(st, "max_panic") == approx([0.0, 5 / math.sqrt(10), 5 / math.sqrt(7.25), 5 / math.sqrt(5)])
    assert v(st, "success") == [0.0, 0.0, 1.0, 0.0]
    # object: step1 circle straight below, vertex to vertex 1 - 0.3 - 0.2 = 0.5; step3 square overlaps
    assert st.values["dist_nearest_obj"][1] == approx(0.5)
    assert st.values["dist_nearest_obj"][3] == 0.0
    # wall y = -2: polygon vertex at (x, -0.3) -> 1.7
    assert v(st, "dist_wall") == approx([1.7] * 4)


def test_analytic_metrics_hand_episode():
    m = analytic_metrics(_episode_e())
    expected = {
        "success": 0.0,  # last step is 0.5 m from the goal
        "success_ever": 1.0,  # step 2: on the goal, angle error 0.2 < 0.5
        "min_dist_human": 0.0,
        "min_dist_object": 0.0,
        "min_dist_wall": 1.7,
        "human_collision": 1.0, "human_collision_steps": 1.0,
        "object_collision": 1.0, "object_collision_steps": 1.0,
        "wall_collision": 0.0, "wall_collision_steps": 0.0,
        # nearest per step [1.75, 0, 0.75, 0.25]: A [0,1,0,1], B [0,1,0,1], C [0,1,1,1]
        "intrusion_ratio_A": 0.5, "intrusion_ratio_B": 0.5, "intrusion_ratio_C": 0.75,
        # step1: id2 (0) -> A1 B1 C1; step2: id1 0.75 -> C1; step3: 0.25, 0.45 -> A1 B2 C2
        "max_near_humans_A": 1.0, "max_near_humans_B": 2.0, "max_near_humans_C": 2.0,
        "min_ttc": 0.0,
        "max_fear": 10.0,  # max 20 capped at 10
        "max_panic": math.sqrt(5.0),  # 5/√5
        "path_efficiency": 1.0 / 1.5,  # d0 = 1, path 1.5
        # |wrap(3 - 0)| + |wrap(0.2 - 3)| + |wrap(-3 - 0.2)| = 3 + 2.8 + (2π - 3.2)
        "cumulative_heading_change": 2.6 + 2 * PI,
        "duration": 1.5, "path_length": 1.5, "mean_speed": 1.0, "max_speed": 1.0,
        "num_people": 3.0, "steps": 4.0,
    }
    for name, value in expected.items():
        assert m[name] == approx(value), name


def test_analytic_metrics_caps_and_empty_episode():
    # nothing around but the far bystander: distances (∞ objects/walls, ~100 m human) and ttc (the
    # bystander is passed by, ttc -1 -> ∞) -> capped 10; counts and collisions 0; panic of the bystander
    # is tiny: (|V|/|C|)·g/(g - |V|R) with |V| = 1, |C| = 100, g = 80 -> ~0.01
    m = analytic_metrics(traj([frame(0.0), frame(1.0, 1.0)]))
    for name in ("min_dist_human", "min_dist_object", "min_dist_wall", "min_ttc"):
        assert m[name] == 10.0, name
    for name in ("max_fear", "human_collision", "object_collision", "wall_collision",
                 "intrusion_ratio_A", "intrusion_ratio_C", "max_near_humans_C"):
        assert m[name] == 0.0, name
    assert m["max_panic"] < 0.02 and m["num_people"] == 1.0
    # far person: d = 13 - 0.6 = 12.4 and ttc = 13 - 0.8 = 12.2 -> both capped at 10; fear 1/12.2
    far = [frame(0.0, -0.5, people=[(1, 13.0, 0.0)], robot=RECT),
           frame(0.5, 0.0, people=[(1, 13.0, 0.0)], robot=RECT)]
    m = analytic_metrics(traj(far))
    assert m["min_dist_human"] == 10.0 and m["min_ttc"] == 10.0
    assert m["max_fear"] == approx(1 / 12.2)
    # pass-by with margin 0.812 - 0.8 = 0.012: panic = (1/√9.659344)·0.812/0.012 = 21.77 -> capped 10
    near = [frame(0.0, -0.5, people=[(1, 3.0, 0.812)], robot=RECT),
            frame(0.5, 0.0, people=[(1, 3.0, 0.812)], robot=RECT)]
    st = compute_steps(episode_arrays(traj(near)))
    assert st.values["max_panic"][1] == approx(0.812 / 0.012 / math.sqrt(9.659344))
    m = analytic_metrics(traj(near))
    assert m["max_panic"] == 10.0 and m["min_ttc"] == 10.0
    assert m["min_dist_human"] == approx(math.sqrt(9.659344) - 0.6)


# --------------------------------------------------------------------------------------------------
# episodes without any person (§B.13: "No people / objects / walls at all: handled (∞ -> 1.0)")

@pytest.mark.parametrize("mode", ["reference", "clean"])
def test_episode_without_any_people(mode):
    # 3 frames, robot moving +x at 1 m/s, nobody anywhere, no objects, no walls.
    frames = [frame(float(k), float(k), people=()) for k in range(3)]
    st = steps(frames, mode)
    assert v(st, "hum_exists") == [0.0] * 3
    for name in ("dist_nearest_hum", "global_dist_nearest_hum", "min_time_to_collision",
                 "min_time_to_collision2", "dist_nearest_obj", "dist_wall"):
        assert v(st, name) == [INF] * 3, name
    for name in ("max_fear", "max_panic", "hum_collision_flag", "social_space_intrusionA",
                 "num_near_humansC", "num_near_humansC2", "wall_exists"):
        assert v(st, name) == [0.0] * 3, name
    m = compute_features(traj(frames), CTX, mode)
    for name in ("dist_nearest_hum", "global_dist_nearest_hum", "min_time_to_collision",
                 "min_time_to_collision2", "dist_nearest_obj", "dist_wall"):
        assert m[:, COL[name]].tolist() == [1.0] * 3, name


def test_analytic_metrics_episode_without_any_people():
    m = analytic_metrics(traj([frame(0.0, people=()), frame(1.0, 1.0, people=())]))
    # §G.3: no humans -> min distance 10; no ttc -> 10; fear/panic/counts/collisions 0
    for name in ("min_dist_human", "min_dist_object", "min_dist_wall", "min_ttc"):
        assert m[name] == 10.0, name
    for name in ("max_fear", "max_panic", "human_collision", "intrusion_ratio_A", "max_near_humans_C",
                 "num_people"):
        assert m[name] == 0.0, name


# --------------------------------------------------------------------------------------------------
# cross-check against shapely (test-only dependency)


def test_distances_match_shapely_random():
    pytest.importorskip("shapely")
    from shapely import affinity
    from shapely.geometry import LineString, Point, box

    rng = np.random.default_rng(26)
    n = 200
    frames, exp_ref, exp_cln = [], [], []
    for k in range(n):
        rx, ry = rng.uniform(-3, 3, 2)
        rl = float(rng.uniform(0.2, 1.0))
        ox, oy = rx + rng.uniform(-2, 2), ry + rng.uniform(-2, 2)
        oa = float(rng.uniform(-PI, PI))
        ol, ow = (float(a) for a in rng.uniform(0.1, 1.5, 2))
        if k % 2 == 0:
            obj, region = circle_obj(ox, oy, ol, ow), Point(ox, oy).buffer(ol / 2)
            exact = max(0.0, math.hypot(ox - rx, oy - ry) - rl / 2 - ol / 2)
        else:
            rect = affinity.rotate(box(-ol / 2, -ow / 2, ol / 2, ow / 2), oa, origin=(0, 0), use_radians=True)
            obj, region = rect_obj(ox, oy, oa, ol, ow), affinity.translate(rect, ox, oy)
            exact = max(0.0, Point(rx, ry).distance(region) - rl / 2)
        # the robot heading is random: the reference 64-gon is never rotated with it
        frames.append(frame(float(k), rx, ry, float(rng.uniform(-PI, PI)), objects=[obj], robot=shape("circle", rl)))
        exp_ref.append(Point(rx, ry).buffer(rl / 2).distance(region))
        exp_cln.append(exact)
    tr = traj(frames)
    got_ref = compute_steps(episode_arrays(tr), "reference").values["dist_nearest_obj"]
    got_cln = compute_steps(episode_arrays(tr), "clean").values["dist_nearest_obj"]
    np.testing.assert_allclose(got_ref, exp_ref, rtol=1.2e-7, atol=1e-12)  # stored as float32 (§B.1)
    np.testing.assert_allclose(got_cln, exp_cln, rtol=0, atol=1e-9)
    assert sum(e == 0.0 for e in exp_ref) > 5  # some overlaps are covered
    assert np.all(got_ref >= got_cln * (1 - 1.2e-7) - 1e-12)  # the 64-gon is inside the disc (ref: float32)

    # walls: 4 random segments, 200 random robot positions
    walls = [list(rng.uniform(-3, 3, 4)) for _ in range(4)]
    frames, exp_ref, exp_cln = [], [], []
    for k in range(n):
        rx, ry = rng.uniform(-3, 3, 2)
        rl = float(rng.uniform(0.2, 1.0))
        frames.append(frame(float(k), rx, ry, robot=shape("circle", rl)))
        disc = Point(rx, ry).buffer(rl / 2)
        d = min(disc.distance(LineString([(w[0], w[1]), (w[2], w[3])])) for w in walls)
        exp_ref.append(d)
        exp_cln.append(max(0.0, min(Point(rx, ry).distance(LineString([(w[0], w[1]), (w[2], w[3])]))
                                    for w in walls) - rl / 2))
    tr = traj(frames, walls)
    got_ref = compute_steps(episode_arrays(tr), "reference").values["dist_wall"]
    got_cln = compute_steps(episode_arrays(tr), "clean").values["dist_wall"]
    np.testing.assert_allclose(got_cln, exp_cln, rtol=0, atol=1e-9)
    exp_ref = np.asarray(exp_ref)
    not_tie = np.abs(exp_ref * 100 - np.floor(exp_ref * 100) - 0.5) > 1e-6  # skip rounding ties
    assert not_tie.sum() > 190
    np.testing.assert_allclose(got_ref[not_tie], np.round(exp_ref[not_tie], 2), rtol=1.2e-7, atol=1e-12)
    assert (exp_ref == 0.0).sum() > 5
