"""Producers: the robot-side SDK and replay of trajectory files."""

from socnav_stream.producer.producer import Producer
from socnav_stream.producer.replay import replay_paths, replay_trajectory

__all__ = ["Producer", "replay_paths", "replay_trajectory"]
