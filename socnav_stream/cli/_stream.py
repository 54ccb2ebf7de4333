"""Streaming commands: router, aggregator, worker, up, replay, simulate."""

from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from socnav_stream._argtypes import (
    archive_dir,
    catalogue_url,
    identifier,
    non_negative_float,
    non_negative_int,
    positive_int,
)
from socnav_stream.bus.cli import add_bus_args, open_bus, wait_for_signal
from socnav_stream.bus.probe import open_bus_retrying
from socnav_stream.errors import NothingReceivedError, SocnavError, UsageError


def add_rule_args(p: argparse.ArgumentParser) -> None:
    from socnav_stream.aggregator.assembly import RULE_HELP, Rules

    g = p.add_argument_group("episode rules")
    for f in dataclasses.fields(Rules):
        doc = {
            "idle_timeout": "close an episode after this many s without a robot sample",
            "max_duration": "close (and continue in a new episode) after this many s of producer time",
            "staleness": "use a humans/objects sample for a frame only if at most this many s older",
            "reorder_window": "samples up to this many s older than the newest robot sample are put in place; "
                              "older ones are archived raw and counted as late",
            "flush_interval": "flush the open MCAP at least every this many s (0: every sample)",
            "pre_episode": "humans/objects received up to this many s before an episode opens are used",
            "inline_limit": "announcements carry the trajectory inline up to this many bytes",
            "max_message_bytes": "reject larger samples",
            "rate_limit": "robot/humans/objects samples per second per robot; more are dropped with an error record",
            "control_rate_limit": "task/episode/env messages per second per robot (own limiter)",
            "rate_burst": "both limits are sustained: up to this many s worth may arrive at once (a recovered "
                          "backlog)",
            "lost_grace": "close with robot-lost this many s after the robot's liveliness token disappears "
                          "(unless it returns or samples resume)",
        }.get(f.name) or RULE_HELP[f.name]
        kind = (positive_int if f.name in ("max_message_bytes", "clock_jump_confirm", "max_episode_memory")
                else non_negative_int) if isinstance(f.default, int) else non_negative_float
        g.add_argument("--" + f.name.replace("_", "-"), type=kind, default=f.default,
                       help=f"{doc} ({f.default})")


def rules_from(args: argparse.Namespace) -> Any:
    from socnav_stream.aggregator.assembly import Rules

    return Rules(**{f.name: getattr(args, f.name) for f in dataclasses.fields(Rules)})


def make_worker_scorer(args: argparse.Namespace) -> Any:
    from socnav_stream.cli._model import make_scorer

    return make_scorer(args)


# ---------------------------------------------------------------- commands

def cmd_router(args: argparse.Namespace) -> int:
    from socnav_stream.bus import open_session

    listen = args.listen or ([] if args.config else ["tcp/127.0.0.1:7447"])
    session = open_session(mode="router", listen=listen, connect=args.connect, config_file=args.config)
    print(f"socnav router {session.zid()} listening on {', '.join(listen) or 'the configured endpoints'} "
          "(Ctrl-C to stop)", file=sys.stderr)
    if args.config:
        # TLS, user/password and access_control apply here; plugins need zenohd (deploy/README.md)
        from socnav_stream.bus import config_plugins

        plugins = config_plugins(args.config)
        if plugins:
            print(f"socnav router: ignoring plugins {', '.join(plugins)} of {args.config}: only zenohd "
                  "loads plugins (REST, storage manager)", file=sys.stderr)
    try:
        wait_for_signal()
    finally:
        session.close()
    return 0


def _aggregator(args: argparse.Namespace, session: Any) -> Any:
    from socnav_stream.aggregator.service import AggregatorService
    from socnav_stream.catalogue.sink import catalogue_target

    return AggregatorService(session, args.archive, key_exprs=args.keys or ["socnav/**"], rules=rules_from(args),
                             ident=args.id, queue_size=args.queue_size, on_full=args.on_full,
                             close_on_exit=getattr(args, "close_on_exit", False),
                             catalogue=catalogue_target(getattr(args, "catalogue", None), args.archive))


