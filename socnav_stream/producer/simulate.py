"""Live simulated robots: the project's scenario simulator driving producers, one go-to task after another.

Each robot has its own room, people and controller (careful, fast, oblivious, colliding, stalling,
wobbly); when a task ends (success or timeout) it publishes `end` with the outcome and starts the next
task with a context drawn from the context table. This is the data source of the demo and benchmarks.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from socnav_stream.context.table import demo_table
from socnav_stream.producer.producer import Producer
from socnav_stream.sim.scenario import Scenario, Simulation


@dataclass
class SimulatedRobot:
    """One simulated robot: a `Simulation` publishing through its own `Producer` (built by `make_fleet`).

    producer: where its samples go. sim: the running simulation. rng: the random source for new tasks.
    contexts: context descriptions new tasks draw from. epoch: wall time (s) of simulation time 0.
    tasks_done: tasks finished so far (success or timeout).
    """

    producer: Producer
    sim: Simulation
    rng: np.random.Generator
    contexts: list[str]
    epoch: float
    tasks_done: int = 0
    _announced: bool = False
    _task_no: int = field(default=0)

    def _task(self, t: float) -> None:
        g = self.sim.task.goal
        self._task_no += 1
        self.producer.task(g.x, g.y, g.angle, task_id=f"task-{self._task_no}", pos_threshold=g.pos_threshold,
                           angle_threshold=g.angle_threshold, context=self.sim.task.context, t=t)
        self.producer.start(t=t)

    def tick(self) -> None:
        """Publish one simulation tick (and the task boundaries around it)."""
        sim = self.sim
        t = round(self.epoch + sim.time, 3)
        if not self._announced:
            self.producer.environment(sim.world.room.walls_json(), t=t)
            self._task(t)
            self._announced = True
        frame = sim.step()
        t = round(self.epoch + frame.time, 3)
        self.producer.humans(frame.people, t=t)
        self.producer.objects(frame.objects, t=t)
        r = frame.robot
        self.producer.robot(r["x"], r["y"], r["angle"], t=t, speed_x=r["speed_x"], speed_a=r["speed_a"],
                            shape=r["shape"] if not self.tasks_done and frame.tick == 0 else None, drive="differential")
        if sim.done:
            self.producer.end(sim.outcome or "end", t=t)
            self.tasks_done += 1
            sim.new_task(self.rng, self.contexts)
            self._task(t)


def make_fleet(session: Any, robots: int, *, seed: int = 0, fleet: str = "sim", contexts: list[str] | None = None,
               epoch: float | None = None) -> list[SimulatedRobot]:
    """Build `robots` simulated robots, each with its own scenario and `Producer` on `session`.

    session: an open Zenoh session. robots: how many (named robot000, robot001, ...).
    seed: seeds the scenarios and task draws (same seed, same fleet). fleet: the fleet id of every robot.
    contexts: context descriptions to draw tasks from (default: every context of the bundled table).
    epoch: wall time (s) of simulation time 0 (default: now), so timestamps look live.
    """
    contexts = contexts or sorted(demo_table().rows)
    epoch = time.time() if epoch is None else epoch
    out = []
    for i in range(robots):
        rng = np.random.default_rng([seed, i])
        scenario = Scenario.from_seed(seed * 10_000 + i, contexts=contexts)
        producer = Producer(session, fleet, f"robot{i:03d}")
        out.append(SimulatedRobot(producer, Simulation(scenario), rng, contexts, epoch))
    return out


def run_fleet(fleet: list[SimulatedRobot], duration: float, *, rate: float | None = 1.0,
              stop: threading.Event | None = None, on_tick: Callable[[int], None] | None = None) -> int:
    """Step every robot at the simulation's 10 Hz for `duration` simulated seconds; returns ticks run.

    fleet: the robots (`make_fleet`). duration: simulated seconds.
    rate: speed relative to real time (None: as fast as possible).
    stop: set it to stop early (checked every tick). on_tick: called with the tick index after each tick.
    Ends the open tasks with 'simulation stopped'."""
    if not fleet:
        return 0
    dt = fleet[0].sim.dt
    ticks = round(duration / dt)
    wall0 = time.monotonic()
    done = 0
    for k in range(ticks):
        if stop is not None and stop.is_set():
            break
        if rate is not None:
            delay = k * dt / rate - (time.monotonic() - wall0)
            if delay > 0:
                if stop is not None:
                    if stop.wait(delay):
                        break
                else:
                    time.sleep(delay)
        for robot in fleet:
            robot.tick()
        done += 1
        if on_tick is not None:
            on_tick(k)
    for robot in fleet:
        t = round(robot.epoch + robot.sim.time, 3)
        robot.producer.end("simulation stopped", t=t)
    return done
