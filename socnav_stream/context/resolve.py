"""Which context values an episode is scored with: explicit values > explicit text > the file's text."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from socnav_stream.context.table import ContextTable, parse_values
from socnav_stream.errors import ContextError


@dataclass(frozen=True)
class ResolvedContext:
    values: tuple[float, ...]
    text: str | None
    source: str  # "explicit values", "table <path>", ...

    def as_dict(self) -> dict[str, object]:
        return {"values": list(self.values), "text": self.text, "source": self.source}


def resolve_context(
    *,
    values: Sequence[float | str] | None = None,
    text: str | None = None,
    file_context: str | None = None,
    table: ContextTable | None = None,
    warn: Callable[[str], None] | None = None,
) -> ResolvedContext:
    """Explicit arguments always win (the reference's silent preference for the file is a known bug)."""
    chosen = text if text is not None else file_context
    if values is not None:
        return ResolvedContext(parse_values(values), chosen, "explicit values")
    if text is not None and file_context is not None and text.rstrip() != file_context.rstrip() and warn:
        warn(f"context {text!r} overrides the file's context_description {file_context!r}")
    if chosen is None:
        raise ContextError("no context: give --context-values, or --context with a table, "
                           "or a file with context_description")
    if table is None:
        raise ContextError(f"context {chosen!r} needs a context table (--context-table CSV|JSON)")
    return ResolvedContext(table.lookup(chosen), chosen.rstrip(), f"table {table.source}")
