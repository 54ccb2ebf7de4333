"""Benchmark: how long the scenario simulator takes for a full sixty-second episode (run as `python bench/sim.py`).

The scenario is the first seeded one with at least ten people, with a goal that cannot be reached
(angle_threshold 0), so the careful controller runs all 600 ticks (601 frames). Prints the median of
repeated runs after one warm-up run (time.perf_counter). This used to be the wall-clock assertion
`tests/test_sim.py::test_sixty_second_episode_is_fast` (< 1 s), which failed on a loaded 2-core machine:
a speed is a figure to report, not a test. `--limit S` turns it back into a check (exit status 1 if slower).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parent
for p in (BENCH, BENCH.parent):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

import numpy as np  # noqa: E402
from _common import machine, median_time  # noqa: E402

from socnav_stream.sim import Scenario, run_episode  # noqa: E402


def sixty_second_scenario() -> Scenario:
    """The benchmark scenario: >= 10 people, an unreachable goal, 60 s, careful controller."""
    sc = next(s for s in map(Scenario.from_seed, range(50)) if len(s.people) >= 10)
    never = dataclasses.replace(sc.goal, angle_threshold=0.0)  # cannot succeed: runs the full minute
    return dataclasses.replace(sc, goal=never, max_duration=60.0, controller="careful")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget", type=float, default=10.0, help="seconds of repeated runs (default 10)")
    ap.add_argument("--limit", type=float, default=None, help="fail (exit 1) if the median exceeds this many s")
    args = ap.parse_args(argv)
    sc = sixty_second_scenario()
    frames = len(run_episode(sc)["sequence"])
    median, reps = median_time(lambda: run_episode(sc), args.budget, 3, 200)
    for line in machine([("numpy", np.__version__)]):
        print(line)
    print(f"sixty-second episode: {frames} frames, {len(sc.people)} people, controller {sc.controller}: "
          f"median {median:.3f} s over {reps} runs ({median / max(frames - 1, 1) * 1e3:.2f} ms per tick)")
    if args.limit is not None and median > args.limit:
        print(f"slower than the {args.limit:g} s limit", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
