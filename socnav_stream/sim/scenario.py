"""Scenarios, the tick-by-tick simulation and whole episodes as SocNav trajectory dicts.

A `Scenario` is a pure description (room, furniture, people, robot, goal, controller, context) drawn
from one integer seed, so the seed in an episode's metadata is enough to regenerate it. The layout and
the controller/context choice use separate random streams: the same seed with another controller gives
the same room and people, which makes controller comparisons paired.

`Simulation.step()` advances one tick and returns a `SimFrame`, so the same code writes offline
datasets (`run_episode`) and feeds a live message bus (step, publish, and `new_task` after each goal).
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from socnav_stream.sim._geometry import segments_cross, wrap
from socnav_stream.sim.controllers import CONTROLLER_NAMES, Controller, Observation, make_controller
from socnav_stream.sim.people import PERSON_RADIUS, Crowd, PersonSpec
from socnav_stream.sim.world import Furniture, Room, SimGoal, World, random_furniture

V_MIN, V_MAX, W_MAX = -0.3, 1.6, 2.5
ROBOT_SLOW_SPEED = 0.4  # a crosser whose robot never comes sets off after the time a slow robot would need


# -- scenario generation -------------------------------------------------------------------------------
def _polyline_length(pts: list[tuple[float, float]]) -> float:
    return sum(math.dist(a, b) for a, b in itertools.pairwise(pts))


def _point_along(pts: list[tuple[float, float]], s: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """Point at arc length s along a polyline and the unit direction of its segment there."""
    for a, b in itertools.pairwise(pts):
        seg = math.dist(a, b)
        if s <= seg or b == pts[-1]:
            t = min(1.0, s / max(seg, 1e-9))
            return (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])), ((b[0] - a[0]) / seg, (b[1] - a[1]) / seg)
        s -= seg
    return pts[-1], (1.0, 0.0)


def _random_goal(rng: np.random.Generator, world: World, start: tuple[float, float], radius: float,
                 keep_away: list[tuple[float, float, float]]) -> SimGoal | None:
    """A goal far enough from the start, with random tolerances (half the time orientation is free)."""
    xmin, ymin, xmax, ymax = world.room.bounds
    far = max(3.0, 0.4 * math.hypot(xmax - xmin, ymax - ymin))
    for k in range(6):
        p = world.sample_free(rng, radius + 0.4, [(start[0], start[1], far * 0.8**k), *keep_away], tries=100)
        if p is not None:
            break
    else:
        return None
    angle_threshold = math.pi if rng.random() < 0.5 else round(float(rng.uniform(0.3, 1.2)), 3)
    return SimGoal(round(p[0], 3), round(p[1], 3), round(float(rng.uniform(-math.pi, math.pi)), 4),
                round(float(rng.uniform(0.2, 0.5)), 2), angle_threshold)


def _crossing(rng: np.random.Generator, world: World, route: list[tuple[float, float]]
              ) -> tuple[tuple[float, float], tuple[float, float], float] | None:
    """(start, end, arc length of the crossing point) of a walk across the route, or None if none fits."""
    length = _polyline_length(route)
    if length < 1.5:
        return None
    for _ in range(12):
        s = float(rng.uniform(0.25, 0.75)) * length
        (cx, cy), (dx, dy) = _point_along(route, s)
        sign = 1.0 if rng.random() < 0.5 else -1.0
        nx, ny = -dy * sign, dx * sign
        d = float(rng.uniform(2.0, 3.5))
        for _shrink in range(3):
            a, b = (cx + nx * d, cy + ny * d), (cx - nx * d, cy - ny * d)
            pts = np.array([a, b])
            side = world.room.side(cx, cy)
            same_side = world.room.side(*a) == side == world.room.side(*b)
            if (d >= 1.6 and same_side and np.all(world.free_clearance(pts) >= 0.5)
                    and not segments_cross(pts[:1], pts[1:], world.segs)[0]):
                return a, b, s
            d *= 0.8
    return None


def _people(rng: np.random.Generator, world: World, start: tuple[float, float], goal: SimGoal, radius: float,
            route: list[tuple[float, float]], horizon: float) -> list[PersonSpec]:
    """Groups, walkers, crossers and transients, scaled to the room's area (now and then one or nobody)."""
    room = world.room
    area = room.width * room.height
    draw = rng.random()
    sparse = draw < 0.08  # an empty room, or a single walker: the metrics' no-human end
    n_groups = 0 if sparse else int(rng.integers(0, 3 if area > 50 else 2))
    n_walkers = int(draw >= 0.04) if sparse else int(rng.integers(0, 2 + min(4, int(area / 25))))
    n_crossers = 0 if sparse else int(rng.integers(0, 3))
    n_transients = 0 if sparse or not room.entrances else int(rng.integers(0, 4))
    specs: list[PersonSpec] = []
    taken: list[tuple[float, float, float]] = []  # (x, y, keep-out radius) of people placed so far
    robot_zone = (start[0], start[1], radius + PERSON_RADIUS + 1.0)
    doors = [*room.entrances, *([room.partition.door] if room.partition else [])]
    for g in range(n_groups):
        k = int(rng.integers(2, 5))
        rc = float(rng.uniform(*{2: (0.45, 0.65), 3: (0.5, 0.75), 4: (0.6, 0.85)}[k]))  # conversation spacing
        avoid = [(x, y, r + rc) for x, y, r in taken]
        avoid += [(start[0], start[1], rc + radius + 1.5), (goal.x, goal.y, rc + 1.6)]
        avoid += [(d.x, d.y, rc + d.width / 2 + 1.2) for d in doors]  # nobody chats in a doorway
        c = world.sample_free(rng, rc + 0.6, avoid, tries=100)
        if c is None:
            continue
        a0 = float(rng.uniform(-math.pi, math.pi))
        for j in range(k):
            a = a0 + 2 * math.pi * j / k + float(rng.normal(0.0, 0.15))
            x, y = c[0] + rc * math.cos(a), c[1] + rc * math.sin(a)
            specs.append(PersonSpec("group", round(x, 3), round(y, 3), round(wrap(a + math.pi), 4), 0.0, g))
        taken.append((c[0], c[1], rc + 0.8))

    def walker_speed() -> float:
        return round(float(np.clip(rng.normal(1.0, 0.15), 0.6, 1.3)), 3)

    for _ in range(n_walkers):
        p = world.sample_free(rng, 0.6, [*taken, robot_zone], tries=100)
        if p is None:
            continue
        specs.append(PersonSpec("walker", round(p[0], 3), round(p[1], 3),
                                round(float(rng.uniform(-math.pi, math.pi)), 4), walker_speed()))
        taken.append((p[0], p[1], 0.8))
    for _ in range(n_crossers):
        cross = _crossing(rng, world, route)
        if cross is None:
            continue
        a, b, s = cross
        if any(math.hypot(a[0] - x, a[1] - y) < r for x, y, r in [*taken, robot_zone]):
            continue
        v = walker_speed()
        latest = 5.0 + s / ROBOT_SLOW_SPEED
        mid = ((a[0] + b[0]) / 2, (a[1] + b[1]) / 2)
        specs.append(PersonSpec("crosser", round(a[0], 3), round(a[1], 3),
                                round(math.atan2(b[1] - a[1], b[0] - a[0]), 4), v, t_enter=round(latest, 2),
                                target=(round(b[0], 3), round(b[1], 3)),
                                cross_point=(round(mid[0], 3), round(mid[1], 3))))
        taken.append((a[0], a[1], 0.8))
    for _ in range(n_transients):
        specs.append(_transient(rng, room, walker_speed(), float(rng.uniform(0.0, 0.7 * horizon))))
    return specs


