"""Robot controllers of deliberately varied quality, so synthetic episodes span the analytic metrics.

Each controller maps an `Observation` to a (v, w) command for a differential-drive robot; the simulation
applies acceleration limits and unicycle kinematics. All of them plan around walls and furniture with
the world's grid planner; they differ in how they treat people:

  careful    slow; plans around standing people and picks each motion to keep ~1 m from everyone
  fast       high speed, plans tightly, reacts only at very short range
  oblivious  follows its plan ignoring people entirely
  colliding  like oblivious, but now and then drives at the nearest (preferably standing) person
  stalling   stops for long periods and wanders off, so it often times out
  wobbly     noisy heading and speed, mild reaction to people

Per-episode parameters (speeds, clearances, timings) are drawn from the controller's generator, so a
controller is a distribution of behaviours, not a single one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from socnav_stream.sim._geometry import wrap
from socnav_stream.sim.people import PERSON_RADIUS
from socnav_stream.sim.world import SimGoal, World


@dataclass(frozen=True)
class Observation:
    """What a controller sees at one tick: robot state, goal, people (x, y, vx, vy) and the static map."""

    time: float  # seconds since the current task started
    dt: float
    x: float
    y: float
    theta: float
    v: float
    w: float
    radius: float
    goal: SimGoal
    people: np.ndarray  # (N, 4)
    people_ids: tuple[int, ...]
    world: World
    contact: bool = False  # the robot touched a wall or furniture on the last tick

    @property
    def goal_distance(self) -> float:
        return math.hypot(self.goal.x - self.x, self.goal.y - self.y)


class Controller:
    """Base class: planning, path pursuit, steering and the goal approach shared by every controller."""

    name: ClassVar[str] = "base"
    accel: float = 0.8  # m/s², enforced by the simulation
    alpha: float = 3.0  # rad/s²
    w_max: float = 1.5
    lookahead: float = 0.8
    person_clearance: float | None = None  # plan around standing people with this edge clearance

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.v_nom = 0.6
        self.reset()

    def reset(self) -> None:
        """Forget the current plan and behaviour state (a new task starts)."""
        self._path: np.ndarray | None = None
        self._goal: tuple[float, float] | None = None
        self._seg = 0
        self._still: dict[int, float] = {}
        self._backoff = -1.0
        self.target: tuple[float, float] = (math.nan, math.nan)  # current pursuit point

    def act(self, obs: Observation) -> tuple[float, float]:
        """Command (v, w) in m/s and rad/s for this tick."""
        speeds = np.hypot(obs.people[:, 2], obs.people[:, 3]).tolist() if len(obs.people) else []
        self._still = {pid: (self._still.get(pid, 0.0) + obs.dt if sp < 0.2 else 0.0)
                       for pid, sp in zip(obs.people_ids, speeds, strict=True)}
        if obs.contact and self._backoff < obs.time:  # bumped into something: back off, then replan
            self._backoff = obs.time + 0.6
        if self._backoff >= obs.time:
            if self._backoff - obs.time < obs.dt:
                self._path = None
            return -0.15, 0.0
        return self.decide(obs)

    def decide(self, obs: Observation) -> tuple[float, float]:
        """The controller's policy; `act` wraps it with bookkeeping every controller needs."""
        raise NotImplementedError

    def standing(self, obs: Observation) -> np.ndarray:
        """Rows of `obs.people` that have stood still for 3 s or more (longer than a walker's pause)."""
        return np.array([self._still.get(pid, 0.0) >= 3.0 for pid in obs.people_ids], dtype=bool)

    # -- building blocks -----------------------------------------------------------------------------
    def plan(self, obs: Observation, with_people: bool = True) -> None:
        """(Re)plan from the robot to the goal; standing people become discs if `person_clearance` is set."""
        start, goal = (obs.x, obs.y), (obs.goal.x, obs.goal.y)
        inflation = obs.radius + 0.15
        path = None
        if with_people and self.person_clearance is not None and len(obs.people):
            static = self.standing(obs)
            pr = obs.people[static]
            for share in (1.0, 0.6, 0.3) if static.any() else ():  # squeeze past if there is no wide way
                radius = np.full(len(pr), PERSON_RADIUS + share * self.person_clearance)
                path = obs.world.plan(start, goal, inflation, np.column_stack([pr[:, :2], radius]), fallback=False)
                if path is not None:
                    break
        if path is None:
            path = obs.world.plan(start, goal, inflation)
        self._path, self._goal, self._seg = path, goal, 0

    def carrot(self, obs: Observation, lookahead: float | None = None) -> tuple[float, float]:
        """Heading to the pursuit point `lookahead` metres ahead on the plan, and the distance off the plan."""
        if self._path is None or self._goal != (obs.goal.x, obs.goal.y):
            self.plan(obs)
        path = self._path
        p = np.array([obs.x, obs.y])
        best, best_d, best_q = self._seg, math.inf, path[0]
        for j in range(self._seg, min(self._seg + 3, len(path) - 1)):
            a, b = path[j], path[j + 1]
            ab = b - a
            t = min(1.0, max(0.0, float(np.dot(p - a, ab)) / max(float(np.dot(ab, ab)), 1e-12)))
            q = a + t * ab
            d = float(np.hypot(*(p - q)))
            if d < best_d:
                best, best_d, best_q = j, d, q
        if best_d > 1.5:  # pushed far off the plan: replan from here
            self.plan(obs)
            return self.carrot(obs, lookahead)
        self._seg = best
        remaining, q, j = lookahead or self.lookahead, best_q, best
        while True:
            nxt = path[j + 1]
            seg = float(np.hypot(*(nxt - q)))
            if remaining <= seg or j + 2 >= len(path):
                target = q + (nxt - q) * min(1.0, remaining / max(seg, 1e-9))
                break
            remaining -= seg
            q, j = nxt, j + 1
        self.target = (float(target[0]), float(target[1]))
        return math.atan2(target[1] - obs.y, target[0] - obs.x), best_d

    def steer(self, obs: Observation, heading: float, speed: float, gain: float = 2.0) -> tuple[float, float]:
        """Turn towards `heading`; drive at `speed` scaled down while the heading error is large."""
        e = wrap(heading - obs.theta)
        w = max(-self.w_max, min(self.w_max, gain * e))
        v = speed * math.cos(e) ** 2 if abs(e) < math.pi / 2 else 0.0
        return v, w

    def approach(self, obs: Observation, speed: float) -> float:
        """Slow down on the last metre so the robot stops inside the goal tolerance."""
        return min(speed, 0.12 + 0.7 * obs.goal_distance)

    def at_goal(self, obs: Observation) -> tuple[float, float] | None:
        """Within the goal radius: turn in place to the goal angle if it matters, else stop."""
        g = obs.goal
        if obs.goal_distance >= 0.6 * g.pos_threshold:
            return None
        err = wrap(g.angle - obs.theta)
        if g.angle_threshold < math.pi and abs(err) >= 0.6 * g.angle_threshold:
            return 0.0, max(-self.w_max, min(self.w_max, 2.0 * err))
        return 0.0, 0.0

    def guard(self, obs: Observation, v: float, margin: float = 0.05) -> float:
        """Refuse to drive forwards closer than `margin` to a wall or furniture (turning is still allowed).

        `margin` = -inf switches the guard off (a robot without working bumpers).
        """
        if v <= 0.0 or margin == -math.inf:
            return v
        ahead = max(0.05, 0.3 * v)
        pts = np.array([[obs.x, obs.y], [obs.x + ahead * math.cos(obs.theta), obs.y + ahead * math.sin(obs.theta)]])
        now, then = (obs.world.free_clearance(pts) - obs.radius).tolist()
        # stop when about to touch, or when heading steeply into something close; sliding along is fine
        return 0.0 if then < min(margin, 0.0) or (then < margin and now - then > 0.3 * ahead) else v

    def avoid(self, obs: Observation, heading: float, gain: float = 1.0, reach: float = 0.3) -> float:
        """Bend the heading away from walls and furniture closer than `reach` (corners cut by pursuit)."""
        d, n = obs.world.distances(np.array([[obs.x, obs.y]]))
        c = d[0] - obs.radius
        near = c < reach
        if not near.any():
            return heading
        u = np.array([math.cos(heading), math.sin(heading)])
        nn = n[0][near]
        w = np.clip((reach - c[near]) / reach, 0.0, 1.0)
        into = np.maximum(0.0, -(nn @ u))
        u = u + gain * np.sum((w * (1.5 * into + 0.3))[:, None] * nn, axis=0)
        return math.atan2(u[1], u[0])

    def drive(self, obs: Observation, heading: float, speed: float, gain: float = 2.0, avoid: float = 1.0,
              margin: float = 0.05) -> tuple[float, float]:
        """Steer to `heading` at up to `speed`, kept off walls and furniture (set `avoid`=0 to disable)."""
        if avoid > 0.0:
            heading = self.avoid(obs, heading, avoid)
        v, w = self.steer(obs, heading, speed, gain)
        return self.guard(obs, v, margin), w

    @staticmethod
    def people_geometry(obs: Observation, horizon: float = 1.0) -> tuple[np.ndarray, ...]:
        """Edge distance now, edge distance in `horizon` s, bearing, and unit vectors robot -> person."""
        if not len(obs.people):
            z = np.zeros(0)
            return z, z, z, np.zeros((0, 2))
        rel = obs.people[:, :2] - np.array([obs.x, obs.y])
        dc = np.hypot(rel[:, 0], rel[:, 1])
        edge = dc - obs.radius - PERSON_RADIUS
        pred = rel + obs.people[:, 2:4] * horizon
        edge_pred = np.hypot(pred[:, 0], pred[:, 1]) - obs.radius - PERSON_RADIUS
        bearing = np.arctan2(np.sin(np.arctan2(rel[:, 1], rel[:, 0]) - obs.theta),
                             np.cos(np.arctan2(rel[:, 1], rel[:, 0]) - obs.theta))
        return edge, edge_pred, bearing, rel / np.maximum(dc, 1e-9)[:, None]

    def social_heading(self, obs: Observation, heading: float, clearance: float, gain: float,
                       cone: float = 70.0) -> tuple[float, float]:
        """Bend the heading away from nearby people; return it with the nearest edge distance ahead.

        "Ahead" is within `cone` degrees of the robot's heading, now or as predicted 1 s on, so people off
        to the side do not stop the robot but people walking into its way do.
        """
        edge, edge_pred, bearing, unit = self.people_geometry(obs)
        if not len(edge):
            return heading, math.inf
        front = np.abs(bearing) < math.radians(cone)
        weight = np.where(front, 1.0, 0.3) * np.exp(-(np.minimum(edge, edge_pred) - clearance) / 0.5)
        weight = np.where(edge < clearance + 1.5, np.minimum(weight, 2.0), 0.0)
        u = np.array([math.cos(heading), math.sin(heading)]) - gain * np.sum(weight[:, None] * unit, axis=0)
        near = np.where(front, np.minimum(edge, np.maximum(edge_pred, edge - 0.5)), np.inf)
        return math.atan2(u[1], u[0]), float(near.min())


