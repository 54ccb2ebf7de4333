"""The `socnav` command. Each command group lives in its own module and registers its sub-commands.

Errors a user can cause are `SocnavError`s: printed as one line, exit status from the error, and a
traceback only with `--debug`.
"""

from __future__ import annotations

import argparse
import logging
import sys
import traceback
from collections.abc import Sequence

from exporters import cli as _exporters
from socnav_stream import __version__
from socnav_stream.cli import _core, _data, _demo, _model, _ops, _stream
from socnav_stream.errors import SocnavError
from socnav_stream.ratings import cli as _ratings

_GROUPS = (_core, _model, _data, _ratings, _stream, _ops, _exporters, _demo)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="socnav", description="Record, archive and score social robot navigation (SN26)."
    )
    parser.add_argument("--version", action="version", version=f"socnav-stream {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logs")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for group in _GROUPS:
        group.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.debug else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.run(args) or 0)
    except SocnavError as exc:
        if args.debug:
            traceback.print_exc()
        print(f"socnav: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("socnav: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except Exception as exc:  # a bug: still one line unless --debug
        if args.debug:
            raise
        print(f"socnav: internal error: {type(exc).__name__}: {exc} (rerun with --debug for details)",
              file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
