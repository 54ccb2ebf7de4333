"""Zenoh key-expression algebra for code that must not import zenoh itself (exporters, cores, CLI)."""

from __future__ import annotations

from functools import lru_cache
from typing import Any

from socnav_stream.errors import BusError


@lru_cache(maxsize=4096)
def _kx(expr: str) -> Any:
    import zenoh

    try:
        return zenoh.KeyExpr(expr)
    except Exception as exc:  # zenoh raises ZError naming the offending chunk
        raise BusError(f"invalid key expression {expr!r}: {exc}") from None


def check(expr: str) -> str:
    """Return `expr` if it is a canonical Zenoh key expression, else raise `BusError`.

    :param expr: e.g. ``socnav/fleetA/**``.
    """
    _kx(expr)
    return expr


def includes(outer: str, inner: str) -> bool:
    """Whether every key matched by `inner` is also matched by `outer` (both valid key expressions)."""
    return bool(_kx(outer).includes(_kx(inner)))


def intersects(a: str, b: str) -> bool:
    """Whether some key is matched by both `a` and `b`."""
    return bool(_kx(a).intersects(_kx(b)))
