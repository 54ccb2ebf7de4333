"""Context quantisation: the 10 variables, tables, and resolution of a context to its values."""

from socnav_stream.context.resolve import ResolvedContext, resolve_context
from socnav_stream.context.table import ContextTable, load_table, parse_csv, parse_json, parse_values
from socnav_stream.context.variables import CONTEXT_VARIABLES, PROMPT_TEMPLATE, QUERY_PHRASES, prompt_for

__all__ = [
    "CONTEXT_VARIABLES",
    "PROMPT_TEMPLATE",
    "QUERY_PHRASES",
    "ContextTable",
    "ResolvedContext",
    "load_table",
    "parse_csv",
    "parse_json",
    "parse_values",
    "prompt_for",
    "resolve_context",
]
