"""Everything Zenoh: sessions, the CLI bus options, key-expression algebra and the `BusService` skeleton.

No module outside `socnav_stream.bus` and `socnav_stream.producer` imports `zenoh`. The names below are
imported on first use, so `socnav_stream.bus.cli` (every command's `--connect` options) stays cheap.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_LAZY = {
    "add_bus_args": "cli", "open_bus": "cli", "wait_for_signal": "cli",
    "BusService": "service", "Inbound": "service", "Request": "service",
    "BusError": "session", "config_plugins": "session", "make_config": "session", "open_session": "session",
    "undeclare_all": "session",
}

if TYPE_CHECKING:
    from socnav_stream.bus.cli import add_bus_args, open_bus, wait_for_signal
    from socnav_stream.bus.service import BusService, Inbound, Request
    from socnav_stream.bus.session import BusError, config_plugins, make_config, open_session, undeclare_all

__all__ = ["BusError", "BusService", "Inbound", "Request", "add_bus_args", "config_plugins", "make_config",
           "open_bus", "open_session", "undeclare_all", "wait_for_signal"]


def __getattr__(name: str) -> Any:
    """Import a public name's module on first access."""
    if name not in _LAZY:
        raise AttributeError(f"module 'socnav_stream.bus' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"socnav_stream.bus.{_LAZY[name]}"), name)
    globals()[name] = value
    return value
