"""File-name hygiene: nothing that comes from data may choose where a file lands."""

from __future__ import annotations

import re

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def safe_component(name: str, default: str = "unnamed", max_len: int = 128) -> str:
    """A single path component: only [A-Za-z0-9._-], no leading dot, never '', '.' or '..'."""
    cleaned = _UNSAFE.sub("_", name).lstrip(".")[:max_len]
    return cleaned if cleaned.strip("_") else default