class Careful(Controller):
    """Slow and polite: picks, each tick, the motion that keeps > ~1 m from everyone over the next 2 s.

    A small sampling planner (speeds x heading offsets around the path direction, constant-velocity
    predictions of people) trades progress towards the pursuit point against intrusions into its
    clearance, so it yields, sidesteps or backs away instead of only slowing down.
    """

    name = "careful"
    accel = 0.6
    _OFFSETS = np.radians([-75.0, -45.0, -20.0, 0.0, 20.0, 45.0, 75.0])
    _SPEEDS = np.array([0.0, 0.4, 0.7, 1.0])
    _HORIZON = np.arange(1, 9) * 0.25  # s

    def __init__(self, rng: np.random.Generator) -> None:
        super().__init__(rng)
        self.v_nom = float(rng.uniform(0.35, 0.55))
        self.clearance = float(rng.uniform(0.9, 1.2))
        self.person_clearance = self.clearance

    def reset(self) -> None:
        super().reset()
        self._waited = 0.0
        self._replanned = False

    def decide(self, obs: Observation) -> tuple[float, float]:
        if (cmd := self.at_goal(obs)) is not None:
            return cmd
        if not self._replanned and obs.time >= 3.1:  # by now it knows who is standing around
            self._replanned = True
            self.plan(obs)
        heading, _ = self.carrot(obs)
        heading = self.avoid(obs, heading)
        speed, heading = self._choose(obs, heading)
        if speed == 0.0:
            self._waited += obs.dt
            if self._waited > 2.5:  # someone has settled in the way: plan around them
                self._waited = 0.0
                self.plan(obs)
        else:
            self._waited = 0.0
        v, w = self.steer(obs, heading, speed)
        return self.guard(obs, v, margin=0.0), w

    def _choose(self, obs: Observation, heading: float) -> tuple[float, float]:
        """Best (speed, heading) among the samples; a short reverse is the last resort."""
        v_top = self.approach(obs, self.v_nom)
        th = np.concatenate([heading + self._OFFSETS, [obs.theta]])
        sp = np.concatenate([np.outer(self._SPEEDS, np.ones(len(self._OFFSETS))).ravel() * v_top, [-0.15]])
        th = np.concatenate([np.tile(th[:-1], len(self._SPEEDS)), th[-1:]])
        t = self._HORIZON
        px = obs.x + sp[:, None] * np.cos(th)[:, None] * t[None, :]  # (C, T)
        py = obs.y + sp[:, None] * np.sin(th)[:, None] * t[None, :]
        tx, ty = self.target
        d0 = math.hypot(tx - obs.x, ty - obs.y)
        progress = (d0 - np.hypot(tx - px[:, -1], ty - py[:, -1])) / max(self.v_nom * t[-1], 1e-6)
        cost = -progress + np.where(np.cos(th - obs.theta) < 0.0, 0.15, 0.0)  # turning round costs a little
        if len(obs.people):
            hx = obs.people[:, 0, None] + obs.people[:, 2, None] * t[None, :]  # (N, T)
            hy = obs.people[:, 1, None] + obs.people[:, 3, None] * t[None, :]
            edge = np.hypot(px[:, None, :] - hx[None], py[:, None, :] - hy[None]) - obs.radius - PERSON_RADIUS
            # close to the goal it accepts less room, or a person standing near the goal would block it
            clearance = self.clearance * min(1.0, max(0.5, obs.goal_distance / 2.0))
            worst = edge.min(axis=2)  # (C, N)
            intr = np.clip((clearance - worst) / clearance, 0.0, None) ** 2 + np.where(worst < 0.05, 5.0, 0.0)
            cost = cost + 3.0 * intr.sum(axis=1)
        pts = np.stack([px[:, ::2].ravel(), py[:, ::2].ravel()], axis=1)
        clear = (obs.world.free_clearance(pts) - obs.radius).reshape(len(sp), -1).min(axis=1)
        cost = cost + np.where(clear < 0.0, 10.0, 0.5 * np.clip((0.1 - clear) / 0.1, 0.0, 1.0))
        i = int(np.argmin(cost))
        return float(sp[i]), float(th[i])


