"""Helpers shared by bench/scoring.py, bench/ingest.py and bench/latency.py (timing, machine facts, ports, RSS)."""

from __future__ import annotations

import datetime
import os
import platform
import socket
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path


def median_time(fn: Callable[[], object], budget_s: float, min_reps: int, max_reps: int) -> tuple[float, int]:
    """Median seconds of `fn` over repeats sized to ~budget_s, after one untimed warm-up run."""
    t0 = time.perf_counter()
    fn()
    warm = time.perf_counter() - t0
    reps = int(min(max(budget_s / max(warm, 1e-9), min_reps), max_reps))
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), reps


def interleaved(fns: dict[str, Callable[[], object]], budget_s: float, min_rounds: int,
                max_rounds: int) -> dict[str, tuple[float, int]]:
    """Median seconds of each function, timed in interleaved rounds (A, B, C, A, B, C, ...) after one warm-up
    round, so background load on a shared machine hits every pipeline alike. Rounds sized to ~budget_s."""
    t0 = time.perf_counter()
    for fn in fns.values():
        fn()
    warm = time.perf_counter() - t0
    rounds = int(min(max(budget_s / max(warm, 1e-9), min_rounds), max_rounds))
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    return {name: (statistics.median(ts), rounds) for name, ts in times.items()}


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def code_version() -> str:
    """The git commit of the code under test, and whether socnav_stream/ has uncommitted changes."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--", "socnav_stream"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout)"
    return head + (" with uncommitted changes under socnav_stream/" if dirty else "")


def machine(versions: Sequence[tuple[str, str]]) -> list[str]:
    """Date, machine, code version and the given (package, version) pairs, one fact per line."""
    return [
        f"date: {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}",
        f"machine: nproc={os.cpu_count()}, CPU: {cpu_model()}, {platform.system()} {platform.machine()}, "
        f"load average {' / '.join(f'{v:.2f}' for v in os.getloadavg())}",
        "python " + platform.python_version() + ", " + ", ".join(f"{name} {v}" for name, v in versions),
        f"code: git {code_version()}",
    ]


class _Count:
    def __init__(self) -> None:
        self.counts: dict[str, int] = {}

    def filter(self, record: object) -> bool:
        name = getattr(record, "levelname", "?")
        self.counts[name] = self.counts.get(name, 0) + 1
        return True


def service_logging() -> dict[str, int]:
    """Log like the `socnav` CLI (INFO, its format), but to /dev/null instead of the terminal, and count the
    records by level (the returned dict fills in as records arrive)."""
    import logging

    counter = _Count()
    handler = logging.StreamHandler(open(os.devnull, "w"))
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    handler.addFilter(counter)
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(logging.INFO)
    return counter.counts


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_bytes() -> int:
    """Resident set size of this process (VmRSS from /proc/self/status; psutil is not required)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def percentile(values: Sequence[float], q: float) -> float:
    """Linear-interpolated percentile (q in 0..100) of a non-empty sequence."""
    xs = sorted(values)
    if len(xs) == 1:
        return xs[0]
    pos = (len(xs) - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


def table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A Markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)
