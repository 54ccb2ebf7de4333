"""argparse value types shared by every command: nonsense values fail at parse time with one line (exit 2).

    p.add_argument("--robots", type=positive_int, default=3)
"""

from __future__ import annotations

import argparse
import math
import os
import re
from collections.abc import Callable
from pathlib import Path

# Zenoh link protocols (ECOSYSTEM_NOTES §1f); anything else is a malformed endpoint, not an unreachable one
ENDPOINT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "vsock", "serial")
_ENDPOINT = re.compile(r"^([a-z][a-z0-9-]*)/(\S+)$")


def _number(text: str, kind: type) -> float:
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1."""
    v = int(_number(text, int))
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text} must be at least 1")
    return v


def non_negative_int(text: str) -> int:
    """An integer >= 0."""
    v = int(_number(text, int))
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text} must not be negative")
    return v


def positive_float(text: str) -> float:
    """A finite number > 0."""
    v = float(_number(text, float))
    if v <= 0:
        raise argparse.ArgumentTypeError(f"{text} must be greater than 0")
    return v


def non_negative_float(text: str) -> float:
    """A finite number >= 0."""
    v = float(_number(text, float))
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text} must not be negative")
    return v


def fraction(text: str) -> float:
    """A number in [0, 1]."""
    v = float(_number(text, float))
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"{text} must be between 0 and 1")
    return v


def identifier(what: str) -> Callable[[str], str]:
    """A fleet/robot/episode id type (`wire.keys.check_id`): it becomes a key segment and a file name."""

    def check(text: str) -> str:
        from socnav_stream.wire.keys import check_id

        try:
            return check_id(text, what)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    check.__name__ = what
    return check


def endpoint_problem(text: str) -> str | None:
    """Why `text` is not a Zenoh endpoint (`<protocol>/<address>`, e.g. tcp/127.0.0.1:7447), or None."""
    m = _ENDPOINT.match(text)
    if m is None or m.group(1) not in ENDPOINT_PROTOCOLS:
        proto = text.split("://", 1)[0] if "://" in text else None
        hint = f" ({proto}:// is a URL scheme, not a Zenoh protocol)" if proto else ""
        return (f"malformed Zenoh endpoint {text!r}{hint}: expected PROTOCOL/ADDRESS such as tcp/127.0.0.1:7447 "
                f"(protocols: {', '.join(ENDPOINT_PROTOCOLS)})")
    return None


def endpoint(text: str) -> str:
    """A Zenoh endpoint such as tcp/127.0.0.1:7447."""
    problem = endpoint_problem(text)
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return text


def hostport(text: str) -> str:
    """HOST:PORT with a port 0-65535 (an HTTP listen address)."""
    _host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not HOST:PORT (e.g. 127.0.0.1:9464)")
    return text


def writable_dir_problem(path: str | os.PathLike[str], what: str = "directory") -> str | None:
    """Why `path` cannot be used as an output directory, or None. Creates the directory (as the command
    would) and probes it with a temporary file, so read-only mounts and ACLs count too (root included)."""
    import tempfile

    p = Path(path)
    if p.exists() and not p.is_dir():
        return f"{what} {p} exists and is not a directory"
    try:
        p.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=p, prefix=".socnav-probe-"):
            pass
    except OSError as exc:
        return f"{what} {p} is not writable ({exc.strerror or type(exc).__name__})"
    return None


def archive_dir(text: str) -> str:
    """An archive directory that exists or can be created, and is writable (checked before anything starts)."""
    problem = writable_dir_problem(text, "archive")
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return text


def output_file_problem(path: str | os.PathLike[str]) -> str | None:
    """Why a file cannot be written at `path` (its directory must exist), or None."""
    p = Path(path)
    if p.is_dir():
        return f"{p} is a directory"
    if not p.parent.is_dir():
        return f"cannot write {p}: directory {p.parent} does not exist"
    if not os.access(p.parent, os.W_OK | os.X_OK) or (p.exists() and not os.access(p, os.W_OK)):
        return f"cannot write {p}: permission denied"
    return None


def catalogue_url(text: str) -> str:
    """`--catalogue`: postgresql://..., sqlite:///FILE, a .sqlite file or directory, or ``none``."""
    m = re.match(r"^([A-Za-z][A-Za-z0-9+.-]*)://", text)
    if m and m.group(1).lower() not in ("postgresql", "postgres", "postgresql+psycopg", "sqlite"):
        raise argparse.ArgumentTypeError(f"unsupported catalogue URL {text!r}: use postgresql://USER@HOST/DB, "
                                         "sqlite:///FILE, a directory, or none")
    return text
