"""Problems found while reading a file, each with a location such as `sequence[12].people[3].x`."""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from pydantic import ValidationError

Severity = Literal["error", "warning"]


@dataclass(frozen=True)
class Issue:
    severity: Severity
    location: str
    message: str
    count: int = 1

    def format(self, source: str = "") -> str:
        where = f"{source}: " if source else ""
        tag = "warning: " if self.severity == "warning" else ""
        times = f" ({self.count} places)" if self.count > 1 else ""
        return f"{where}{tag}{self.location}: {self.message}{times}"

    def as_dict(self) -> dict[str, Any]:
        return {"severity": self.severity, "location": self.location, "message": self.message, "count": self.count}


def location(parts: Sequence[str | int]) -> str:
    """('sequence', 12, 'people', 3, 'x') -> 'sequence[12].people[3].x'."""
    out = ""
    for part in parts:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out or "(root)"


_MESSAGES = {
    "finite_number": "not a finite number",
    "missing": "required field missing",
    "float_type": "not a number",
    "float_parsing": "not a number",
    "int_type": "not an integer",
    "int_parsing": "not an integer",
    "int_from_float": "not an integer",
    "string_type": "not a string",
    "list_type": "not an array",
    "tuple_type": "not an array",
    "dict_type": "not an object",
    "model_type": "not an object",
    "model_attributes_type": "not an object",
    "too_short": "array too short",
    "too_long": "array too long",
    "less_than_equal": "out of range",
    "greater_than_equal": "out of range",
    "bool_type": "not a boolean",
}


def _describe(value: Any) -> str:
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > 10**30:
        return "an integer too large to be a coordinate"
    if isinstance(value, str):
        return repr(value if len(value) <= 40 else value[:37] + "...")
    if isinstance(value, dict | list):
        return type(value).__name__
    return repr(value)


def from_validation_error(err: ValidationError) -> list[Issue]:
    """One Issue per pydantic error, with the dataset's location syntax and a short human reason."""
    issues = []
    for e in err.errors(include_url=False):
        kind = e["type"]
        if kind == "value_error":
            msg = str(e.get("ctx", {}).get("error", e["msg"]))
        elif kind == "literal_error":
            msg = f"{_describe(e.get('input'))} is not one of {e.get('ctx', {}).get('expected', '')}"
        else:
            msg = _MESSAGES.get(kind, e["msg"][:1].lower() + e["msg"][1:])
            if kind in ("too_short", "too_long") and "ctx" in e:
                msg = f"expected {e['ctx'].get('min_length', e['ctx'].get('max_length'))} items"
            elif kind not in ("missing",) and "input" in e and not isinstance(e["input"], dict | list):
                msg = f"{msg} (got {_describe(e['input'])})"
        loc = [p for p in e["loc"] if not (isinstance(p, str) and re.fullmatch(r"[a-z-]+\[.*\]", p))]
        issues.append(Issue("error", location(loc), msg))
    return issues


_INDEX = re.compile(r"\[\d+\]")


def aggregate(issues: Iterable[Issue]) -> list[Issue]:
    """Fold repeats that differ only by array index into one `sequence[*]...` issue with a count."""
    order: list[tuple[str, str, str]] = []
    groups: dict[tuple[str, str, str], list[Issue]] = {}
    for issue in issues:
        key = (issue.severity, _INDEX.sub("[*]", issue.location), issue.message)
        if key not in groups:
            groups[key] = []
            order.append(key)
        groups[key].append(issue)
    out = []
    for key in order:
        members = groups[key]
        if len(members) == 1:
            out.append(members[0])
        else:
            out.append(Issue(key[0], key[1], key[2], sum(m.count for m in members)))
    return out
