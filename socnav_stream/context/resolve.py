"""Which context values an episode is scored with.

Values: explicit values > table lookup > quantiser (an LLM, for contexts the table lacks) > error.
Text: explicit text > the file's `context_description`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from socnav_stream.context.table import ContextTable, parse_values
from socnav_stream.errors import ContextError, UnknownContextError


@runtime_checkable
class ContextQuantiser(Protocol):
    """Anything that turns a context into its 10 values, e.g. `socnav_stream.context.llm.LLMQuantiser`."""

    @property
    def label(self) -> str:
        """Where the values come from, e.g. "LLM-quantised with <model>"; becomes `ResolvedContext.source`."""
        ...

    def quantise(self, context: str) -> Sequence[float]: ...


@dataclass(frozen=True)
class ResolvedContext:
    values: tuple[float, ...]
    text: str | None
    source: str  # "explicit values", "table <path>", "LLM-quantised with <model>"

    def as_dict(self) -> dict[str, object]:
        return {"values": list(self.values), "text": self.text, "source": self.source}


def resolve_context(
    *,
    values: Sequence[float | str] | None = None,
    text: str | None = None,
    file_context: str | None = None,
    table: ContextTable | None = None,
    warn: Callable[[str], None] | None = None,
    quantiser: ContextQuantiser | None = None,
) -> ResolvedContext:
    """Explicit arguments always win (the reference's silent preference for the file is a known bug).

    The quantiser is asked only for a context the table lacks (or when there is no table); without one,
    an unknown context raises `UnknownContextError` listing the nearest known contexts.
    """
    chosen = text if text is not None else file_context
    if values is not None:
        return ResolvedContext(parse_values(values), chosen, "explicit values")
    if text is not None and file_context is not None and text.rstrip() != file_context.rstrip() and warn:
        warn(f"context {text!r} overrides the file's context_description {file_context!r}")
    if chosen is None:
        raise ContextError("no context: give --context-values, or --context with a table, "
                           "or a file with context_description")
    key = chosen.rstrip()
    if table is not None and key in table:
        return ResolvedContext(table.lookup(key), key, f"table {table.source}")
    if quantiser is not None:
        return ResolvedContext(parse_values(tuple(quantiser.quantise(key))), key, quantiser.label)
    if table is None:
        raise ContextError(f"context {chosen!r} needs a context table (--context-table CSV|JSON) "
                           "or an LLM quantiser")
    raise UnknownContextError(chosen, table.nearest(key))
