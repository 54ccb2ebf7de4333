"""Pydantic models of the SocNav trajectory file (SN26_SPEC §A).

The models hold the *canonical* form (lower-case shape types, `length` not `height`, a `goal.human` key,
root-level walls). Real-file variants are mapped onto it by `socnav_stream.spec.reading` before
validation, so the models themselves stay strict about types and finiteness. Unknown keys are kept
(`extra="allow"`) because the format never forbade them and a round trip must lose nothing.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, WithJsonSchema

Number = Annotated[float, Field(allow_inf_nan=False, strict=True)]  # no "1.5" strings, no booleans
Count = Annotated[int, Field(strict=True)]


def _check_id(value: Any) -> Any:
    # ids stay as given (int or float) so a round trip does not turn 3 into 3.0
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError("not a number")
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError("not a finite number")
    return value


Id = Annotated[Any, BeforeValidator(_check_id), WithJsonSchema({"type": "number"})]


class _Model(BaseModel):
    model_config = ConfigDict(extra="allow", allow_inf_nan=False, validate_default=False)


class Shape(_Model):
    """Robot or object footprint. `length` runs along the local x (heading) axis; circles use it as diameter."""

    type: Literal["circle", "rectangle", "polygon"]
    width: Number
    length: Number
    points: list[tuple[Number, Number]] | None = Field(
        default=None, description="Vertices in the local frame, for `polygon` (not scorable in reference mode)."
    )


class Robot(_Model):
    x: Number
    y: Number
    angle: Number
    speed_x: Number = 0.0
    speed_y: Number = 0.0
    speed_a: Number = 0.0
    shape: Shape
    drive: Literal["differential", "omnidirectional", "ackerman", "biomimetic"] | None = Field(
        default=None, description="Drive type (the paper lists it; no upstream field name exists)."
    )


class Goal(_Model):
    type: Literal["go-to", "guide-to", "follow", "interact-with"] = "go-to"
    human: Any = Field(default=None, description="Target human id for guide-to/follow/interact-with; null for go-to.")
    x: Number
    y: Number
    angle: Number
    pos_threshold: Number | None = None
    angle_threshold: Number | None = None


class Person(_Model):
    id: Id
    x: Number
    y: Number
    angle: Number
    keypoints: list[tuple[Number, Number, Number]] | None = Field(
        default=None, description="Optional COCO-18 3-D keypoints, 18 entries of [x, y, z] in metres (world frame)."
    )


class Object(_Model):
    id: Id
    type: str = Field(description="Free text, lower case by convention (chair, table, plant, tv, shelf, ...).")
    x: Number
    y: Number
    angle: Number
    shape: Shape


class Frame(_Model):
    timestamp: Number
    robot: Robot
    goal: Goal
    people: list[Person] = Field(default_factory=list)
    objects: list[Object] = Field(default_factory=list)


class Grid(_Model):
    """Occupancy grid; never read by the metric, and `{}` occurs in real files."""

    width: Count | None = None
    height: Count | None = None
    cell_size: Number | None = None
    x_orig: Number | None = None
    y_orig: Number | None = None
    angle_orig: Number | None = None
    data: list[list[Count]] | None = None


Wall = tuple[Number, Number, Number, Number]


class Trajectory(_Model):
    """One episode: a time-ordered `sequence` of frames plus static walls and optional labels."""

    sequence: list[Frame]
    walls: list[Wall] = Field(default_factory=list)
    grid: Grid | None = None
    metadata: str | None = None
    context_description: str | None = None
    label: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False, strict=True)] | None = None
    area_semantics: str | None = None

    def to_json_dict(self) -> dict[str, Any]:
        """Canonical JSON-ready dict: only the keys that were present or normalised in, extras preserved."""
        return self.model_dump(mode="json", exclude_unset=True)