def cmd_aggregator(args: argparse.Namespace) -> int:
    session = open_bus_retrying(args)  # a service started before its router waits for it
    svc = _aggregator(args, session)
    try:
        svc.start()
        print(f"aggregator {svc.ident} archiving {','.join(svc.key_exprs)} into {args.archive}", file=sys.stderr)
        wait_for_signal()
    finally:
        svc.stop()
        session.close()
    return 0


def cmd_worker(args: argparse.Namespace) -> int:
    from socnav_stream.catalogue.sink import catalogue_target
    from socnav_stream.pipeline import exit_with_parent
    from socnav_stream.worker.service import WorkerService, parse_shard

    shard = parse_shard(args.shard) if args.shard else None
    scorer = make_worker_scorer(args)
    session = open_bus_retrying(args)  # a service started before its router waits for it
    svc = WorkerService(session, scorer, key_exprs=tuple(args.keys or ["socnav/**"]), shard=shard,
                        archive=args.archive, ident=args.id, max_batch=args.max_batch,
                        rescan_interval=args.rescan_interval,
                        catalogue=catalogue_target(args.catalogue, args.archive), model_dir=args.model_dir,
                        context_table=scorer.context_table if args.context_table else None)
    stop = threading.Event()
    if args.exit_with_parent:
        exit_with_parent(args.exit_with_parent, stop)
    try:
        svc.start()
        split = (f"shard {shard[0]}/{shard[1]}" if svc.shard else
                 "sharing announced episodes with the other live workers (rendezvous hashing)")
        print(f"worker {svc.ident} {split}, scoring with {scorer.info.label()}", file=sys.stderr)
        wait_for_signal(stop)
    finally:
        svc.stop()
        session.close()
    return 0


def cmd_up(args: argparse.Namespace) -> int:
    from socnav_stream.bus import open_session
    from socnav_stream.bus.probe import open_with_retry
    from socnav_stream.pipeline import LocalPipeline

    scorer = make_worker_scorer(args)  # a bad model fails here, in one line, before anything starts

    def opener(**kw: Any) -> Any:  # a service started before its router waits for it
        return open_with_retry(lambda: open_session(**kw), ", ".join(args.connect)) if args.connect else \
            open_session(**kw)

    pipe = LocalPipeline(args.archive, scorer=scorer, model=args.model, context_table=args.context_table,
                         threads=args.threads, key_exprs=args.keys or ["socnav/**"], rules=rules_from(args),
                         aggregator_id=args.id, worker_id=f"{args.id}-worker" if args.id else None,
                         worker=args.worker, mode=args.mode, connect=args.connect, listen=args.listen,
                         config_file=args.zenoh_config, queue_size=args.queue_size, on_full=args.on_full,
                         opener=opener, catalogue=args.catalogue, model_dir=args.model_dir)
    try:
        pipe.start()
        print(f"up: aggregator {pipe.aggregator.ident} + {pipe.describe()}, archive {args.archive}, model "
              f"{scorer.info.label()}", file=sys.stderr)
        wait_for_signal()
    finally:
        if pipe.aggregator.running:
            # with --close-on-exit: close what is open while the worker still runs, so it is scored; else
            # open episodes stay resumable and only what is already closed is waited for
            pipe.drain(close="shutdown" if args.close_on_exit else None, timeout=30)
        pipe.stop()
    return 0


def _shard(text: str) -> str:
    """A K/N shard (checked by `worker.service.parse_shard`); the text is kept for the command."""
    from socnav_stream.worker.service import parse_shard

    try:
        parse_shard(text)
    except (SocnavError, ValueError) as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _rate(text: str) -> float | None:
    if text == "max":
        return None
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError("rate must be a number (1.0 = real time) or 'max'") from None
    if v <= 0:
        raise argparse.ArgumentTypeError("rate must be > 0")
    return v


