"""The `socnav export` command: `socnav export prometheus` and `socnav export fleet-log`.

`register(sub)` adds the command to the `socnav` parser (wired in by socnav_stream.cli); `main()` runs the
same sub-commands standalone (`python -m exporters prometheus ...`). The bus options come from
`socnav_stream.bus.cli` (a lower layer), so this module and `socnav_stream.cli` do not import each other.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

from socnav_stream.bus.cli import add_bus_args
from socnav_stream.bus.probe import open_bus_retrying


@contextmanager
def _stop_on_signals() -> Iterator[threading.Event]:
    """An event set by SIGINT/SIGTERM; previous handlers are restored (and none installed off the main thread)."""
    stop = threading.Event()
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _serve(args: argparse.Namespace, make: Callable[[Any], Any], describe: Callable[[Any], str]) -> int:
    """Open the session, start the exporter, wait for a signal, then stop the exporter before closing the session."""
    with _stop_on_signals() as signalled:
        session = open_bus_retrying(args)  # an exporter started before its router waits for it
        try:
            exporter = make(session)
            exporter.start()
            try:
                print(describe(exporter), file=sys.stderr, flush=True)
                while not signalled.wait(0.2):  # short waits: the signal handler runs between them
                    pass
            finally:
                exporter.stop()
        finally:
            session.close()
    return 0


def cmd_prometheus(args: argparse.Namespace) -> int:
    from exporters._base import parse_hostport
    from exporters.prometheus import PrometheusExporter

    host, port = parse_hostport(args.metrics_listen)
    try:  # _created series double the series count for nothing a dashboard uses; this process only
        from prometheus_client import disable_created_metrics

        disable_created_metrics()
    except ImportError:  # pragma: no cover - older prometheus-client
        pass

    def make(session: Any) -> PrometheusExporter:
        return PrometheusExporter(session, host=host, port=port, key_exprs=args.keys, ident=args.id,
                                  max_robots_per_fleet=args.max_robots, max_fleets=args.max_fleets,
                                  live_window=args.live_window)

    return _serve(args, make, lambda e: f"exporter {e.ident} serving metrics on {e.url} (Ctrl-C to stop)")


def cmd_fleet_log(args: argparse.Namespace) -> int:
    from exporters.fleet_log import FleetLogExporter, require_pyarrow

    if args.format == "parquet":
        require_pyarrow()  # before opening a session: a one-line error, nothing to clean up

    def make(session: Any) -> FleetLogExporter:
        return FleetLogExporter(session, args.out, fmt=args.format, key_exprs=args.keys, ident=args.id,
                                cache_size=args.cache_size, dedupe_days=args.dedupe_days or None,
                                join_wait=args.join_wait,
                                parquet_interval=args.parquet_interval, catalogue=args.catalogue)

    return _serve(args, make, lambda e: f"exporter {e.ident} writing {e.fmt} fleet logs into {e.files.dir} "
                                        f"({len(e.files.written)} records already there; Ctrl-C to stop)")


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--keys", action="append", metavar="KEYEXPR",
                   help="only results under these key expressions, e.g. 'socnav/fleetA/**' (repeatable; "
                        "default: every fleet)")
    p.add_argument("--id", help="exporter id for its status and liveliness token (default from the pid)")
    add_bus_args(p)


class _ListenAlias(argparse.Action):
    """`export prometheus --listen`: a Zenoh endpoint (PROTO/ADDR) as everywhere else, or, deprecated, the
    HTTP HOST:PORT that `--http` now takes."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        from socnav_stream._argtypes import endpoint_problem, hostport

        text = str(values)
        if "/" in text and endpoint_problem(text) is None:
            namespace.listen = [*(getattr(namespace, "listen", None) or []), text]
            return
        try:
            namespace.metrics_listen = hostport(text)
        except argparse.ArgumentTypeError as exc:
            parser.error(f"argument {option_string}: {exc}")
        print(f"socnav: warning: export prometheus {option_string} HOST:PORT is deprecated: use --http {text} "
              "(--listen names a Zenoh endpoint in every other command)", file=sys.stderr)


