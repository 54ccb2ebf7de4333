"""Progress of long jobs, the same everywhere: a `rich` bar on a terminal, a log line every few seconds
otherwise (pipes, CI logs, systemd), each with done/total, elapsed time and an ETA.

    with Progress("synth-dataset: simulating", total=200, unit="episodes") as bar:
        for ...:
            bar.advance()
"""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO


def format_duration(seconds: float) -> str:
    """12 s, 3 min 04 s, 1 h 05 min."""
    s = round(seconds)
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


class Progress:
    """Progress of one job.

    :param desc: what is being done ("train", "validate", ...).
    :param total: number of steps (None: unknown, no ETA).
    :param unit: name of a step ("files", "episodes", "batches").
    :param stream: where to write (stderr).
    :param interval: seconds between log lines when `stream` is not a terminal.
    :param enabled: False shows nothing (e.g. `--quiet`).
    :param min_duration: no log line before this many seconds (short jobs stay silent).
    """

    def __init__(self, desc: str, total: int | None = None, *, unit: str = "", stream: TextIO | None = None,
                 interval: float = 5.0, enabled: bool = True, min_duration: float = 2.0) -> None:
        self.desc = desc
        self.total = total
        self.unit = unit
        self.stream = stream or sys.stderr
        self.interval = interval
        self.enabled = enabled
        self.min_duration = min_duration
        self.done = 0
        self.note = ""
        self._start = time.monotonic()
        self._last_line = self._start
        self._logged = False
        self._rich: Any = None
        self._task: Any = None
        if enabled and getattr(self.stream, "isatty", lambda: False)():
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )
            from rich.progress import Progress as RichProgress

            self._rich = RichProgress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                      TextColumn(unit), TimeElapsedColumn(), TextColumn("ETA"),
                                      TimeRemainingColumn(), TextColumn("{task.fields[note]}"),
                                      console=Console(file=self.stream), transient=False)
            self._rich.start()
            self._task = self._rich.add_task(desc, total=total, note="")

    def eta(self) -> float | None:
        """Seconds left at the current pace, or None when unknown."""
        if not self.total or not self.done:
            return None
        elapsed = time.monotonic() - self._start
        return max(0.0, elapsed / self.done * (self.total - self.done))

    def line(self) -> str:
        """The log-line form: `desc: 12/40 files (30%), 8 s elapsed, ETA 19 s, note`."""
        elapsed = time.monotonic() - self._start
        parts = [f"{self.done}/{self.total}" if self.total else str(self.done)]
        if self.unit:
            parts[0] += f" {self.unit}"
        if self.total:
            parts[0] += f" ({100 * self.done / self.total:.0f}%)"
        parts.append(f"{format_duration(elapsed)} elapsed")
        eta = self.eta()
        if eta is not None and self.done < (self.total or 0):
            parts.append(f"ETA {format_duration(eta)}")
        if self.note:
            parts.append(self.note)
        return f"{self.desc}: {', '.join(parts)}"

    def advance(self, n: int = 1, note: str | None = None) -> None:
        """Record `n` more steps done (and optionally replace the note shown after the counts)."""
        self.done += n
        if note is not None:
            self.note = note
        if not self.enabled:
            return
        if self._rich is not None:
            self._rich.update(self._task, completed=self.done, note=self.note)
            return
        now = time.monotonic()
        if now - self._last_line >= self.interval and now - self._start >= self.min_duration:
            self._last_line = now
            self._logged = True
            print(f"socnav: {self.line()}", file=self.stream, flush=True)

    def message(self, text: str) -> None:
        """Print one line (above the bar on a terminal)."""
        if self._rich is not None:
            self._rich.console.print(text, highlight=False, markup=False)
        else:
            print(text, file=self.stream, flush=True)

    def set_total(self, total: int | None) -> None:
        """Change the expected number of steps (e.g. when early stopping shortens a run)."""
        self.total = total
        if self._rich is not None:
            self._rich.update(self._task, total=total)

    def close(self) -> None:
        """Finish: stop the bar, or write a final log line if any line was written before."""
        if self._rich is not None:
            self._rich.stop()
            self._rich = None
        elif self.enabled and self._logged:
            print(f"socnav: {self.line()}", file=self.stream, flush=True)
        self.enabled = False

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
