"""The `socnav` command. Each command group lives in its own module and registers its sub-commands.

Errors a user can cause are `SocnavError`s (and OS errors such as a missing directory): printed as one
line, exit status from the error, and a traceback only with `--debug` (accepted before or after the
sub-command). Ctrl-C exits 130 after the command has shut down cleanly.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import re
import signal
import socket
import sys
import traceback
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from exporters import cli as _exporters
from socnav_stream import __version__
from socnav_stream._argtypes import endpoint_problem
from socnav_stream.cli import _archive, _core, _data, _demo, _model, _ops, _rate, _render, _stream
from socnav_stream.errors import SocnavError
from socnav_stream.ratings import cli as _ratings

_GROUPS = (_core, _model, _data, _ratings, _stream, _ops, _exporters, _demo, _archive, _render, _rate)

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_INTERNAL, EXIT_INTERRUPTED = 0, 1, 2, 3, 130

EPILOG = """\
examples:
  socnav demo                                   everything in one process for a minute (no router)
  socnav validate trip.json                     every problem of a trajectory file, with its place
  socnav score trip.json --json                 SN26 score with the bundled (demo) model
  socnav router --listen tcp/127.0.0.1:7447     then aggregator / worker / simulate --connect tcp/127.0.0.1:7447
  socnav status --connect tcp/127.0.0.1:7447    who is alive, open episodes, queues, lag
  socnav COMMAND --help                         options of one command, with their defaults

exit status:
  0    success
  1    the command failed (invalid input, nothing reached an aggregator, unwritable output, ...)
  2    command-line usage error (unknown option, nonsense value), or an unreadable input file
  3    internal error (a bug: please report it with the output of --debug)
  130  interrupted (Ctrl-C), after a clean shutdown
