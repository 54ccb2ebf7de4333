"""Zenoh session helpers."""

from socnav_stream.bus.session import BusError, make_config, open_session, undeclare_all

__all__ = ["BusError", "make_config", "open_session", "undeclare_all"]