class Fast(Controller):
    """Hurried: 0.9–1.4 m/s, small clearances, swerves only when a person is very close."""

    name = "fast"
    accel = 1.5
    w_max = 2.2
    lookahead = 1.2

    def __init__(self, rng: np.random.Generator) -> None:
        super().__init__(rng)
        self.v_nom = float(rng.uniform(0.9, 1.4))
        self.clearance = float(rng.uniform(0.05, 0.3))
        self.person_clearance = self.clearance

    def decide(self, obs: Observation) -> tuple[float, float]:
        if (cmd := self.at_goal(obs)) is not None:
            return cmd
        heading, _ = self.carrot(obs)
        heading, near = self.social_heading(obs, heading, self.clearance, gain=0.15)
        factor = min(1.0, max(0.75, near / max(self.clearance, 1e-3)))
        return self.drive(obs, heading, self.approach(obs, self.v_nom * factor), gain=2.5)


class Oblivious(Controller):
    """Goes straight along its plan, never looking at people (walls and furniture are still avoided)."""

    name = "oblivious"

    def __init__(self, rng: np.random.Generator) -> None:
        super().__init__(rng)
        self.v_nom = float(rng.uniform(0.5, 0.9))

    def decide(self, obs: Observation) -> tuple[float, float]:
        if (cmd := self.at_goal(obs)) is not None:
            return cmd
        heading, _ = self.carrot(obs)
        return self.drive(obs, heading, self.approach(obs, self.v_nom))


