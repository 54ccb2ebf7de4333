"""Rater (survey answer) files, SN26_SPEC §A.9.

The original survey stored one questionnaire per file, escaped into a JavaScript string literal so that
JSON `\\n` escapes became raw newlines: the files are not valid JSON as stored. Reading strips raw
newlines and tabs first, exactly as every upstream reader does; writing produces proper JSON.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from socnav_stream.errors import RatingsError
from socnav_stream.spec.issues import from_validation_error

Score = Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False, strict=True)]


class AnswerObject(BaseModel):
    """Newer survey: five sliders per video; `overall` is the old single score."""

    model_config = ConfigDict(extra="allow")
    safety: Score | None = None
    predictability: Score | None = None
    naturalness: Score | None = None
    social_appropriateness: Score | None = None
    overall: Score


def _canonical_position(key: str) -> bool:
    """'0', '17': yes. '00', ' 1', '²', '-1': no (they would alias or crash int())."""
    return key.isascii() and key.isdigit() and str(int(key)) == key


class RaterFile(BaseModel):
    """One submitted questionnaire. `answers` maps a question position ("0", "1", ...) to a score."""

    model_config = ConfigDict(extra="allow")
    answers: dict[str, Score | AnswerObject]
    indices: list[int]
    descriptions: list[str]
    age: str | int | None = None
    gender: str | None = None
    country: str | None = None

    def score(self, position: int) -> float | None:
        answer = self.answers.get(str(position))
        if answer is None:
            return None
        return answer.overall if isinstance(answer, AnswerObject) else float(answer)

    def positions(self) -> list[int]:
        """Answered positions, sorted numerically (upstream assumed they were contiguous and sorted)."""
        return sorted(int(key) for key in self.answers if _canonical_position(key))

    def tuples(self) -> list[RatingTuple]:
        """(trajectory id, context, score) for every answered position that has an id and a context."""
        out = []
        for q in self.positions():
            if q < len(self.indices) and q < len(self.descriptions):
                score = self.score(q)
                if score is not None:
                    out.append(RatingTuple(q, self.indices[q], self.descriptions[q], score))
        return out


@dataclass(frozen=True)
class RatingTuple:
    position: int
    trajectory: int
    context: str
    score: float


def parse_rater_text(text: str, name: str = "<input>") -> RaterFile:
    cleaned = text.replace("\n", "").replace("\t", "")
    try:
        raw = json.loads(cleaned)
    except (json.JSONDecodeError, RecursionError, ValueError) as exc:
        raise RatingsError(f"{name}: not a rater file: {exc}") from None
    if not isinstance(raw, dict):
        raise RatingsError(f"{name}: expected a JSON object")
    try:
        return RaterFile.model_validate(raw)
    except ValidationError as exc:
        first = from_validation_error(exc)
        raise RatingsError(f"{name}: " + "; ".join(i.format() for i in first[:3])) from None


def read_rater_file(path: str | os.PathLike[str]) -> RaterFile:
    p = Path(path)
    try:
        text = p.read_bytes().decode("utf-8", errors="strict")
    except (OSError, UnicodeDecodeError) as exc:
        raise RatingsError(f"{p}: cannot read: {exc}") from None
    return parse_rater_text(text, str(p))


def write_rater_file(rater: RaterFile, path: str | os.PathLike[str]) -> None:
    Path(path).write_text(json.dumps(rater.model_dump(mode="json", exclude_unset=True)), encoding="utf-8")
