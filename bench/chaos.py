"""Benchmark: the chaos scenarios of tests/test_chaos.py at a larger scale (run as `python bench/chaos.py`).

Real processes on 127.0.0.1: a router, an aggregator and a worker (`socnav ... --connect`), scripted
robots (`producer.scripted`, 20 Hz, 40-sample episodes, `zenoh.ext` advanced publishers with the default
30 s cache) in this process on one client session. Scenario "aggregator kills": `--kills` SIGTERM / kill -9
of the aggregator (alternating, random moments 0.5-3 s apart), each restarted at once. Scenario "router
outages": `--outages` router kill -9 with outages cycling through 1, 3 and 7 s. Then the robots end their
episodes and everything is awaited; the table compares what was sent with the archive and the scores:
sent, archived, lost (reported), lost (silent, must be 0), episodes lost / split / merged (0), scored twice
(0), unscored, episodes closed early (a reason other than the robot's `end`), the aggregator's
`link_downs` (outages it saw on its own link) and `outside_episode` + `late` samples (router scenario: one
aggregator run), and time to score (end sent -> score received on the bus or recorded in the archive,
polled every 2 s; median and max; the max is the time to score after recovery). `--baseline` adds the
router scenario with `--outage-grace 0` (timeouts not suspended while the aggregator's link is down: the
behaviour before issue 9's fix), side by side.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

BENCH = Path(__file__).resolve().parent
for p in (BENCH, BENCH.parent):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from _common import free_port, table  # noqa: E402

from socnav_stream.bus import open_session  # noqa: E402
from socnav_stream.producer import Producer  # noqa: E402
from socnav_stream.producer.scripted import Runner, ScriptedRobot, check_archive  # noqa: E402
from socnav_stream.testing import wait_until  # noqa: E402
from socnav_stream.wire import keys  # noqa: E402

CLI = [sys.executable, "-m", "socnav_stream.cli"]


def spawn(*args: str, log: Path) -> subprocess.Popen[bytes]:
    """`socnav ARGS...` in its own process group, its output appended to `log` (a pipe nobody reads would
    block the process once its log fills the pipe buffer)."""
    with open(log, "ab") as out:
        return subprocess.Popen([*CLI, *args], stdout=out, stderr=subprocess.STDOUT, start_new_session=True)


def kill(proc: subprocess.Popen[bytes], sig: int = signal.SIGTERM) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, sig)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)


def listening(port: int) -> bool:
    import socket

    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


class Cluster:
    """Router, aggregator and worker processes, and a watching session collecting scores."""

    def __init__(self, root: Path, agg_args: list[str]) -> None:
        self.port = free_port()
        self.ep = f"tcp/127.0.0.1:{self.port}"
        self.root = root
        self.archive = root / "archive"
        self.agg_args = agg_args
        self.router = self.start_router()
        self.watch = open_session(mode="client", connect=[self.ep])
        self.scores: list[dict[str, Any]] = []
        self.score_at: dict[tuple[str, str, str], float] = {}
        self.reasons: dict[tuple[str, str, str], str] = {}  # close reason of every announced episode
        self.counters: dict[str, int] = {}  # the aggregator's last status counters
        self.watch.declare_subscriber(keys.ALL_SCORES, self._on_score)
        self.watch.declare_subscriber(keys.ALL_CLOSED, self._on_closed)
        self.watch.declare_subscriber(keys.status("aggregator", "agg-bench"), self._on_status)
        self.worker = spawn("worker", "--connect", self.ep, "--id", "w-bench", log=root / "worker.log")
        self.aggregator = self.start_aggregator()
        wait_until(lambda: self.alive("worker", "w-bench"), 60, message="the worker")

    def recorded(self) -> list[dict[str, Any]]:
        """The score records in the archive (`.scores/`): what the aggregator recorded, including scores
        published while this watching session was cut off by an outage (it has no cache to recover them)."""
        out = []
        for path in self.archive.glob("**/.scores/*/*.json"):
            try:
                out.append(json.loads(path.read_bytes()))
            except (OSError, ValueError):
                continue
        return out

    def scored(self) -> set[tuple[str, str, str]]:
        """Episodes with a score seen on the bus or recorded in the archive."""
        for s in self.recorded():
            self.score_at.setdefault((s["fleet"], s["robot"], s["episode"]), time.monotonic())
        return set(self.score_at)

    def _on_score(self, sample: Any) -> None:
        s = json.loads(sample.payload.to_bytes())
        self.scores.append(s)
        self.score_at.setdefault((s["fleet"], s["robot"], s["episode"]), time.monotonic())

    def _on_closed(self, sample: Any) -> None:
        c = json.loads(sample.payload.to_bytes())
        self.reasons[(c["fleet"], c["robot"], c["episode"])] = c["reason"]

    def _on_status(self, sample: Any) -> None:
        self.counters = dict(json.loads(sample.payload.to_bytes()).get("counters") or {})

    def alive(self, role: str, ident: str) -> bool:
        return any(r.ok is not None for r in self.watch.liveliness().get(keys.alive(role, ident), timeout=1.0))

    def start_router(self) -> subprocess.Popen[bytes]:
        proc = spawn("router", "--listen", self.ep, log=self.root / "router.log")
        wait_until(lambda: listening(self.port), 30, message="the router")
        return proc

    def start_aggregator(self) -> subprocess.Popen[bytes]:
        proc = spawn("aggregator", "--archive", str(self.archive), "--connect", self.ep, "--id", "agg-bench",
                     "--flush-interval", "0.5", *self.agg_args, log=self.root / "aggregator.log")
        wait_until(lambda: self.alive("aggregator", "agg-bench"), 60, message="the aggregator")
        return proc

    def close(self) -> None:
        kill(self.aggregator)
        kill(self.worker)
        self.watch.close()
        kill(self.router)


def run(scenario: str, args: argparse.Namespace, agg_args: list[str]) -> tuple[Any, list[float], float, dict[str, Any]]:
    rng = random.Random(args.seed)
    if args.keep:
        os.makedirs(args.keep, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="socnav-chaos-", dir=args.keep) as tmp:
        c = Cluster(Path(tmp), agg_args)
        session = open_session(mode="client", connect=[c.ep])
        try:
            fleet = f"chaos-{scenario.split()[0]}"
            robots = [ScriptedRobot(Producer(session, fleet, f"r{i:03d}"), ticks=40) for i in range(args.robots)]
            runner = Runner(robots, rate=20.0).start()
            t0 = time.monotonic()
            try:
                time.sleep(2.0)
                if scenario == "aggregator kills":
                    for k in range(args.kills):
                        time.sleep(rng.uniform(0.5, 3.0))
                        kill(c.aggregator, signal.SIGKILL if k % 2 else signal.SIGTERM)
                        c.aggregator = c.start_aggregator()
                else:
                    for k in range(args.outages):
                        time.sleep(rng.uniform(1.0, 3.0))
                        kill(c.router, signal.SIGKILL)
                        time.sleep((1, 3, 7)[k % 3])
                        c.router = c.start_router()
                        wait_until(lambda: c.alive("aggregator", "agg-bench"), 60, message="aggregator reconnected")
                time.sleep(2.0)
            finally:
                runner.stop()
            want = {(fleet, e.robot, e.episode) for r in robots for e in r.episodes if e.ended}
            try:
                wait_until(lambda: want <= c.scored(), args.settle, interval=2.0)
            except AssertionError:
                print(f"{scenario}: {len(want - c.scored())} episode(s) not scored within {args.settle:g} s")
            elapsed = time.monotonic() - t0
            ended = {(fleet, e.robot, e.episode): e.ended_at for r in robots for e in r.episodes if e.ended}
            delays = [c.score_at[k] - t for k, t in ended.items() if k in c.score_at]
            wait_until(lambda: c.counters.get("samples", 0) > 0, 10, message="an aggregator status")
            early = Counter(r for k, r in c.reasons.items() if k[0] == fleet and r != "goal reached")
            wanted = ("queue_dropped", "order_held", "order_gaps_given_up", "order_gaps_gone", "order_resumed",
                      "order_overflows", "order_stale", "gap_fetches", "gap_fetched", "lost", "episodes_resumed")
            print(f"  {scenario}: last aggregator run's counters: "
                  + ", ".join(f"{n}={c.counters.get(n, 0)}" for n in wanted))
            extra = {"early": sum(early.values()), "reasons": dict(early),
                     **{n: c.counters.get(n, 0) for n in ("link_downs", "outside_episode", "late")}}
        finally:
            session.close()
            c.close()  # the aggregator finishes its closes (final MCAP files) before the archive is checked
        rep = check_archive(c.archive, fleet, robots, c.scores + c.recorded())
        if rep.problems:  # the temporary directory goes away: show what the aggregator complained about
            bad = [ln for ln in (Path(tmp) / "aggregator.log").read_text(errors="replace").splitlines()
                   if "ERROR" in ln or "Traceback" in ln]
            for ln in bad[:5]:
                print(f"  {scenario} aggregator log: {ln}")
        if args.keep:  # keep the logs and the archive for a closer look
            kept = Path(args.keep) / f"kept-{scenario.split()[-1]}-{int(time.time())}"
            os.rename(tmp, kept)
            os.makedirs(tmp)
            print(f"  {scenario}: logs and archive kept in {kept}")
    return rep, delays, elapsed, extra


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=50)
    parser.add_argument("--kills", type=int, default=20)
    parser.add_argument("--outages", type=int, default=5)
    parser.add_argument("--seed", type=int, default=9)
    parser.add_argument("--settle", type=float, default=180.0, help="longest wait for the last scores (s)")
    parser.add_argument("--only", choices=("kills", "outages"), help="run one scenario")
    parser.add_argument("--aggregator-arg", action="append", default=[], metavar="ARG",
                        help="extra aggregator option (repeatable), e.g. --aggregator-arg=--lost-grace=30")
    parser.add_argument("--keep", metavar="DIR", help="keep each run's logs and archive under DIR")
    parser.add_argument("--baseline", action="store_true",
                        help="also run the router scenario with --outage-grace 0 (no suspension), side by side")
    args = parser.parse_args()
    runs = [(s, args.aggregator_arg) for s in ("aggregator kills", "router outages")
            if args.only is None or s.endswith(args.only)]
    if args.baseline and any(s == "router outages" for s, _ in runs):
        runs.append(("router outages", [*args.aggregator_arg, "--outage-grace=0"]))
    rows = []
    for scenario, agg_args in runs:
        rep, delays, elapsed, extra = run(scenario, args, agg_args)
        n = args.kills if scenario == "aggregator kills" else args.outages
        router = scenario == "router outages"
        label = f"{scenario} ({n})" + (" --outage-grace 0" if agg_args is not args.aggregator_arg else "")
        rows.append((label, rep.sent, rep.archived, rep.lost_reported, rep.lost_silent,
                     rep.episodes_sent, rep.episodes_lost, rep.split, rep.merged, rep.scored_twice, rep.unscored,
                     extra["early"], *(extra[k] if router else "-" for k in ("link_downs", "outside_episode", "late")),
                     f"{statistics.median(delays):.1f}" if delays else "-", f"{max(delays):.1f}" if delays else "-",
                     f"{elapsed:.0f}"))
        if extra["early"]:
            print(f"  {label}: closed early: {extra['reasons']}")
        silent = [p for p in rep.problems if "reported lost" in p]  # per robot: what went silently first
        for line in (silent + [p for p in rep.problems if p not in silent])[:20]:
            print(f"  {label}: {line}")
        if len(rep.problems) > 20:
            print(f"  {label}: ... {len(rep.problems) - 20} more")
    print(f"{args.robots} robots at 20 Hz (robot + humans), 40-sample episodes, aggregator options "
          f"{args.aggregator_arg or 'default'}")
    print(table(("scenario", "sent", "archived", "lost (reported)", "lost (silent)", "episodes", "episodes lost",
                 "split", "merged", "scored twice", "unscored", "closed early", "link downs", "outside episode",
                 "late", "time to score median (s)", "max (s)", "wall (s)"), rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
