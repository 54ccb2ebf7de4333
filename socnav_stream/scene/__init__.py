"""One scene description per frame (robot, people, objects, walls, goal) and what is made of it: the
Foxglove channels of archived episodes, the occupancy grid of the dataset format, the top-down renderer
(`scene.render`, needs the `render` extra) and the live Foxglove view (`scene.view`, needs `foxglove-sdk`)."""

from socnav_stream.scene import foxglove, grid
from socnav_stream.scene.describe import Footprint, Goal, Person, Robot, Scene, SceneFrame, Thing, describe
from socnav_stream.scene.grid import occupancy_grid, with_grid

__all__ = ["Footprint", "Goal", "Person", "Robot", "Scene", "SceneFrame", "Thing", "describe", "foxglove", "grid",
           "occupancy_grid", "with_grid"]
