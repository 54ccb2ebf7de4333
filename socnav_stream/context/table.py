"""Context quantisation tables (SN26_SPEC §D.4): CSV or JSON, looked up by exact string after rstrip."""

from __future__ import annotations

import csv
import difflib
import io
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from socnav_stream.context.variables import CONTEXT_VARIABLES
from socnav_stream.errors import ContextTableError, UnknownContextError


@dataclass(frozen=True)
class ContextTable:
    """Context string -> its 10 values (0–100) in `CONTEXT_VARIABLES` order. `columns` keeps file order."""

    rows: Mapping[str, tuple[float, ...]]
    source: str = "<memory>"
    columns: tuple[str, ...] = CONTEXT_VARIABLES

    def __len__(self) -> int:
        return len(self.rows)

    def __contains__(self, context: object) -> bool:
        return isinstance(context, str) and context.rstrip() in self.rows

    def lookup(self, context: str) -> tuple[float, ...]:
        """Exact match after right-trimming; no case folding, no fuzzy match (typos are significant keys)."""
        key = context.rstrip()
        try:
            return self.rows[key]
        except KeyError:
            raise UnknownContextError(context, self.nearest(key)) from None

    def nearest(self, context: str, n: int = 3) -> list[str]:
        return difflib.get_close_matches(context, list(self.rows), n=n, cutoff=0.0)


def _values(name: str, row: Mapping[str, object], where: str) -> tuple[float, ...]:
    out = []
    for var in CONTEXT_VARIABLES:
        raw = row.get(var)
        try:
            v = float(raw)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise ContextTableError(f"{where}: context {name!r}: {var}: not a number ({raw!r})") from None
        if not math.isfinite(v) or not 0.0 <= v <= 100.0:
            raise ContextTableError(f"{where}: context {name!r}: {var}: {v!r} is outside 0..100")
        out.append(v)
    return tuple(out)


def parse_csv(text: str, source: str = "<csv>") -> ContextTable:
    reader = csv.DictReader(io.StringIO(text))
    header = reader.fieldnames or []
    missing = [c for c in ("context", *CONTEXT_VARIABLES) if c not in header]
    if missing:
        raise ContextTableError(f"{source}: header lacks column(s) {', '.join(missing)}")
    rows: dict[str, tuple[float, ...]] = {}
    for line_no, row in enumerate(reader, start=2):
        name = (row.get("context") or "").rstrip()
        if not name:
            raise ContextTableError(f"{source}: line {line_no}: empty context")
        if name in rows:
            raise ContextTableError(f"{source}: line {line_no}: duplicate context {name!r}")
        rows[name] = _values(name, row, f"{source}: line {line_no}")
    columns = tuple(c for c in header if c in CONTEXT_VARIABLES)
    return ContextTable(rows, source, columns)


def parse_json(text: str, source: str = "<json>") -> ContextTable:
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, RecursionError, ValueError) as exc:
        raise ContextTableError(f"{source}: invalid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ContextTableError(f"{source}: expected an object of context -> values")
    rows: dict[str, tuple[float, ...]] = {}
    columns: tuple[str, ...] = CONTEXT_VARIABLES
    for name, values in data.items():
        if not isinstance(values, dict):
            raise ContextTableError(f"{source}: context {name!r}: expected an object of variable -> value")
        key = name.rstrip()
        if key in rows:
            raise ContextTableError(f"{source}: duplicate context {key!r}")
        rows[key] = _values(key, values, source)
        if len(rows) == 1:
            columns = tuple(k for k in values if k in CONTEXT_VARIABLES)
    return ContextTable(rows, source, columns)


def load_table(path: str | os.PathLike[str]) -> ContextTable:
    """Load a CSV or JSON table, chosen by extension (content sniffed when the extension is neither)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise ContextTableError(f"{p}: cannot read: {exc}") from None
    if p.suffix.lower() == ".json" or (p.suffix.lower() != ".csv" and text.lstrip().startswith("{")):
        return parse_json(text, str(p))
    return parse_csv(text, str(p))


def parse_values(values: Sequence[float | str]) -> tuple[float, ...]:
    """Explicit `--context-values`: exactly 10 numbers in 0..100."""
    if len(values) != len(CONTEXT_VARIABLES):
        names = ", ".join(CONTEXT_VARIABLES)
        raise ContextTableError(f"context values: expected 10 numbers ({names}), got {len(values)}")
    return _values("<explicit>", dict(zip(CONTEXT_VARIABLES, values, strict=True)), "context values")


DEMO_TABLE_PATH = Path(__file__).resolve().parent.parent / "data" / "contexts.csv"


def demo_table() -> ContextTable:
    """The small table shipped with the package: values set by hand for the simulator and demo, NOT the
    LLM quantisation the published SN26 model was trained with (pass that table explicitly)."""
    return load_table(DEMO_TABLE_PATH)
