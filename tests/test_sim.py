"""The scenario simulator: determinism, valid SocNav output, metric spread, people behaviour, stepping API."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from functools import cache

import numpy as np
import pytest

from socnav_stream.features import analytic_metrics
from socnav_stream.sim import (
    CONTROLLER_NAMES,
    Room,
    Scenario,
    SimGoal,
    Simulation,
    World,
    example_trajectory,
    random_furniture,
    run_episode,
)
from socnav_stream.sim._geometry import segments_cross
from socnav_stream.spec import read_trajectory

CONTEXTS = ["A delivery robot is navigating in a museum.", "A cleaning robot is working in a hospital."]
SEEDS = range(6)


@cache
def episode(seed: int, controller: str) -> dict:
    return run_episode(Scenario.from_seed(seed, controller=controller))


@cache
def metrics(seed: int, controller: str) -> dict[str, float]:
    return analytic_metrics(read_trajectory(episode(seed, controller)))


def test_example_still_works():
    read_trajectory(example_trajectory())


def test_same_seed_same_episode():
    a = Scenario.random(np.random.default_rng(5), CONTEXTS)
    b = Scenario.random(np.random.default_rng(5), CONTEXTS)
    assert a == b
    assert run_episode(a) == run_episode(b)
    assert Scenario.from_seed(a.seed, CONTEXTS) == a  # the metadata seed is enough to regenerate it
    assert Scenario.random(np.random.default_rng(6)) != a


def test_layout_does_not_depend_on_controller():
    a, b = Scenario.from_seed(11, controller="careful"), Scenario.from_seed(11, controller="colliding")
    assert (a.room, a.furniture, a.people, a.robot_start, a.goal) == (b.room, b.furniture, b.people, b.robot_start,
                                                                     b.goal)
    with pytest.raises(ValueError, match="unknown controller"):
        Scenario.from_seed(1, controller="reckless")


@pytest.mark.parametrize("controller", CONTROLLER_NAMES)
def test_episode_is_a_valid_trajectory(controller):
    d = episode(2, controller)
    traj = read_trajectory(d)  # must not raise
    t = np.array([f["timestamp"] for f in d["sequence"]])
    assert t[0] == 0.0 and np.all(np.diff(t) > 0)
    assert np.allclose(np.diff(t), 0.1, atol=1.5e-3) and np.allclose(t, np.round(t, 3))
    meta = json.loads(d["metadata"])
    assert meta["controller"] == controller and meta["seed"] == 2 and meta["outcome"] in ("success", "timeout")
    assert d["walls"] and all(len(w) == 4 for w in d["walls"])
    assert "context_description" not in d
    shape = d["sequence"][0]["robot"]["shape"]
    assert shape["type"] == "circle" and 0.4 <= shape["length"] <= 0.7
    goal = d["sequence"][0]["goal"]
    assert goal["type"] == "go-to" and goal["human"] is None and goal["pos_threshold"] > 0
    assert len(traj.sequence) == len(d["sequence"])


def test_context_and_epoch_offset():
    sc = Scenario.random(np.random.default_rng(3), CONTEXTS, controller="fast")
    d = run_episode(sc, epoch=1.7e9)
    assert d["context_description"] in CONTEXTS
    t = [f["timestamp"] for f in d["sequence"]]
    assert t[0] == 1.7e9 and all(b > a for a, b in itertools.pairwise(t))
    read_trajectory(d)


def test_success_and_timeout_end_the_episode():
    for seed in SEEDS:
        d = episode(seed, "careful")
        last = d["sequence"][-1]
        r, g = last["robot"], last["goal"]
        outcome = json.loads(d["metadata"])["outcome"]
        at_goal = math.hypot(r["x"] - g["x"], r["y"] - g["y"]) < g["pos_threshold"]
        if outcome == "success":
            assert at_goal
        else:
            assert last["timestamp"] == pytest.approx(Scenario.from_seed(seed).max_duration)


def test_controllers_spread_the_metrics():
    careful = [metrics(s, "careful") for s in SEEDS]
    colliding = [metrics(s, "colliding") for s in SEEDS]
    stalling = [metrics(s, "stalling") for s in SEEDS]
    assert sum(m["human_collision_steps"] for m in colliding) > sum(m["human_collision_steps"] for m in careful)
    assert sum(m["human_collision"] for m in careful) == 0
    assert np.mean([m["min_dist_human"] for m in careful]) > np.mean([m["min_dist_human"] for m in colliding])
    assert np.mean([m["intrusion_ratio_B"] for m in careful]) < np.mean([m["intrusion_ratio_B"] for m in colliding])
    assert sum(m["success"] for m in careful) >= 4 > sum(m["success"] for m in stalling)
    fast = [metrics(s, "fast") for s in SEEDS]
    assert np.mean([m["mean_speed"] for m in fast]) > 2 * np.mean([m["mean_speed"] for m in careful])
    everything = [metrics(s, c) for s in SEEDS for c in CONTROLLER_NAMES]
    for name in ("success", "human_collision"):
        assert {m[name] for m in everything} == {0.0, 1.0}
    assert np.std([m["path_efficiency"] for m in everything]) > 0.1


def test_people_stay_inside_and_never_cross_walls():
    for seed in SEEDS:
        sc = Scenario.from_seed(seed)
        world = World(sc.room, list(sc.furniture))
        xmin, ymin, xmax, ymax = sc.room.bounds
        last: dict[int, np.ndarray] = {}
        for frame in episode(seed, CONTROLLER_NAMES[seed % len(CONTROLLER_NAMES)])["sequence"]:
            for p in frame["people"]:
                q = np.array([[p["x"], p["y"]]])
                assert xmin < p["x"] < xmax and ymin < p["y"] < ymax
                assert world.clearance(q)[0] > 0.15  # out of walls and furniture
                if p["id"] in last:
                    assert not segments_cross(last[p["id"]], q, world.segs)[0]
                last[p["id"]] = q


def test_groups_stand_still_and_people_come_and_go():
    sc = next(s for s in map(Scenario.from_seed, range(50))
              if {"group", "transient"} <= {p.kind for p in s.people})
    sim = Simulation(sc)
    groups = [i for i, p in enumerate(sc.people) if p.kind == "group"]
    seen: list[set[int]] = []
    while not sim.done:
        frame = sim.step()
        seen.append({p["id"] for p in frame.people})
        for i in groups:
            if i + 1 in sim.crowd.ids:
                row = sim.crowd.ids.index(i + 1)
                spec = sc.people[i]
                assert math.hypot(sim.crowd.pos[row, 0] - spec.x, sim.crowd.pos[row, 1] - spec.y) < 0.5
    assert len(set.union(*seen)) > len(seen[0])  # someone entered after the start


def test_stepping_api_and_new_tasks():
    sim = Simulation(Scenario.from_seed(4, CONTEXTS, controller="fast"))
    first = sim.step()
    assert first.time == 0.0 and first.tick == 0 and not sim.done
    while not sim.done:
        frame = sim.step()
    assert sim.outcome in ("success", "timeout")
    with pytest.raises(RuntimeError):
        sim.step()
    ids_before = {p["id"] for p in frame.people}
    rng = np.random.default_rng(0)
    task = sim.new_task(rng, contexts=["A robot is guiding visitors in an office."])
    assert task.index == 1 and task.context == "A robot is guiding visitors in an office." and not sim.done
    nxt = sim.step()
    assert nxt.time == pytest.approx(frame.time + 0.1) and nxt.task == 1
    assert ids_before & {p["id"] for p in nxt.people}  # the same people keep moving
    assert nxt.goal["x"] == task.goal.x
    for _ in range(2):
        while not sim.done:
            sim.step()
        sim.new_task(rng)
    assert sim.task.index == 3 and sim.task.context == task.context
    sim.new_task(rng, controller="careful")
    assert sim.controller.name == "careful" and sim.task.index == 4


def test_random_rooms_and_furniture():
    rng = np.random.default_rng(0)
    partitions = 0
    for _ in range(40):
        room = Room.random(rng)
        assert 6.0 <= room.width <= 14.0 and 6.0 <= room.height <= 14.0
        assert room.entrances
        partitions += room.partition is not None
        furniture = random_furniture(rng, room)
        assert len(furniture) <= 6
        assert {f.type for f in furniture} <= {"table", "chair", "plant", "shelf"}
        for i, a in enumerate(furniture):
            for b in furniture[i + 1:]:
                assert math.hypot(a.x - b.x, a.y - b.y) > a.radius + b.radius
    assert 0 < partitions < 40


def test_planner_goes_through_the_door():
    sc = next(s for s in map(Scenario.from_seed, range(50)) if s.room.partition is not None)
    world, rng = World(sc.room, list(sc.furniture)), np.random.default_rng(1)
    for _ in range(100):  # two points whose straight line runs into the partition wall
        a, b = world.sample_free(rng, 0.6, side=0), world.sample_free(rng, 0.6, side=1)
        if segments_cross(np.array([a]), np.array([b]), world.segs)[0]:
            break
    path = world.plan(a, b, 0.4)
    assert len(path) >= 3 and not segments_cross(path[:-1], path[1:], world.segs).any()
    assert np.all(world.free_clearance(path) >= 0.4 - 0.03)


def test_sixty_second_episode_runs_the_full_minute():
    # how fast it runs is a figure, not a test: `python bench/sim.py` (it failed twice on a loaded 2-core machine)
    sc = next(s for s in map(Scenario.from_seed, range(50)) if len(s.people) >= 10)
    never = dataclasses.replace(sc.goal, angle_threshold=0.0)  # cannot succeed: runs the full minute
    sc = dataclasses.replace(sc, goal=never, max_duration=60.0, controller="careful")
    assert isinstance(never, SimGoal)
    d = run_episode(sc)
    assert len(d["sequence"]) == 601
