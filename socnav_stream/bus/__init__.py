"""Zenoh session helpers."""

from socnav_stream.bus.session import BusError, make_config, open_session

__all__ = ["BusError", "make_config", "open_session"]