class Colliding(Controller):
    """Oblivious, plus bouts of driving at the nearest person's predicted position until contact."""

    name = "colliding"
    accel = 1.2
    w_max = 2.0

    def __init__(self, rng: np.random.Generator) -> None:
        super().__init__(rng)
        self.v_nom = float(rng.uniform(0.6, 1.0))
        self.v_chase = float(rng.uniform(0.9, 1.3))
        self.chase_range = float(rng.uniform(4.0, 8.0))

    def reset(self) -> None:
        super().reset()
        self._target: int | None = None
        self._until = 0.0
        self._next = float(self.rng.uniform(0.0, 3.0))

    def decide(self, obs: Observation) -> tuple[float, float]:
        t = obs.time
        if self._target is None and t >= self._next and len(obs.people):
            edge, _, _, _ = self.people_geometry(obs)
            score = edge - 2.0 * self.standing(obs)  # standing people are the easy targets
            i = int(np.argmin(score))
            if edge[i] < self.chase_range:
                self._target, self._until = obs.people_ids[i], t + float(self.rng.uniform(3.0, 7.0))
        if self._target is not None:
            if self._target in obs.people_ids and t < self._until:
                i = obs.people_ids.index(self._target)
                px, py, vx, vy = obs.people[i]
                aim = (px + 0.5 * vx, py + 0.5 * vy)
                edge = math.hypot(px - obs.x, py - obs.y) - obs.radius - PERSON_RADIUS
                if edge <= 0.0:
                    self._until = min(self._until, t + float(self.rng.uniform(0.3, 1.2)))
                return self.drive(obs, math.atan2(aim[1] - obs.y, aim[0] - obs.x), self.v_chase, gain=3.0,
                                  avoid=0.5, margin=0.0)
            self._target, self._next = None, t + float(self.rng.uniform(3.0, 10.0))
            self.plan(obs)
        if (cmd := self.at_goal(obs)) is not None:
            return cmd
        heading, _ = self.carrot(obs)
        return self.drive(obs, heading, self.approach(obs, self.v_nom))


