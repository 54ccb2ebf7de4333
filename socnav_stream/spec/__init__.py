"""The SocNav trajectory and rater file formats: models, tolerant reading, canonical writing."""

from socnav_stream.spec.issues import Issue
from socnav_stream.spec.ratings import AnswerObject, RaterFile, RatingTuple, parse_rater_text, read_rater_file
from socnav_stream.spec.reading import (
    load_json,
    parse_trajectory,
    read_trajectory,
    summarise,
    write_trajectory,
)
from socnav_stream.spec.trajectory import Frame, Goal, Grid, Object, Person, Robot, Shape, Trajectory

__all__ = [
    "AnswerObject",
    "Frame",
    "Goal",
    "Grid",
    "Issue",
    "Object",
    "Person",
    "RaterFile",
    "RatingTuple",
    "Robot",
    "Shape",
    "Trajectory",
    "load_json",
    "parse_rater_text",
    "parse_trajectory",
    "read_rater_file",
    "read_trajectory",
    "summarise",
    "write_trajectory",
]