def _add_commands(sub: argparse._SubParsersAction) -> None:
    from socnav_stream._argtypes import catalogue_url, hostport, non_negative_float, non_negative_int, positive_int

    # `--http HOST:PORT` serves /metrics; `--listen` stays a Zenoh endpoint as in every command (an old
    # `--listen HOST:PORT` still works, with a deprecation warning; conflict_handler="resolve" replaces
    # add_bus_args' plain --listen by that alias).
    p = sub.add_parser("prometheus", conflict_handler="resolve",
                       help="serve scores, analytic metrics, errors and service status to Prometheus")
    _common(p)
    p.add_argument("--http", dest="metrics_listen", type=hostport, default="127.0.0.1:9464", metavar="HOST:PORT",
                   help="where to serve /metrics over HTTP (127.0.0.1:9464)")
    p.add_argument("--listen", "--metrics-listen", dest="listen", default=[], action=_ListenAlias, metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (repeatable); a HOST:PORT here is the deprecated form of --http")
    p.add_argument("--zenoh-listen", dest="listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (repeatable; same as --listen ENDPOINT)")
    p.add_argument("--max-robots", type=positive_int, default=1000,
                   help='distinct robot labels per fleet before the rest become "_other" (1000)')
    p.add_argument("--max-fleets", type=positive_int, default=100, help="distinct fleet labels (100)")
    p.add_argument("--live-window", type=non_negative_float, default=5.0,
                   help="a service is live if its status arrived in the last this many s (5)")
    p.set_defaults(run=cmd_prometheus)

    p = sub.add_parser("fleet-log", help="append one record per scored episode to daily JSONL (or Parquet) files")
    p.add_argument("--out", required=True, metavar="DIR", type=_log_dir,
                   help="directory of fleet-log-YYYY-MM-DD.jsonl files (created if missing; must be writable)")
    p.add_argument("--format", choices=("jsonl", "parquet"), default="jsonl",
                   help="parquet also keeps a Parquet copy of each day (needs pyarrow); jsonl stays the source")
    p.add_argument("--cache-size", type=positive_int, default=10000,
                   help="announcements remembered for joining with their scores (10000)")
    p.add_argument("--join-wait", type=non_negative_float, default=2.0,
                   help="hold a score up to this many s for its closed announcement (2; 0: never)")
    p.add_argument("--dedupe-days", type=non_negative_int, default=0,
                   help="read only this many recent days for duplicate detection at start (0: all)")
    p.add_argument("--parquet-interval", type=non_negative_float, default=600.0,
                   help="rewrite changed days' Parquet files at least this often, s (600)")
    p.add_argument("--catalogue", type=catalogue_url, metavar="URL",
                   help="also record every score in this catalogue (postgresql://USER@HOST/DB, sqlite:///FILE "
                        "or an archive directory; default: none)")
    _common(p)
    p.set_defaults(run=cmd_fleet_log)


def _log_dir(text: str) -> str:
    from socnav_stream._argtypes import writable_dir_problem

    problem = writable_dir_problem(text, "fleet-log directory")
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return text


def register(sub: argparse._SubParsersAction) -> None:
    """Add `export {prometheus,fleet-log}` to the `socnav` sub-commands."""
    p = sub.add_parser("export", help="exporters of published results: Prometheus metrics, fleet log files")
    _add_commands(p.add_subparsers(dest="exporter", metavar="EXPORTER", required=True))


def main(argv: Sequence[str] | None = None) -> int:
    """Standalone entry point (`python -m exporters ...`), with the socnav CLI's one-line error convention."""
    import logging

    from socnav_stream.errors import SocnavError

    parser = argparse.ArgumentParser(prog="socnav-export", description="Export published socnav results.")
    parser.add_argument("--debug", action="store_true")
    _add_commands(parser.add_subparsers(dest="exporter", metavar="EXPORTER", required=True))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.debug else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.run(args) or 0)
    except SocnavError as exc:
        if args.debug:
            raise
        print(f"socnav export: error: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    sys.exit(main())