class _Reach:
    """Counts the frames each robot published while an aggregator listened (matching status + token)."""

    def __init__(self, session: Any, fleet: str, robots: list[str], settle: float) -> None:
        from socnav_stream.bus.probe import Listeners, aggregators_alive
        from socnav_stream.wire import keys

        self.fleet = fleet
        self.session = session
        self.probes = [Listeners(session, keys.stream(fleet, r, "robot")) for r in robots]
        self.sent = 0
        self.reached = 0
        if self.probes:
            self.probes[0].wait(settle)
        self.aggregators = aggregators_alive(session, timeout=min(1.0, max(settle, 0.2)))
        if not any(p.matched for p in self.probes):
            if not self.aggregators:
                _warn(f"nothing subscribes to fleet {fleet!r} and no aggregator is alive on this Zenoh network "
                      "(no router? check --connect): nothing will be archived")
            else:
                _warn(f"aggregator(s) {', '.join(self.aggregators[:5])} alive, but none subscribes to fleet "
                      f"{fleet!r} (check the aggregator's --keys, e.g. 'socnav/{fleet}/**', or --fleet)")

    def count(self, frames: int = 1) -> None:
        """Record `frames` published frames of every robot."""
        for p in self.probes:
            self.sent += frames
            if p.matched:
                self.reached += frames

    def report(self, what: str) -> str:
        # an ACL may hide the tokens from a robot's credentials: matching subscribers are what counts
        where = (f"aggregator(s) {', '.join(self.aggregators[:5])}" if self.aggregators
                 else "no aggregator token visible")
        return f"{what}; {self.reached} of {self.sent} frames reached a subscriber of fleet {self.fleet} ({where})"

    def check(self) -> None:
        """Raise when a whole run reached no aggregator."""
        for p in self.probes:
            p.close()
        if self.sent and not self.reached:
            raise NothingReceivedError(
                f"none of the {self.sent} frames reached an aggregator of fleet {self.fleet}: start `socnav "
                "router` and `socnav aggregator --connect ...`, and give the same --connect here "
                f"(aggregator --keys must cover socnav/{self.fleet}/**)")


def _warn(msg: str) -> None:
    print(f"socnav: warning: {msg}", file=sys.stderr, flush=True)


