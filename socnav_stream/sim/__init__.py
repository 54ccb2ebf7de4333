"""Scenario simulation: the project's own source of episodes (examples, synthetic data, live demo)."""

from socnav_stream.sim.example import example_trajectory

__all__ = ["example_trajectory"]
