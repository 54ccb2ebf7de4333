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

from socnav_stream.errors import SocnavError


def add_bus_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("Zenoh")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on")
    g.add_argument("--mode", choices=("peer", "client"), default=None,
                   help="Zenoh mode (default: client when --connect is given, else peer)")
    g.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 config file (TLS, credentials, ...)")


def open_bus(args: argparse.Namespace) -> Any:
    from socnav_stream.bus import open_session

    mode = args.mode or ("client" if args.connect and not args.listen else "peer")
    return open_session(mode=mode, connect=args.connect, listen=args.listen, config_file=args.zenoh_config)


def wait_for_signal(stop: threading.Event | None = None) -> threading.Event:
    """Block until SIGINT/SIGTERM (or `stop` is set)."""
    stop = stop or threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(0.2):
        pass
    return stop


def add_rule_args(p: argparse.ArgumentParser) -> None:
    from socnav_stream.aggregator.assembly import Rules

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
            "rate_limit": "samples per second per robot; more are dropped with an error record",
            "lost_grace": "close with robot-lost this many s after the robot's liveliness token disappears "
                          "(unless it returns or samples resume)",
        }[f.name]
        g.add_argument("--" + f.name.replace("_", "-"), type=type(f.default), default=f.default,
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
        import json

        import zenoh

        try:
            plugins = json.loads(zenoh.Config.from_file(args.config).get_json("plugins")) or {}
        except Exception:
            plugins = {}
        if plugins:
            print(f"socnav router: ignoring plugins {', '.join(sorted(plugins))} of {args.config}: only zenohd "
                  "loads plugins (REST, storage manager)", file=sys.stderr)
    try:
        wait_for_signal()
    finally:
        session.close()
    return 0


def _aggregator(args: argparse.Namespace, session: Any) -> Any:
    from socnav_stream.aggregator.service import AggregatorService

    return AggregatorService(session, args.archive, key_exprs=args.keys or ["socnav/**"], rules=rules_from(args),
                             ident=args.id, queue_size=args.queue_size, on_full=args.on_full)


def cmd_aggregator(args: argparse.Namespace) -> int:
    session = open_bus(args)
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
    from socnav_stream.worker.service import WorkerService, parse_shard

    shard = parse_shard(args.shard)
    scorer = make_worker_scorer(args)
    session = open_bus(args)
    svc = WorkerService(session, scorer, key_exprs=tuple(args.keys or ["socnav/**"]), shard=shard,
                        archive=args.archive, ident=args.id, max_batch=args.max_batch)
    try:
        svc.start()
        print(f"worker {svc.ident} shard {shard[0]}/{shard[1]} scoring with {scorer.info.label()}", file=sys.stderr)
        wait_for_signal()
    finally:
        svc.stop()
        session.close()
    return 0


def cmd_up(args: argparse.Namespace) -> int:
    from socnav_stream.worker.service import WorkerService

    scorer = make_worker_scorer(args)
    session = open_bus(args)
    agg = _aggregator(args, session)
    worker = WorkerService(session, scorer, key_exprs=tuple(args.keys or ["socnav/**"]), archive=args.archive,
                           ident=f"{agg.ident}-worker")
    try:
        agg.start()
        worker.start()
        print(f"up: aggregator + worker, archive {args.archive}, model {scorer.info.label()}", file=sys.stderr)
        wait_for_signal()
    finally:
        agg.close_open().wait(30)  # close what is open while the worker still runs, so it is scored
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and (agg.queue.qsize() or worker.queue.qsize()):
            time.sleep(0.1)
        time.sleep(0.5)
        agg.stop()
        worker.stop()
        session.close()
    return 0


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


def cmd_replay(args: argparse.Namespace) -> int:
    from socnav_stream.producer import Producer, replay_trajectory
    from socnav_stream.spec.reading import read_trajectory

    paths: list[Path] = []
    for item in args.paths:
        p = Path(item)
        if p.is_dir():
            paths += sorted(q for q in p.rglob("*.json") if q.name != "trajectory_variants.json")
        elif p.is_file():
            paths.append(p)
        else:
            raise SocnavError(f"{p}: no such file or directory")
    session = open_bus(args)
    try:
        producer = Producer(session, args.fleet, args.robot)
        time.sleep(args.settle)
        frames = 0
        for i, path in enumerate(paths):
            traj = read_trajectory(path)
            frames += replay_trajectory(producer, traj, rate=args.rate, task_id=f"replay-{i}", context=args.context,
                                        t_offset=time.time() - traj.sequence[0].timestamp if args.now else 0.0)
        time.sleep(args.settle)
        producer.close()
        print(f"replayed {len(paths)} file(s), {frames} frames as {args.fleet}/{args.robot}", file=sys.stderr)
    finally:
        session.close()
    return 0


def cmd_simulate(args: argparse.Namespace) -> int:
    from socnav_stream.producer.simulate import make_fleet, run_fleet

    session = open_bus(args)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        fleet = make_fleet(session, args.robots, seed=args.seed, fleet=args.fleet)
        time.sleep(args.settle)
        ticks = run_fleet(fleet, args.duration, rate=args.rate, stop=stop)
        tasks = sum(r.tasks_done for r in fleet)
        time.sleep(args.settle)
        for r in fleet:
            r.producer.close()
        print(f"simulated {args.robots} robot(s) for {ticks / 10:.1f} s: {tasks} tasks finished", file=sys.stderr)
    finally:
        session.close()
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("router", help="an in-process Zenoh router (production: zenohd)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="default tcp/127.0.0.1:7447 unless --config sets it")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="other routers (mesh)")
    p.add_argument("--config", metavar="FILE", help="router config (JSON5): TLS, ACL, user/password")
    p.set_defaults(run=cmd_router)

    for name, fn, helptext in (("aggregator", cmd_aggregator, "assemble, archive and announce episodes"),
                               ("up", cmd_up, "aggregator + scoring worker in one process")):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("--archive", required=True, metavar="DIR")
        p.add_argument("--keys", action="append", metavar="KEYEXPR",
                       help="what to aggregate, e.g. 'socnav/fleetA/**' (repeatable; default socnav/**)")
        p.add_argument("--id", help="service id (default from the pid)")
        p.add_argument("--queue-size", type=int, default=20000, help="ingest queue capacity (20000)")
        p.add_argument("--on-full", choices=("drop", "block"), default="drop",
                       help="when the queue is full: drop with an error record (default) or block the sender")
        add_rule_args(p)
        add_bus_args(p)
        if name == "up":
            _add_scorer_args(p)
        p.set_defaults(run=fn)

    p = sub.add_parser("worker", help="score closed episodes with SN26 and publish the results")
    p.add_argument("--shard", default="0/1", help="K/N: take the episodes hashing to shard K of N (0/1)")
    p.add_argument("--archive", metavar="DIR", help="archive to catch up on at start (episodes of this shard "
                                                    "without a score for this model)")
    p.add_argument("--keys", action="append", metavar="KEYEXPR", help="default socnav/**")
    p.add_argument("--id", help="worker id (default from the pid)")
    p.add_argument("--max-batch", type=int, default=32)
    _add_scorer_args(p)
    add_bus_args(p)
    p.set_defaults(run=cmd_worker)

    p = sub.add_parser("replay", help="publish SocNav trajectory files as live robot streams")
    p.add_argument("paths", nargs="+", metavar="FILE_OR_DIR")
    p.add_argument("--fleet", required=True)
    p.add_argument("--robot", required=True)
    p.add_argument("--rate", type=_rate, default=1.0, help="1.0 = real time, 2 = twice as fast, max = no pauses")
    p.add_argument("--now", action="store_true", help="shift timestamps to the current wall clock")
    p.add_argument("--context", help="context text for the task (default: each file's context_description)")
    p.add_argument("--settle", type=float, default=1.0, help="seconds to wait for subscribers before and after")
    add_bus_args(p)
    p.set_defaults(run=cmd_replay)

    p = sub.add_parser("simulate", help="live simulated robots (social-force people, varied controllers)")
    p.add_argument("--robots", type=int, default=3)
    p.add_argument("--duration", type=float, default=60.0, help="simulated seconds (60)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fleet", default="sim")
    p.add_argument("--rate", type=_rate, default=1.0, help="1.0 = real time, max = as fast as possible")
    p.add_argument("--settle", type=float, default=1.0, help="seconds to wait for subscribers before and after")
    add_bus_args(p)
    p.set_defaults(run=cmd_simulate)


def _add_scorer_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", help="SN26 ONNX model (default: the bundled demo model)")
    p.add_argument("--context-table", help="context table (default: the demo table for the bundled model)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads (1)")
    p.add_argument("--llm-base-url", help=argparse.SUPPRESS)
    p.add_argument("--llm-model", help=argparse.SUPPRESS)