def cmd_replay(args: argparse.Namespace) -> int:
    from socnav_stream._progress import Progress
    from socnav_stream.cli._archive import read_input
    from socnav_stream.producer import Producer, replay_trajectory

    paths: list[Path] = []
    for item in args.paths:
        p = Path(item)
        if p.is_dir():
            found = sorted(q for q in p.rglob("*.json") if q.name != "trajectory_variants.json"
                           and not any(part.startswith(".") for part in q.relative_to(p).parts))  # sidecars
            if not found:
                raise UsageError(f"{p}: no trajectory *.json files in this directory")
            paths += found
        elif p.is_file():
            paths.append(p)
        else:
            raise UsageError(f"{p}: no such file or directory")
    trajectories = []
    for path in paths:  # every input is checked before anything is published
        try:
            trajectories.append(read_input(path))
        except SocnavError as exc:
            raise UsageError(f"{exc} (nothing was replayed)") from None
    session = open_bus(args)
    try:
        producer = Producer(session, args.fleet, args.robot)
        reach = _Reach(session, args.fleet, [args.robot], args.settle)
        frames = 0
        with Progress("replay", total=len(paths), unit="files") as bar:
            for i, traj in enumerate(trajectories):
                n = replay_trajectory(producer, traj, rate=args.rate, task_id=f"replay-{i}", context=args.context,
                                      t_offset=time.time() - traj.sequence[0].timestamp if args.now else 0.0)
                frames += n
                reach.count(n)
                bar.advance()
        time.sleep(args.settle)
        producer.close()
        print(reach.report(f"replayed {len(paths)} file(s), {frames} frames as {args.fleet}/{args.robot}"),
              file=sys.stderr)
        reach.check()
    finally:
        session.close()
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from socnav_stream._progress import Progress
    from socnav_stream.producer.simulate import make_fleet, run_fleet

    session = open_bus(args)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        fleet = make_fleet(session, args.robots, seed=args.seed, fleet=args.fleet)
        reach = _Reach(session, args.fleet, [r.producer.robot_id for r in fleet], args.settle)
        total = round(args.duration / fleet[0].sim.dt) if fleet else 0
        with Progress("simulate", total=total, unit="ticks", interval=10.0) as bar:
            def on_tick(_k: int) -> None:
                reach.count()
                bar.advance()

            ticks = run_fleet(fleet, args.duration, rate=args.rate, stop=stop, on_tick=on_tick)
        tasks = sum(r.tasks_done for r in fleet)
        time.sleep(args.settle)
        for r in fleet:
            r.producer.close()
        print(reach.report(f"simulated {args.robots} robot(s) of fleet {args.fleet} for {ticks / 10:.1f} s: "
                           f"{tasks} tasks finished"), file=sys.stderr)
        if not stop.is_set():
            reach.check()
    finally:
        session.close()
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("router", help="an in-process Zenoh router (production: zenohd)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (repeatable; default tcp/127.0.0.1:7447 unless --config sets it)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="other routers (mesh)")
    p.add_argument("--config", metavar="FILE", help="router config (JSON5): TLS, ACL, user/password")
    p.set_defaults(run=cmd_router)

    for name, fn, helptext in (("aggregator", cmd_aggregator, "assemble, archive and announce episodes"),
                               ("up", cmd_up, "aggregator + scoring worker on one machine, no router needed")):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("--archive", required=True, metavar="DIR", type=archive_dir,
                       help="archive root (created if missing; must be writable)")
        p.add_argument("--keys", action="append", metavar="KEYEXPR",
                       help="what to aggregate, e.g. 'socnav/fleetA/**' (repeatable; default socnav/**: every fleet)")
        p.add_argument("--id", help="service id (default from the pid)")
        p.add_argument("--queue-size", type=positive_int, default=20000, help="ingest queue capacity (20000)")
        p.add_argument("--on-full", choices=("drop", "block"), default="drop",
                       help="when the queue is full: drop with an error record (default) or block the sender")
        p.add_argument("--close-on-exit", action="store_true",
                       help="close open episodes (reason shutdown) on stop; by default they stay open in the "
                            "archive and the next start resumes them")
        add_catalogue_arg(p)
        p.defer(add_rule_args)  # type: ignore[attr-defined]  # cli.Parser: imports the aggregator only when used
        add_bus_args(p)
        if name == "up":
            _add_scorer_args(p)
            add_model_dir_arg(p)
            p.add_argument("--worker", choices=("auto", "process", "thread"), default="auto",
                           help="where the scoring worker runs: its own process connected over a private Unix "
                                "socket (auto: unless --zenoh-config gives this process's identity), or a "
                                "thread of this process")
        p.set_defaults(run=fn)

    p = sub.add_parser("worker", help="score closed episodes with SN26 and publish the results")
    p.add_argument("--shard", default=None, metavar="K/N", type=_shard,
                   help="static shard: take only the episodes hashing to shard K of N, with no failover (default: "
                        "share the work with the other live workers by rendezvous hashing over their liveliness "
                        "tokens; a dead worker's episodes move to the others within seconds)")
    p.add_argument("--archive", metavar="DIR", type=archive_dir,
                   help="this worker's archive: trajectories are read from it, score records written to it, and "
                        "its unscored episodes caught up on (at start and every --rescan-interval s)")
    p.add_argument("--rescan-interval", type=non_negative_float, default=15.0,
                   help="seconds between archive scans for missed episodes (15; 0: only at start)")
    p.add_argument("--exit-with-parent", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--keys", action="append", metavar="KEYEXPR",
                   help="announcements to score (repeatable; default socnav/**: every fleet)")
    p.add_argument("--id", help="worker id (default from the pid)")
    p.add_argument("--max-batch", type=positive_int, default=32,
                   help="most episodes scored in one onnxruntime run (32)")
    add_catalogue_arg(p, worker=True)
    add_model_dir_arg(p)
    _add_scorer_args(p)
    add_bus_args(p)
    p.set_defaults(run=cmd_worker)

    p = sub.add_parser("replay", help="publish SocNav trajectory files as live robot streams")
    p.add_argument("paths", nargs="+", metavar="FILE_OR_DIR",
                   help="trajectory files, or directories searched for *.json")
    p.add_argument("--fleet", required=True, type=identifier("fleet"),
                   help="fleet id to publish as (the aggregator's --keys must cover socnav/FLEET/**)")
    p.add_argument("--robot", required=True, type=identifier("robot"), help="robot id to publish as")
    p.add_argument("--rate", type=_rate, default=1.0, help="1.0 = real time, 2 = twice as fast, max = no pauses")
    p.add_argument("--now", action="store_true", help="shift timestamps to the current wall clock")
    p.add_argument("--context", help="context text for the task (default: each file's context_description)")
    p.add_argument("--settle", type=non_negative_float, default=1.0,
                   help="seconds to wait for subscribers before and after (1)")
    add_bus_args(p)
    p.set_defaults(run=cmd_replay)

    p = sub.add_parser("simulate", help="live simulated robots (social-force people, varied controllers)")
    p.add_argument("--robots", type=positive_int, default=3, help="simulated robots (robot000, robot001, ...)")
    p.add_argument("--duration", type=non_negative_float, default=60.0, help="simulated seconds (60)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="scenario seed (same seed, same episodes)")
    p.add_argument("--fleet", default="sim", type=identifier("fleet"),
                   help="fleet id (sim); the aggregator's --keys must cover socnav/FLEET/**")
    p.add_argument("--rate", type=_rate, default=1.0, help="1.0 = real time, max = as fast as possible")
    p.add_argument("--settle", type=non_negative_float, default=1.0,
                   help="seconds to wait for subscribers before and after (1)")
    add_bus_args(p)
    p.set_defaults(run=cmd_simulate)


def add_catalogue_arg(p: argparse.ArgumentParser, worker: bool = False) -> None:
    """`--catalogue URL` (default: the SQLite catalogue in the archive root)."""
    what = ("its score records go into it too and catch-up asks it for unscored episodes" if worker else
            "closed episodes, announcements and scores are indexed in it")
    p.add_argument("--catalogue", type=catalogue_url, metavar="URL",
                   help=f"episode catalogue: postgresql://USER@HOST/DB, sqlite:///FILE or 'none' (default: "
                        f"catalogue.sqlite in the archive root); {what}; a catalogue failure is logged and "
                        "counted, never stops the service")


def add_model_dir_arg(p: argparse.ArgumentParser) -> None:
    """`--model-dir DIR`: hot swap of the worker's model."""
    p.add_argument("--model-dir", metavar="DIR",
                   help="watch this directory for new or changed SN26 .onnx models (polled every second) and "
                        "switch to a new model id without a restart, then score its backlog beside the old "
                        "scores; a broken file is reported and the current model keeps scoring")


def _add_scorer_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", help="SN26 ONNX model (default: the bundled demo model)")
    p.add_argument("--context-table", help="context table (default: the one the model records; the demo table "
                                           "for the bundled model)")
    p.add_argument("--threads", type=positive_int, default=1, help="onnxruntime threads (1)")
    p.add_argument("--llm-base-url", help=argparse.SUPPRESS)
    p.add_argument("--llm-model", help=argparse.SUPPRESS)
