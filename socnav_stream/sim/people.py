"""People: a small Helbing-style social-force model with a few behaviours.

Kinds of person:
  * ``walker``: walks between random waypoints (through the door when the room is partitioned), pausing now
    and then;
  * ``group``: stands in a conversation circle, facing its centre, anchored with tiny jitter;
  * ``crosser``: waits beside the robot's route and sets off across it when it would reach the crossing
    point about when the robot does (or at ``t_enter`` at the latest), then becomes a walker;
  * ``transient``: enters through an entrance at ``t_enter``, visits a few places and leaves, so the set of
    people changes during an episode.

Everyone is pushed by the others, by walls and furniture and by the robot (its current and predicted
position), and sidesteps early when the robot is ahead; a quarter of the people are inattentive and react
late. Hard constraints keep people out of walls, inside the room and from walking into the robot on
their own, so contact happens only when the robot drives into someone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from socnav_stream.sim._geometry import segments_cross, wrap
from socnav_stream.sim.world import World

PERSON_KINDS = ("walker", "group", "crosser", "transient")
PERSON_RADIUS = 0.3  # the metric's human radius (SN26_SPEC §B.4), so "collision" means the same here
MAX_SPEED = 1.3
TAU = 0.5  # relaxation time towards the desired velocity, s
A_PEOPLE, B_PEOPLE, LAMBDA = 2.0, 0.3, 0.35
A_OBST, B_OBST = 3.0, 0.15
A_ROBOT, B_ROBOT, ROBOT_LOOKAHEAD = 3.0, 0.4, 0.8
A_EVADE, L_EVADE = 2.5, 1.2  # sideways push when the robot is ahead, decaying over L_EVADE metres
INATTENTIVE = 0.25  # share of people who barely notice the robot (phone, conversation)
WALL_MARGIN = 0.2  # hard minimum distance of a person's centre to any wall or furniture surface


@dataclass(frozen=True)
class PersonSpec:
    """How one person starts. `target`: far side of the crossing (crosser) or exit point (transient).

    `cross_point` is where a crosser's walk meets the robot's route; `t_enter` is a transient's entry time
    and a crosser's latest start.
    """

    kind: str
    x: float
    y: float
    angle: float
    speed: float = 1.0
    group: int = -1
    t_enter: float = 0.0
    target: tuple[float, float] | None = None
    exit_door: tuple[float, float] | None = None
    visits: int = 1
    cross_point: tuple[float, float] | None = None


@dataclass
class _Agent:
    id: int
    spec: PersonSpec
    kind: str
    route: list[tuple[float, float]] = field(default_factory=list)
    pause: float = 0.0
    anchor: tuple[float, float] | None = None
    centre: tuple[float, float] | None = None
    visits_left: int = 0
    leaving: bool = False
    check_t: float = 0.0
    check_d: float = math.inf
    go: bool = True
    lead: float = 0.0


class Crowd:
    """All people of a simulation, stepped together; rows of the state arrays follow `agents`."""

    def __init__(self, world: World, specs: list[PersonSpec], rng: np.random.Generator, dt: float) -> None:
        self.world, self.rng, self.dt = world, rng, dt
        self.agents: list[_Agent] = []
        self.pos = np.zeros((0, 2))
        self.vel = np.zeros((0, 2))
        self.ang = np.zeros(0)
        self.v0 = np.zeros(0)
        self.group = np.zeros(0, dtype=int)
        self.aware = np.zeros(0)
        self.pending: list[tuple[float, int, PersonSpec]] = []
        self.next_id = 1
        self.time = 0.0
        self._robot = (math.inf, math.inf, 0.0)  # x, y, speed: what waiting crossers watch
        centres: dict[int, list[tuple[float, float]]] = {}
        for s in specs:
            if s.kind == "group":
                centres.setdefault(s.group, []).append((s.x, s.y))
        self._centres = {g: (float(np.mean([p[0] for p in m])), float(np.mean([p[1] for p in m])))
                         for g, m in centres.items()}
        for s in specs:
            self.add(s)

    # -- population ----------------------------------------------------------------------------------
    def add(self, spec: PersonSpec) -> int:
        """Register a person (appearing now, or at spec.t_enter for transients); returns their id."""
        pid = self.next_id
        self.next_id += 1
        if spec.kind == "transient" and spec.t_enter > self.time:
            self.pending.append((spec.t_enter, pid, spec))
            self.pending.sort(key=lambda e: (e[0], e[1]))
        else:
            self._activate(pid, spec)
        return pid

    def _activate(self, pid: int, spec: PersonSpec) -> None:
        a = _Agent(pid, spec, spec.kind)
        if spec.kind == "group":
            a.anchor = (spec.x, spec.y)
            a.centre = self._centres.get(spec.group, (spec.x, spec.y))
        elif spec.kind == "walker":
            a.pause = float(self.rng.uniform(0.0, 2.0))
        elif spec.kind == "crosser":
            a.route = self.world.route((spec.x, spec.y), spec.target) if spec.target else []
            a.go, a.lead = False, float(self.rng.uniform(-0.5, 1.5))
        elif spec.kind == "transient":
            a.visits_left = spec.visits
            self._next_destination(a, (spec.x, spec.y))
        self.agents.append(a)
        self.pos = np.vstack([self.pos, [[spec.x, spec.y]]])
        self.vel = np.vstack([self.vel, [[0.0, 0.0]]])
        self.ang = np.append(self.ang, spec.angle)
        self.v0 = np.append(self.v0, spec.speed)
        self.group = np.append(self.group, spec.group if spec.kind == "group" else -1)
        inattentive = self.rng.random() < INATTENTIVE
        self.aware = np.append(self.aware, self.rng.uniform(0.15, 0.4) if inattentive else self.rng.uniform(0.8, 1.2))

    def _entrance_clear(self, spec: PersonSpec, robot_xy: np.ndarray, robot_radius: float) -> bool:
        if math.hypot(spec.x - robot_xy[0], spec.y - robot_xy[1]) < robot_radius + PERSON_RADIUS + 0.6:
            return False
        if not len(self.agents):
            return True
        return bool(np.min(np.hypot(self.pos[:, 0] - spec.x, self.pos[:, 1] - spec.y)) >= 2 * PERSON_RADIUS + 0.3)

    def _remove(self, rows: list[int]) -> None:
        keep = np.setdiff1d(np.arange(len(self.agents)), rows)
        self.agents = [self.agents[i] for i in keep]
        self.pos, self.vel, self.ang = self.pos[keep], self.vel[keep], self.ang[keep]
        self.v0, self.group, self.aware = self.v0[keep], self.group[keep], self.aware[keep]

    def _next_destination(self, a: _Agent, here: tuple[float, float]) -> None:
        """Walkers and visiting transients pick a random free spot (sometimes beyond the partition)."""
        if a.kind == "transient" and a.visits_left <= 0:
            a.leaving = True
            exit_pt = a.spec.target or here
            a.route = self.world.route(here, exit_pt)
            if a.spec.exit_door is not None:
                a.route.append(a.spec.exit_door)
            return
        side = self.world.room.side(*here)
        if self.world.room.partition is not None and self.rng.random() < 0.3:
            side = 1 - side
        dest = self.world.sample_free(self.rng, 0.6, side=side, tries=50) or here
        a.route = self.world.route(here, dest)
        a.visits_left -= 1
        a.check_t, a.check_d = self.time, math.inf

    def assign_crossing(self, a: tuple[float, float], b: tuple[float, float]) -> int | None:
        """Send the free walker nearest to `a` across to `b` (live runs: a crossing for a new task)."""
        walkers = [i for i, ag in enumerate(self.agents) if ag.kind == "walker"]
        if not walkers:
            return None
        i = min(walkers, key=lambda k: math.hypot(self.pos[k, 0] - a[0], self.pos[k, 1] - a[1]))
        ag = self.agents[i]
        here = (float(self.pos[i, 0]), float(self.pos[i, 1]))
        ag.route = self.world.route(here, a) + self.world.route(a, b)
        ag.kind, ag.pause = "crosser", 0.0
        ag.check_t, ag.check_d = self.time, math.inf
        return ag.id

    # -- dynamics ------------------------------------------------------------------------------------
    def _desired(self) -> np.ndarray:
        """Desired velocity of every person, advancing their routes and behaviour states."""
        n = len(self.agents)
        vd = np.zeros((n, 2))
        gone: list[int] = []
        for i, a in enumerate(self.agents):
            p = (float(self.pos[i, 0]), float(self.pos[i, 1]))
            if a.kind == "group":
                dx, dy = a.anchor[0] - p[0], a.anchor[1] - p[1]
                k = min(1.0 / 0.3, 0.6 / max(math.hypot(dx, dy), 1e-9))
                vd[i] = dx * k, dy * k
                continue
            if not a.go:
                if not self._time_to_cross(a, p):
                    continue
                a.go, a.check_t = True, self.time
            if a.pause > 0.0:
                a.pause -= self.dt
                continue
            if not a.route:
                self._arrived(a, p)
                if a.kind == "gone":
                    gone.append(i)
                continue
            wx, wy = a.route[0]
            dx, dy = wx - p[0], wy - p[1]
            dist = math.hypot(dx, dy)
            last = len(a.route) == 1
            if dist < (0.35 if last else 0.5):
                a.route.pop(0)
                if not a.route:
                    self._arrived(a, p)
                    if a.kind == "gone":
                        gone.append(i)
                continue
            if self.time - a.check_t > 2.5:  # stuck behind something: give up on this destination
                if dist > a.check_d - 0.3:
                    self._unstick(a, p)
                    continue
                a.check_t, a.check_d = self.time, dist
            speed = self.v0[i] * (min(1.0, 0.4 + dist) if last else 1.0)
            vd[i] = dx / dist * speed, dy / dist * speed
        if gone:
            self._remove(gone)
            keep = np.setdiff1d(np.arange(n), gone)
            vd = vd[keep]
        return vd

    def _time_to_cross(self, a: _Agent, p: tuple[float, float]) -> bool:
        """A waiting crosser sets off when it would meet the robot at the crossing point (give or take)."""
        if self.time >= a.spec.t_enter or a.spec.cross_point is None:
            return True
        cx, cy = a.spec.cross_point
        rx, ry, speed = self._robot
        t_robot = math.hypot(cx - rx, cy - ry) / max(speed, 0.3)
        return t_robot <= math.hypot(cx - p[0], cy - p[1]) / max(a.spec.speed, 0.3) + a.lead

    def _unstick(self, a: _Agent, p: tuple[float, float]) -> None:
        """No progress for a while (furniture in the way, a crowd): detour via a random nearby spot."""
        if a.kind == "crosser":
            a.kind = "walker"
        if a.kind == "walker" or (a.kind == "transient" and not a.leaving):
            if a.kind == "transient":
                a.visits_left += 1
            self._next_destination(a, p)
        else:
            side = self.world.room.side(*p)
            detour = self.world.sample_free(self.rng, 0.6, side=side, tries=50)
            if detour is not None:
                a.route.insert(0, detour)
        a.check_t, a.check_d = self.time, math.inf

    def _arrived(self, a: _Agent, p: tuple[float, float]) -> None:
        if a.kind == "transient" and a.leaving:
            a.kind = "gone"
            return
        if a.kind == "crosser":
            a.kind = "walker"
        if a.kind == "walker" and self.rng.random() < 0.5:
            a.pause = float(self.rng.uniform(0.5, 3.0))
        self._next_destination(a, p)

    def step(self, time: float, robot_xy: np.ndarray, robot_vel: np.ndarray, robot_radius: float) -> None:
        """Advance everyone by one tick to `time` (people appear and leave here too)."""
        self.time = time
        while self.pending and self.pending[0][0] <= time:
            _, pid, spec = self.pending[0]
            if not self._entrance_clear(spec, robot_xy, robot_radius):
                break  # someone is standing in the doorway: enter a little later
            self.pending.pop(0)
            self._activate(pid, spec)
        if not self.agents:
            return
        self._robot = (float(robot_xy[0]), float(robot_xy[1]), float(np.hypot(*robot_vel)))
        vd = self._desired()
        n = len(self.agents)
        if n == 0:
            return
        pos, vel, dt = self.pos, self.vel, self.dt
        f, d_wall = self._forces(vd, robot_xy, robot_vel, robot_radius)
        vel = vel + f * dt
        cap = np.where(self.group >= 0, 0.8, MAX_SPEED)
        sp = np.hypot(vel[:, 0], vel[:, 1])
        vel *= np.minimum(1.0, cap / np.maximum(sp, 1e-9))[:, None]
        new = pos + vel * dt
        # hard constraints, only for people who could reach a wall or furniture this tick
        near = np.flatnonzero(d_wall < WALL_MARGIN + MAX_SPEED * dt + 0.05)
        if len(near):
            d_o, n_o = self.world.distances(new[near])
            pen = np.maximum(WALL_MARGIN - d_o, 0.0)
            if pen.any():  # pushed back out of walls and furniture, sliding along them
                new[near] += np.sum(pen[..., None] * n_o, axis=1)
                into = np.minimum(np.sum(vel[near][:, None, :] * n_o, axis=-1), 0.0) * (pen > 0)
                vel[near] -= np.sum(into[..., None] * n_o, axis=1)
            crossed = near[segments_cross(pos[near], new[near], self.world.segs)]
            new[crossed] = pos[crossed]  # never through a wall
            vel[crossed] = 0.0
        # nobody walks into the robot on their own; only the robot driving into people makes contact
        rel_new = new - robot_xy[None, :]
        d_new = np.hypot(rel_new[:, 0], rel_new[:, 1])
        d_old = np.hypot(pos[:, 0] - robot_xy[0], pos[:, 1] - robot_xy[1])
        limit = robot_radius + PERSON_RADIUS + 0.02
        into = (d_new < limit) & (d_new < d_old)
        if into.any():
            keep_at = np.minimum(d_old[into], limit)
            new[into] = robot_xy[None, :] + rel_new[into] * (keep_at / np.maximum(d_new[into], 1e-9))[:, None]
        xmin, ymin, xmax, ymax = self.world.room.bounds
        np.clip(new[:, 0], xmin + WALL_MARGIN, xmax - WALL_MARGIN, out=new[:, 0])
        np.clip(new[:, 1], ymin + WALL_MARGIN, ymax - WALL_MARGIN, out=new[:, 1])
        self.pos, self.vel = new, vel
        self._turn(vd)

    def _forces(self, vd: np.ndarray, robot_xy: np.ndarray, robot_vel: np.ndarray,
                robot_radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Social-force accelerations (N, 2), and each person's distance to the nearest wall or furniture."""
        pos, n = self.pos, len(self.agents)
        f = (vd - self.vel) / TAU
        # heading for the anisotropy: desired direction, else current motion, else facing
        hv = np.where(np.hypot(vd[:, 0], vd[:, 1])[:, None] > 1e-6, vd, self.vel)
        hn = np.hypot(hv[:, 0], hv[:, 1])
        e = np.where(hn[:, None] > 1e-6, hv / np.maximum(hn, 1e-9)[:, None],
                     np.stack([np.cos(self.ang), np.sin(self.ang)], axis=1))
        is_group = self.group >= 0
        if n > 1:
            diff = pos[:, None, :] - pos[None, :, :]
            d = np.hypot(diff[..., 0], diff[..., 1])
            nrm = diff / np.maximum(d, 1e-9)[..., None]
            same = (self.group[:, None] == self.group[None, :]) & is_group[:, None]
            mask = ~(np.eye(n, dtype=bool) | same) & (d < 3.0)
            cosphi = -np.sum(nrm * e[:, None, :], axis=-1)
            # people standing in a group hold their place; passers-by do the avoiding
            w = (LAMBDA + (1 - LAMBDA) * (1 + cosphi) / 2) * np.where(is_group, 0.3, 1.0)[:, None]
            mag = np.where(mask, A_PEOPLE * np.exp((2 * PERSON_RADIUS - d) / B_PEOPLE) * w, 0.0)
            f += np.sum(mag[..., None] * nrm, axis=1)
        d_o, n_o = self.world.distances(pos)
        mag = np.where(d_o < 1.5, A_OBST * np.exp((PERSON_RADIUS - d_o) / B_OBST), 0.0)
        f += np.sum(mag[..., None] * n_o, axis=1)
        # the robot: where it is (never closer than furniture would allow) and where it will be
        for centre, gain in ((robot_xy, 1.0), (robot_xy + robot_vel * ROBOT_LOOKAHEAD, 0.5)):
            rel = pos - centre[None, :]
            dc = np.hypot(rel[:, 0], rel[:, 1])
            dr = dc - robot_radius
            mag = gain * A_ROBOT * self.aware * np.exp((PERSON_RADIUS - dr) / B_ROBOT)
            if gain == 1.0:
                mag = np.maximum(mag, A_OBST * np.exp((PERSON_RADIUS - dr) / B_OBST))
            f += (np.where(dr < 3.0, mag, 0.0) / np.maximum(dc, 1e-9))[:, None] * rel
        # walkers who see the robot ahead sidestep early, keeping the side they are already on
        rel = robot_xy[None, :] - pos
        dc = np.maximum(np.hypot(rel[:, 0], rel[:, 1]), 1e-9)
        ahead = np.sum(e * rel, axis=1) / dc > 0.3
        side = np.where(e[:, 0] * rel[:, 1] - e[:, 1] * rel[:, 0] >= 0, -1.0, 1.0)  # robot on the left: go right
        edge = np.maximum(dc - robot_radius - PERSON_RADIUS, 0.0)
        mag = np.where(ahead & ~is_group, A_EVADE * self.aware * np.exp(-edge / L_EVADE), 0.0) * side
        f += mag[:, None] * np.stack([-e[:, 1], e[:, 0]], axis=1)
        f += self.rng.normal(0.0, 1.0, size=(n, 2)) * np.where(is_group, 0.03, 0.15)[:, None]
        return f, d_o.min(axis=1)

    def _turn(self, vd: np.ndarray) -> None:
        """Walkers face where they move; group members face the group centre (with tiny jitter)."""
        for i, a in enumerate(self.agents):
            if a.kind == "group":
                target = math.atan2(a.centre[1] - self.pos[i, 1], a.centre[0] - self.pos[i, 0])
                self.ang[i] = wrap(target + float(self.rng.normal(0.0, 0.03)))
                continue
            vx, vy = self.vel[i]
            if math.hypot(vx, vy) > 0.2:
                target = math.atan2(vy, vx)
            elif not a.go and a.route:
                target = math.atan2(a.route[0][1] - self.pos[i, 1], a.route[0][0] - self.pos[i, 0])
            else:
                continue
            self.ang[i] = wrap(self.ang[i] + max(-0.35, min(0.35, wrap(target - self.ang[i]))))

    # -- output --------------------------------------------------------------------------------------
    @property
    def ids(self) -> list[int]:
        return [a.id for a in self.agents]

    def to_json(self) -> list[dict[str, Any]]:
        """SocNav `people` entries of the people currently in the room."""
        return [{"id": a.id, "x": round(float(p[0]), 4), "y": round(float(p[1]), 4), "angle": round(float(t), 4)}
                for a, p, t in zip(self.agents, self.pos.tolist(), self.ang.tolist(), strict=True)]
