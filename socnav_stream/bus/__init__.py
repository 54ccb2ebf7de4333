"""Everything Zenoh: sessions, the CLI bus options, key-expression algebra and the `BusService` skeleton.

No module outside `socnav_stream.bus` and `socnav_stream.producer` imports `zenoh`.
"""

from socnav_stream.bus.cli import add_bus_args, open_bus, wait_for_signal
from socnav_stream.bus.service import BusService, Inbound, Request
from socnav_stream.bus.session import BusError, config_plugins, make_config, open_session, undeclare_all

__all__ = ["BusError", "BusService", "Inbound", "Request", "add_bus_args", "config_plugins", "make_config",
           "open_bus", "open_session", "undeclare_all", "wait_for_signal"]
