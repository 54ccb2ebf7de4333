"""The survey's control design (SN26_SPEC §F.1).

Control questions sit at fixed questionnaire positions and always show the same (trajectory, context)
pair; five of them are asked again later to measure how consistent a rater is with themselves. The
paper's design is the default; a synthetic or newer survey can describe its own in a JSON file:

    {"controls": [{"position": 7, "trajectory": 3007, "context": "..."}, ...],
     "repeats": {"29": 7, ...},            # repeat position -> the control position it repeats
     "n_positions": 300}                   # optional

The context strings are data keys (they must match the context table), so the typo in position 79's
context ("A assistant robot") is kept verbatim.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from socnav_stream.ratings.errors import ControlDesignError


@dataclass(frozen=True)
class Control:
    position: int
    trajectory: int
    context: str


_PAPER_CONTROLS: tuple[Control, ...] = (
    Control(7, 3007, "A robot is trying to locate the source of a noise in a library."),
    Control(11, 2007, "A robot is navigating as part of a delivery task in a museum."),
    Control(13, 1007, "An office assistant robot keeps track of who is in the office today."),
    Control(17, 7, "A hotel robot is inspecting the floor to ensure it's safe to walk."),
    Control(19, 302, "A drug delivery robot is working in a hospital."),
    Control(23, 1302, "A museum robot roams around looking for people interested in its services."),
    Control(31, 2302, "A robot is performing routine tasks in an office."),
    Control(53, 3102, "A museum guide robot has been asked to go to the goal shown, with no additional context."),
    Control(59, 2002, "A lab assistant robot is looking for potential hazards in its environment."),
    Control(61, 1002, "A cleaning robot working in a hospital is looking for dirty spots to clean."),
    Control(67, 2, "The robot is trying to locate the glasses of a patient in a hospital."),
    Control(71, 3094, "A hospital assistant robot has been asked to go to the goal, with no additional context."),
    Control(73, 2894, "An idle robot working in a museum goes to recharge its battery. It has 13% battery left."),
    Control(79, 1879, "A assistant robot is performing routine tasks in a restaurant."),
    Control(83, 834, "A warehouse robot is moving around while inspecting the air quality."),
)

_PAPER_REPEATS: tuple[tuple[int, int], ...] = ((29, 7), (37, 11), (41, 13), (43, 17), (47, 19))


@dataclass(frozen=True)
class ControlDesign:
    """Fixed control positions plus the (repeat position, original position) pairs of the intra check."""

    controls: tuple[Control, ...]
    repeats: tuple[tuple[int, int], ...]
    n_positions: int = 300

    def __post_init__(self) -> None:
        positions = [c.position for c in self.controls]
        if not positions:
            raise ControlDesignError("control design: no control questions")
        if len(set(positions)) != len(positions):
            raise ControlDesignError("control design: duplicate control positions")
        if any(p < 0 for p in positions):
            raise ControlDesignError("control design: negative control position")
        seen: set[int] = set()
        for rep, orig in self.repeats:
            if orig not in positions:
                raise ControlDesignError(f"control design: repeat {rep} refers to {orig}, which is not a control")
            if rep in positions or rep in seen or rep < 0:
                raise ControlDesignError(f"control design: repeat position {rep} is not a free position")
            seen.add(rep)

    @classmethod
    def paper(cls) -> ControlDesign:
        """The original SocNav3 survey: 15 controls, 5 repeats, 300 positions."""
        return cls(_PAPER_CONTROLS, _PAPER_REPEATS, 300)

    @classmethod
    def from_dict(cls, data: Any, name: str = "<design>") -> ControlDesign:
        if not isinstance(data, dict) or not isinstance(data.get("controls"), list):
            raise ControlDesignError(f"{name}: expected an object with a 'controls' array")
        try:
            controls = tuple(
                Control(int(c["position"]), int(c["trajectory"]), str(c["context"])) for c in data["controls"]
            )
            raw_repeats = data.get("repeats", {})
            items = raw_repeats.items() if isinstance(raw_repeats, dict) else raw_repeats
            repeats = tuple((int(r), int(o)) for r, o in items)
            n_positions = int(data.get("n_positions", 300))
        except (KeyError, TypeError, ValueError) as exc:
            raise ControlDesignError(f"{name}: malformed control design: {exc!r}") from None
        try:
            return cls(controls, repeats, n_positions)
        except ControlDesignError as exc:
            raise ControlDesignError(f"{name}: {exc}") from None

    @classmethod
    def from_json(cls, path: str | os.PathLike[str]) -> ControlDesign:
        p = Path(path)
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ControlDesignError(f"{p}: cannot read control design: {exc}") from None
        return cls.from_dict(data, str(p))

    def to_dict(self) -> dict[str, Any]:
        return {
            "controls": [{"position": c.position, "trajectory": c.trajectory, "context": c.context}
                         for c in self.controls],
            "repeats": {str(r): o for r, o in self.repeats},
            "n_positions": self.n_positions,
        }

    @property
    def control_positions(self) -> tuple[int, ...]:
        """Control positions in design order (the order of the 15-answer control vector)."""
        return tuple(c.position for c in self.controls)

    @property
    def repeat_positions(self) -> tuple[int, ...]:
        return tuple(r for r, _ in self.repeats)

    @property
    def fixed_positions(self) -> frozenset[int]:
        """Every position holding a control pair (controls and their repeats): filed as controls when labelling."""
        return frozenset(self.control_positions) | frozenset(self.repeat_positions)

    @property
    def trajectory_ids(self) -> frozenset[int]:
        return frozenset(c.trajectory for c in self.controls)

    def control_at(self, position: int) -> Control | None:
        """The control pair expected at a fixed position (a repeat resolves to the control it repeats)."""
        target = dict(self.repeats).get(position, position)
        for c in self.controls:
            if c.position == target:
                return c
        return None


PAPER = ControlDesign.paper()


def load_design(path: str | os.PathLike[str] | None) -> ControlDesign:
    """`path` or, when None, the paper's design."""
    return PAPER if path is None else ControlDesign.from_json(path)
