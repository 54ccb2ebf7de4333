"""Scenario simulation: the project's own source of episodes (examples, synthetic data, live demo).

`Scenario.random(rng)` / `Scenario.from_seed(seed)` describe an episode; `Simulation(scenario).step()`
advances it one tick (for a live bus); `run_episode(scenario)` returns a whole SocNav trajectory dict.
"""

from socnav_stream.sim.controllers import CONTROLLER_NAMES, CONTROLLERS, Controller, Observation, make_controller
from socnav_stream.sim.example import example_trajectory
from socnav_stream.sim.people import PERSON_KINDS, Crowd, PersonSpec
from socnav_stream.sim.scenario import Scenario, SimFrame, SimTask, Simulation, run_episode, trajectory_dict
from socnav_stream.sim.world import Door, Furniture, Partition, Room, SimGoal, World, random_furniture

__all__ = [
    "CONTROLLERS",
    "CONTROLLER_NAMES",
    "PERSON_KINDS",
    "Controller",
    "Crowd",
    "Door",
    "Furniture",
    "Observation",
    "Partition",
    "PersonSpec",
    "Room",
    "Scenario",
    "SimFrame",
    "SimGoal",
    "SimTask",
    "Simulation",
    "World",
    "example_trajectory",
    "make_controller",
    "random_furniture",
    "run_episode",
    "trajectory_dict",
]