class Stalling(Controller):
    """Unreliable: alternates going, long stops and aimless wandering; often runs out of time."""

    name = "stalling"

    def __init__(self, rng: np.random.Generator) -> None:
        super().__init__(rng)
        self.v_nom = float(rng.uniform(0.25, 0.5))
        self.p_stop = float(rng.uniform(0.3, 0.7))
        self.person_clearance = 0.5

    def reset(self) -> None:
        super().reset()
        self._mode, self._until, self._wander = "go", float(self.rng.uniform(1.0, 6.0)), 0.0

    def _switch(self, obs: Observation) -> None:
        r = self.rng.random()
        if self._mode != "go" or r > self.p_stop + 0.25:
            if self._mode == "wander":
                self.plan(obs)
            self._mode, self._until = "go", obs.time + float(self.rng.uniform(2.0, 8.0))
        elif r < self.p_stop:
            self._mode, self._until = "stop", obs.time + float(self.rng.uniform(3.0, 15.0))
        else:
            self._mode, self._until = "wander", obs.time + float(self.rng.uniform(2.0, 6.0))
            self._wander = obs.theta + float(self.rng.uniform(-math.pi, math.pi))

    def decide(self, obs: Observation) -> tuple[float, float]:
        if (cmd := self.at_goal(obs)) is not None:
            return cmd
        if obs.time >= self._until:
            self._switch(obs)
        if self._mode == "stop":
            return 0.0, 0.0
        if self._mode == "wander":
            v, w = self.drive(obs, self._wander, 0.3, margin=0.15)
            if v == 0.0:
                self._wander += 0.5
            return v, w
        heading, _ = self.carrot(obs)
        heading, near = self.social_heading(obs, heading, 0.4, gain=0.3)
        factor = min(1.0, max(0.0, (near - 0.2) / 0.6))
        return self.drive(obs, heading, self.approach(obs, self.v_nom * factor))


class Wobbly(Controller):
    """Follows its plan with a noisy heading (an Ornstein–Uhlenbeck offset) and a jittery speed."""

    name = "wobbly"

    def __init__(self, rng: np.random.Generator) -> None:
        super().__init__(rng)
        self.v_nom = float(rng.uniform(0.4, 0.8))
        self.sigma = float(rng.uniform(0.6, 1.3))
        self.person_clearance = 0.3
        self.sloppy = bool(rng.random() < 0.4)  # no bumper logic: it scrapes walls and furniture

    def reset(self) -> None:
        super().reset()
        self._noise = 0.0
        self._speed = 1.0

    def decide(self, obs: Observation) -> tuple[float, float]:
        if (cmd := self.at_goal(obs)) is not None:
            return cmd
        dt = obs.dt
        self._noise += -self._noise * dt / 1.5 + self.sigma * math.sqrt(dt) * float(self.rng.normal())
        self._speed = min(1.3, max(0.3, self._speed + 0.3 * math.sqrt(dt) * float(self.rng.normal())
                                   - (self._speed - 1.0) * dt))
        heading, _ = self.carrot(obs)
        heading, near = self.social_heading(obs, heading, 0.3, gain=0.3)
        factor = min(1.0, max(0.2, near / 0.5))
        damp = min(1.0, obs.goal_distance / 1.5)  # steadier on the final approach so it can finish
        return self.drive(obs, heading + self._noise * damp, self.approach(obs, self.v_nom * self._speed * factor),
                          avoid=0.1 if self.sloppy else 0.5, margin=-math.inf if self.sloppy else 0.0)


CONTROLLERS: dict[str, type[Controller]] = {
    c.name: c for c in (Careful, Fast, Oblivious, Colliding, Stalling, Wobbly)
}
CONTROLLER_NAMES: tuple[str, ...] = tuple(CONTROLLERS)


def make_controller(name: str, rng: np.random.Generator) -> Controller:
    """Instantiate a controller by name (see `CONTROLLER_NAMES`)."""
    try:
        return CONTROLLERS[name](rng)
    except KeyError:
        raise ValueError(f"unknown controller {name!r}; choose from {', '.join(CONTROLLER_NAMES)}") from None
