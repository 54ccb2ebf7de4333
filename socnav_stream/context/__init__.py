"""Context quantisation: the 10 variables, tables, and resolution of a context to its values."""

from socnav_stream.context.llm import LLMQuantiser, parse_percentile
from socnav_stream.context.resolve import ContextQuantiser, ResolvedContext, resolve_context
from socnav_stream.context.table import (
    DEMO_TABLE_PATH,
    ContextTable,
    demo_table,
    load_table,
    parse_csv,
    parse_json,
    parse_values,
)
from socnav_stream.context.variables import CONTEXT_VARIABLES, PROMPT_TEMPLATE, QUERY_PHRASES, prompt_for

__all__ = [
    "CONTEXT_VARIABLES",
    "DEMO_TABLE_PATH",
    "PROMPT_TEMPLATE",
    "QUERY_PHRASES",
    "ContextQuantiser",
    "ContextTable",
    "LLMQuantiser",
    "ResolvedContext",
    "demo_table",
    "load_table",
    "parse_csv",
    "parse_json",
    "parse_percentile",
    "parse_values",
    "prompt_for",
    "resolve_context",
]
