"""Command-line options for a Zenoh session, shared by every streaming command (and the exporters).

`add_bus_args(parser)` adds `--connect/--listen/--mode/--zenoh-config`; `open_bus(args)` opens the session
they describe; `wait_for_signal()` blocks a command's main thread until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import signal
import threading
from typing import Any

from socnav_stream.bus.session import open_session


def add_bus_args(p: argparse.ArgumentParser) -> None:
    """Add the Zenoh option group to `p`.

    :param p: the (sub-)command parser.
    """
    g = p.add_argument_group("Zenoh")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on")
    g.add_argument("--mode", choices=("peer", "client"), default=None,
                   help="Zenoh mode (default: client when --connect is given, else peer)")
    g.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 config file (TLS, credentials, ...)")


def open_bus(args: argparse.Namespace) -> Any:
    """Open the Zenoh session described by the options of `add_bus_args`.

    :param args: parsed arguments with `connect`, `listen`, `mode` and `zenoh_config`.
    """
    mode = args.mode or ("client" if args.connect and not args.listen else "peer")
    return open_session(mode=mode, connect=args.connect, listen=args.listen, config_file=args.zenoh_config)


def wait_for_signal(stop: threading.Event | None = None) -> threading.Event:
    """Block until SIGINT/SIGTERM arrives (or `stop` is set); returns the event.

    Handlers are installed only on the main thread (elsewhere `signal.signal` raises); off it, only `stop`
    ends the wait.

    :param stop: an event another thread may set to end the wait early.
    """
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(0.2):  # short waits: the signal handler runs between them
        pass
    return stop