def _transient(rng: np.random.Generator, room: Room, speed: float, t_enter: float) -> PersonSpec:
    """Someone entering through one entrance at `t_enter` and leaving through another (or the same)."""
    door = room.entrances[int(rng.integers(len(room.entrances)))]
    out = room.entrances[int(rng.integers(len(room.entrances)))]
    x, y = door.approach(0.45)
    ex = out.approach(0.9)
    exit_door = out.approach(0.3)
    return PersonSpec("transient", round(x, 3), round(y, 3), round(math.atan2(door.ny, door.nx), 4), speed,
                      t_enter=round(t_enter, 2), target=(round(ex[0], 3), round(ex[1], 3)),
                      exit_door=(round(exit_door[0], 3), round(exit_door[1], 3)), visits=int(rng.integers(1, 4)))


def _time_budget(route_length: float) -> float:
    """Time allowed for a task: enough for a slow, polite robot, too little for one that dawdles."""
    return float(min(60.0, max(25.0, round(15.0 + 3.0 * route_length))))


@dataclass(frozen=True)
class Scenario:
    """Everything needed to replay one episode; `Scenario.from_seed(seed)` regenerates a random one."""

    seed: int
    room: Room
    furniture: tuple[Furniture, ...]
    people: tuple[PersonSpec, ...]
    robot_start: tuple[float, float, float]
    goal: SimGoal
    controller: str = "careful"
    context: str | None = None
    robot_diameter: float = 0.5
    rate_hz: float = 10.0
    max_duration: float = 60.0

    @classmethod
    def random(cls, rng: np.random.Generator, contexts: list[str] | None = None,
               controller: str | None = None) -> Scenario:
        """A random scenario; only its seed is drawn from `rng` (so metadata seeds reproduce it)."""
        return cls.from_seed(int(rng.integers(0, 2**63 - 1)), contexts, controller)

    @classmethod
    def from_seed(cls, seed: int, contexts: list[str] | None = None, controller: str | None = None) -> Scenario:
        """The scenario of `seed`; the layout does not depend on `contexts` or `controller`."""
        pick = np.random.default_rng([seed, 7])
        name = controller or str(pick.choice(CONTROLLER_NAMES))
        if name not in CONTROLLER_NAMES:
            raise ValueError(f"unknown controller {name!r}; choose from {', '.join(CONTROLLER_NAMES)}")
        context = str(contexts[int(pick.integers(len(contexts)))]) if contexts else None
        rng = np.random.default_rng(seed)
        for _attempt in range(20):
            room = Room.random(rng)
            world = World(room, random_furniture(rng, room))
            diameter = round(float(rng.uniform(0.4, 0.7)), 2)
            r = diameter / 2
            start = world.sample_free(rng, r + 0.4)
            if start is None:
                continue
            goal = _random_goal(rng, world, start, r, [])
            if goal is None:
                continue
            route = [start, *world.route(start, (goal.x, goal.y))]
            horizon = _time_budget(_polyline_length(route))
            people = _people(rng, world, start, goal, r, route, horizon)
            to_goal = math.atan2(goal.y - start[1], goal.x - start[0])
            heading = to_goal + float(rng.uniform(-math.pi / 2, math.pi / 2)) if rng.random() < 0.7 else float(
                rng.uniform(-math.pi, math.pi))
            return cls(seed, room, tuple(world.furniture), tuple(people),
                       (round(start[0], 3), round(start[1], 3), round(wrap(heading), 4)), goal, name, context,
                       diameter, 10.0, horizon)
        raise RuntimeError(f"seed {seed}: could not place a robot and goal")  # pragma: no cover

    def summary(self) -> dict[str, Any]:
        """Short description for an episode's metadata."""
        kinds: dict[str, int] = {}
        for p in self.people:
            kinds[p.kind] = kinds.get(p.kind, 0) + 1
        return {"generator": "socnav_stream.sim", "seed": self.seed, "controller": self.controller,
                "room": [self.room.width, self.room.height], "partition": self.room.partition is not None,
                "furniture": len(self.furniture), "people": kinds, "robot_diameter": self.robot_diameter,
                "rate_hz": self.rate_hz, "max_duration": self.max_duration}


