"""Opening Zenoh sessions the same way everywhere: explicit endpoints, no multicast scouting.

Multicast scouting would make a test or a laptop demo discover (and talk to) any Zenoh node on the
network; every session here connects or listens only where it is told to.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

from socnav_stream.errors import BusError

__all__ = ["BusError", "config_plugins", "make_config", "open_session", "undeclare_all"]


def make_config(
    *,
    mode: str = "peer",
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | None = None,
    extra: dict[str, Any] | None = None,
) -> Any:
    """A `zenoh.Config`: peer by default, multicast scouting off, explicit endpoints only.

    mode: "peer", "client" or "router" (ignored when `config_file` is given: the file says).
    connect, listen: endpoints such as ``tcp/127.0.0.1:7447``.
    config_file: a Zenoh JSON5 config file (TLS, credentials, ACL) used as the base.
    extra: further ``{json5 path: value}`` settings.
    """
    import zenoh

    try:
        cfg = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
        if not config_file:
            cfg.insert_json5("mode", json.dumps(mode))
            cfg.insert_json5("scouting/multicast/enabled", "false")
            cfg.insert_json5("scouting/gossip/enabled", "true")
        if connect:
            cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if listen or (not config_file and mode == "peer"):
            cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        for key, value in (extra or {}).items():
            cfg.insert_json5(key, json.dumps(value))
    except Exception as exc:  # zenoh raises ZError with the parser's message
        raise BusError(f"invalid Zenoh configuration: {exc}") from None
    return cfg


def open_session(
    *,
    mode: str = "peer",
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | None = None,
    extra: dict[str, Any] | None = None,
) -> Any:
    """A Zenoh session; with no endpoints at all it is process-local (the laptop demo)."""
    import zenoh

    cfg = make_config(mode=mode, connect=connect, listen=listen, config_file=config_file, extra=extra)
    try:
        return zenoh.open(cfg)
    except Exception as exc:
        where = ", ".join([*connect, *listen]) or "no endpoints"
        raise BusError(f"cannot open a Zenoh {mode} session ({where}): {exc}") from None


def undeclare_all(declarations: list[Any]) -> None:
    """Undeclare subscribers, queryables and tokens, ignoring ones already gone with a closed session."""
    for d in declarations:
        try:
            d.undeclare()
        except Exception:  # zenoh raises if the session is already closed; nothing is left to release
            pass
    declarations.clear()


def config_plugins(config_file: str) -> list[str]:
    """The plugin names a Zenoh config file enables (an in-process router cannot load any), or []."""
    import zenoh

    try:
        plugins = json.loads(zenoh.Config.from_file(config_file).get_json("plugins")) or {}
    except Exception:  # no plugins section, or unreadable (open_session reports that)
        return []
    return sorted(plugins)