"""


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Shows each option's default unless its help already states it (or there is nothing to show)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if (default is None or default is False or default is argparse.SUPPRESS or default == []
                or isinstance(action, argparse._HelpAction | argparse._VersionAction)
                or (not action.option_strings and action.nargs not in ("?", "*"))):
            return text
        shown = {getattr(default, "__name__", None) or str(default)}
        if isinstance(default, float) and default.is_integer():
            shown.add(str(int(default)))
        pattern = "|".join(re.escape(x) for x in shown)
        if "%(default)" in text or re.search(rf"\(({pattern})[);,\s]|default[: ]", text):
            return text
        return f"{text} (default: %(default)s)" if text else "default: %(default)s"


class Parser(argparse.ArgumentParser):
    """Usage errors as one line naming the command, then exit 2 (argparse prints the whole usage).

    `description` may be a callable returning the text: it is called only when the help is shown, so a
    description built from heavy modules (e.g. the metric rules) costs nothing at start-up."""

    @property  # type: ignore[override]
    def description(self) -> str | None:
        text = self.__dict__.get("_description")
        return text() if callable(text) else text

    @description.setter
    def description(self, value: Any) -> None:
        self.__dict__["_description"] = value

    def defer(self, add: Callable[[argparse.ArgumentParser], None]) -> None:
        """Call `add(self)` (which adds arguments) only when this parser parses or shows its help.

        The arguments land where `defer` was called, as if `add(self)` had run then. For options whose
        definition needs a heavy import (the aggregator's episode rules), so other commands start fast.
        """
        groups = self._action_groups
        self.__dict__.setdefault("_deferred", []).append(
            (add, len(self._actions), len(groups), [len(g._group_actions) for g in groups]))

    def complete(self) -> Parser:
        """Run the deferred `add`s (last first, so the recorded positions stay valid); returns self."""
        pending = self.__dict__.get("_deferred") or []
        while pending:
            add, n_actions, n_groups, group_sizes = pending.pop()
            groups_before = list(self._action_groups)
            sizes_before = [len(g._group_actions) for g in groups_before]
            actions_before = len(self._actions)
            add(self)
            self._actions[n_actions:] = self._actions[actions_before:] + self._actions[n_actions:actions_before]
            for i, (g, size) in enumerate(zip(groups_before, sizes_before, strict=True)):
                at = group_sizes[i] if i < n_groups else size  # groups made after `defer` keep their order
                g._group_actions[at:] = g._group_actions[size:] + g._group_actions[at:size]
            new_groups = self._action_groups[len(groups_before):]
            self._action_groups[n_groups:] = new_groups + self._action_groups[n_groups:len(groups_before)]
        return self

    def parse_known_args(self, args: Any = None, namespace: Any = None) -> Any:
        self.complete()
        return super().parse_known_args(args, namespace)

    def format_help(self) -> str:
        self.complete()
        return super().format_help()

    def format_usage(self) -> str:
        self.complete()
        return super().format_usage()

    def error(self, message: str) -> Any:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def _subparsers(parser: argparse.ArgumentParser) -> Iterator[argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in dict.fromkeys(action.choices.values()):  # aliases map to the same parser
                yield child
                yield from _subparsers(child)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="socnav", description="Record, archive and score social robot navigation (SN26).",
        epilog=EPILOG, formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"socnav-stream {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logs")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for group in _GROUPS:
        group.register(sub)
    for child in _subparsers(parser):
        child.formatter_class = HelpFormatter
        if isinstance(child, Parser) and child.__dict__.get("_deferred"):
            child.defer(_add_debug)  # after the deferred options, as if they had been added at once
        else:
            _add_debug(child)
    return parser


def _add_debug(child: argparse.ArgumentParser) -> None:
    if not any("--debug" in a.option_strings for a in child._actions):
        # SUPPRESS: `socnav --debug CMD` keeps working, `socnav CMD --debug` sets it too
        child.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                           help="show tracebacks and debug logs")


_RUST_PLACE = re.compile(r"\s*at /\S+?\.rs:\d+\.?")
_JSON5 = re.compile(r'(?:Json5Err\(|JSON error: )Message \{ msg: "(.*?)", location: (?:Some\(Location \{ line: (\d+), '
                    r'column: (\d+) \}\)|None) \}\)?', re.S)
_PEST = re.compile(r"-->\s*(\d+):(\d+)\s*(?:\|[^=]*)?=\s*(.*)$", re.S)


def clean_message(text: str) -> str:
    """One readable line: no Rust source paths, no JSON5 parser structs, no `Single(...)` wrappers."""
    text = _JSON5.sub(lambda m: m.group(1) + (f" (line {m.group(2)}, column {m.group(3)})" if m.group(2) else ""),
                      text)
    text = _PEST.sub(lambda m: f"line {m.group(1)}, column {m.group(2)}: {m.group(3)}", text)
    text = _RUST_PLACE.sub("", text)
    text = re.sub(r"Single\(([^()]*)\)", r"\1", text)
    text = re.sub(r"\s+", " ", text).strip()
    return text.rstrip(".") if text.endswith("..") else text


def _check_endpoints(args: argparse.Namespace) -> str | None:
    for name in ("zenoh_config", "config"):
        path = getattr(args, name, None)
        if name == "config" and args.command != "router":
            continue
        if isinstance(path, str) and not os.path.isfile(path):
            return f"--{name.replace('_', '-')}: {path}: no such file"
    for name in ("connect", "listen"):
        for ep in getattr(args, name, None) or []:
            problem = endpoint_problem(ep) if isinstance(ep, str) else None
            if problem:
                return f"--{name}: {problem}"
    return None


@contextlib.contextmanager
def _sigint_recorder() -> Iterator[Any]:
    """Notices SIGINT whatever handler a command installs (signal.set_wakeup_fd sees every signal)."""
    if not _on_main_thread():
        yield lambda: False
        return
    rsock, wsock = socket.socketpair()
    rsock.setblocking(False)
    wsock.setblocking(False)
    try:
        old = signal.set_wakeup_fd(wsock.fileno(), warn_on_full_buffer=False)
    except (ValueError, OSError):
        rsock.close()
        wsock.close()
        yield lambda: False
        return
    seen: list[int] = []

    def interrupted() -> bool:
        with contextlib.suppress(BlockingIOError, OSError):
            while True:
                data = rsock.recv(256)
                if not data:
                    break
                seen.extend(data)
        return signal.SIGINT in seen

    try:
        yield interrupted
    finally:
        with contextlib.suppress(ValueError, OSError):
            signal.set_wakeup_fd(old)
        rsock.close()
        wsock.close()


def _on_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _error(msg: str) -> None:
    print(f"socnav: error: {clean_message(msg)}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    debug = bool(getattr(args, "debug", False))
    problem = _check_endpoints(args)
    if problem:
        parser.exit(EXIT_USAGE, f"socnav {args.command}: error: {problem}\n")
    logging.basicConfig(
        level=logging.DEBUG if debug else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    with _sigint_recorder() as interrupted:
        try:
            rc = int(args.run(args) or 0)
        except SocnavError as exc:
            if debug:
                traceback.print_exc()
            _error(str(exc))
            rc = exc.exit_code
        except KeyboardInterrupt:
            print("socnav: interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
        except BrokenPipeError:
            with contextlib.suppress(OSError):  # no second error when the interpreter flushes stdout
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return EXIT_OK
        except OSError as exc:  # a missing directory, a read-only file system: the user's to fix
            if debug:
                traceback.print_exc()
            where = f"{exc.filename}: " if exc.filename else ""
            _error(f"{where}{exc.strerror or exc}")
            rc = EXIT_FAILED
        except Exception as exc:  # a bug: still one line unless --debug
            if debug:
                raise
            print(f"socnav: internal error: {type(exc).__name__}: {clean_message(str(exc))} "
                  "(rerun with --debug for details)", file=sys.stderr)
            return EXIT_INTERNAL
        if interrupted() and rc == EXIT_OK:
            return EXIT_INTERRUPTED
    return rc


if __name__ == "__main__":
    sys.exit(main())