# -- simulation --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SimFrame:
    """The world at one tick, with SocNav-ready `robot`, `goal`, `people` and `objects` entries."""

    time: float  # seconds since the simulation started
    tick: int
    task: int
    robot: dict[str, Any]
    goal: dict[str, Any]
    people: list[dict[str, Any]]
    objects: list[dict[str, Any]]

    def to_json(self, epoch: float = 0.0) -> dict[str, Any]:
        """A SocNav frame; timestamp = epoch + time, rounded to the millisecond like a real recorder."""
        return {"timestamp": round(epoch + self.time, 3), "robot": self.robot, "goal": self.goal,
                "people": self.people, "objects": self.objects}


@dataclass
class SimTask:
    """One go-to task of a simulation; `outcome` is None while running, else success/timeout/aborted."""

    index: int
    goal: SimGoal
    context: str | None
    start_time: float
    max_duration: float
    outcome: str | None = None
    end_time: float | None = None


@dataclass
class _Robot:
    x: float
    y: float
    theta: float
    radius: float
    v: float = 0.0
    w: float = 0.0
    contacts: int = 0  # ticks on which it bumped into a wall or furniture


class Simulation:
    """Steps a scenario one tick at a time: `step()` until `done`, then optionally `new_task(rng)`."""

    def __init__(self, scenario: Scenario, controller: Controller | None = None,
                 contexts: list[str] | None = None) -> None:
        """`controller` overrides the scenario's; `contexts` is the pool `new_task` draws contexts from."""
        self.scenario = scenario
        self.contexts = contexts
        self.world = World(scenario.room, list(scenario.furniture))
        self.dt = 1.0 / scenario.rate_hz
        self.crowd = Crowd(self.world, list(scenario.people), np.random.default_rng([scenario.seed, 2]), self.dt)
        self.controller = controller or make_controller(scenario.controller,
                                                        np.random.default_rng([scenario.seed, 3]))
        x, y, a = scenario.robot_start
        self.robot = _Robot(x, y, a, scenario.robot_diameter / 2)
        self.task = SimTask(0, scenario.goal, scenario.context, 0.0, scenario.max_duration)
        self.tick = 0
        self.done = False
        self._started = False
        self._contact = False
        self._objects = self.world.furniture_json()

    @property
    def time(self) -> float:
        return round(self.tick * self.dt, 9)

    @property
    def outcome(self) -> str | None:
        return self.task.outcome

    def observe(self) -> Observation:
        """The controller's view of the current tick."""
        c, r = self.crowd, self.robot
        people = np.hstack([c.pos, c.vel]) if len(c.agents) else np.zeros((0, 4))
        return Observation(self.time - self.task.start_time, self.dt, r.x, r.y, r.theta, r.v, r.w, r.radius,
                           self.task.goal, people, tuple(c.ids), self.world, self._contact)

    def frame(self) -> SimFrame:
        """The current state as a frame (no stepping)."""
        r, d = self.robot, 2 * self.robot.radius
        robot = {"x": round(r.x, 4), "y": round(r.y, 4), "angle": round(r.theta, 4), "speed_x": round(r.v, 4),
                 "speed_y": 0.0, "speed_a": round(r.w, 4), "shape": {"type": "circle", "width": d, "length": d}}
        return SimFrame(self.time, self.tick, self.task.index, robot, self.task.goal.to_json(),
                        self.crowd.to_json(), [dict(o, shape=dict(o["shape"])) for o in self._objects])

    def step(self) -> SimFrame:
        """Advance one tick and return the new frame (the first call returns the initial state)."""
        if self.done:
            raise RuntimeError("the task is finished; call new_task() to continue")
        if self._started:
            v, w = self.controller.act(self.observe())
            self._drive(v, w)
            self.tick += 1
            r = self.robot
            self.crowd.step(self.time, np.array([r.x, r.y]),
                            np.array([r.v * math.cos(r.theta), r.v * math.sin(r.theta)]), r.radius)
        self._started = True
        frame = self.frame()
        self._check()
        return frame

    def _drive(self, v_cmd: float, w_cmd: float) -> None:
        """Unicycle kinematics with acceleration limits; the robot can touch walls/furniture, not enter them."""
        r, dt, ctl = self.robot, self.dt, self.controller
        v = min(V_MAX, max(V_MIN, float(v_cmd)))
        w = min(W_MAX, max(-W_MAX, float(w_cmd)))
        r.v += max(-ctl.accel * dt, min(ctl.accel * dt, v - r.v))
        r.w += max(-ctl.alpha * dt, min(ctl.alpha * dt, w - r.w))
        mid = r.theta + r.w * dt / 2
        old = np.array([r.x, r.y])
        new = old + r.v * dt * np.array([math.cos(mid), math.sin(mid)])
        r.theta = wrap(r.theta + r.w * dt)
        clear = self.world.free_clearance(np.stack([old, new])) - r.radius
        self._contact = bool(clear[1] < -0.008 and clear[1] < clear[0])
        if self._contact:
            lo, hi = 0.0, 1.0  # move up to contact (a few millimetres in), then stop
            for _ in range(7):
                mid_s = (lo + hi) / 2
                c = self.world.free_clearance((old + (new - old) * mid_s)[None, :])[0] - r.radius
                lo, hi = (mid_s, hi) if c >= -0.006 or c >= clear[0] else (lo, mid_s)
            new = old + (new - old) * lo
            r.v = 0.0
            r.contacts += 1
        r.x, r.y = float(new[0]), float(new[1])

    def _check(self) -> None:
        r, task = self.robot, self.task
        g = task.goal
        ok = math.hypot(g.x - r.x, g.y - r.y) < g.pos_threshold and abs(wrap(r.theta - g.angle)) < g.angle_threshold
        if ok or self.time - task.start_time >= task.max_duration - 1e-9:
            task.outcome, task.end_time, self.done = ("success" if ok else "timeout"), self.time, True

    def new_task(self, rng: np.random.Generator, contexts: list[str] | None = None,
                 max_duration: float | None = None, controller: str | None = None) -> SimTask:
        """Start the next go-to task from where the robot is; people keep moving (live runs).

        A new goal and tolerances are drawn from `rng`, and a context from `contexts` (else the pool given
        to the constructor, else the current context is kept). `controller` switches the robot's policy.
        Half the time a walker is sent across the new route, and half the time someone new will enter.
        """
        if not self.done:
            self.task.outcome, self.task.end_time = "aborted", self.time
        r = self.robot
        keep_away = [(float(x), float(y), 1.6) for x, y, gr in zip(self.crowd.pos[:, 0], self.crowd.pos[:, 1],
                                                                       self.crowd.group, strict=True) if gr >= 0]
        goal = _random_goal(rng, self.world, (r.x, r.y), r.radius, keep_away)
        if goal is None:
            goal = _random_goal(rng, self.world, (r.x, r.y), r.radius, [])
        if goal is None:  # pragma: no cover - a room always has free space
            raise RuntimeError("no free space for a new goal")
        route = [(r.x, r.y), *self.world.route((r.x, r.y), (goal.x, goal.y))]
        budget = max_duration if max_duration is not None else _time_budget(_polyline_length(route))
        pool = contexts if contexts is not None else self.contexts
        context = str(pool[int(rng.integers(len(pool)))]) if pool else self.task.context
        self.task = SimTask(self.task.index + 1, goal, context, self.time, budget)
        if rng.random() < 0.5 and (cross := _crossing(rng, self.world, route)) is not None:
            self.crowd.assign_crossing(cross[0], cross[1])
        if self.world.room.entrances and rng.random() < 0.5 and len(self.crowd.agents) + len(self.crowd.pending) < 16:
            speed = round(float(np.clip(rng.normal(1.0, 0.15), 0.6, 1.3)), 3)
            self.crowd.add(_transient(rng, self.world.room, speed, self.time + float(rng.uniform(0.0, 0.5 * budget))))
        if controller is not None:
            ctl_rng = np.random.default_rng([self.scenario.seed, 3, self.task.index])
            self.controller = make_controller(controller, ctl_rng)
        self.controller.reset()
        self.done = False
        return self.task


def trajectory_dict(frames: list[dict[str, Any]], walls: list[list[float]], metadata: dict[str, Any] | str,
                    context: str | None = None) -> dict[str, Any]:
    """Assemble a SocNav trajectory dict (metadata is stored as a compact JSON string, as the format wants)."""
    out: dict[str, Any] = {"sequence": frames, "walls": walls,
                           "metadata": metadata if isinstance(metadata, str) else json.dumps(metadata,
                                                                                            separators=(",", ":"))}
    if context is not None:
        out["context_description"] = context
    return out


def run_episode(scenario: Scenario, epoch: float = 0.0) -> dict[str, Any]:
    """Simulate one task to success or timeout and return it as a complete SocNav trajectory dict."""
    sim = Simulation(scenario)
    frames = []
    while not sim.done:
        frames.append(sim.step().to_json(epoch))
    meta = {**scenario.summary(), "outcome": sim.outcome, "robot_contacts": sim.robot.contacts}
    return trajectory_dict(frames, scenario.room.walls_json(), meta, scenario.context)
