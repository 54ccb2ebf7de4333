"""`socnav demo`: the whole pipeline in one process on a process-local Zenoh session (no router, no data).

Simulated robots publish samples; the aggregator archives episodes into ./socnav-data; the worker scores
them with the bundled model; every scored episode is printed as a table row. Ctrl-C stops the robots,
closes their open episodes and waits for their scores, so nothing closed is lost.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from socnav_stream.cli._stream import _rate

COLUMNS = ("robot", "episode", "duration", "close reason", "SN26", "collisions", "min dist")


def _row(res: dict[str, Any]) -> str:
    m = res.get("metrics") or {}
    dur = m.get("duration")
    coll = int((m.get("human_collision") or 0) + (m.get("object_collision") or 0) + (m.get("wall_collision") or 0))
    score = f"{res['score']:.3f}" if res.get("score") is not None else "error"
    mind = m.get("min_dist_human")
    return (f"{res['robot']:<10} {res['episode']:<30} {dur if dur is not None else 0:>7.1f}s "
            f"{res.get('reason', '')[:18]:<18} {score:>6} {coll:>10} "
            f"{(f'{mind:.2f} m' if mind is not None else '-'):>9}")


def cmd_demo(args: argparse.Namespace) -> int:
    from socnav_stream.aggregator.service import AggregatorService
    from socnav_stream.bus import open_session
    from socnav_stream.context.table import demo_table
    from socnav_stream.producer.simulate import make_fleet, run_fleet
    from socnav_stream.sn26 import Scorer
    from socnav_stream.wire import keys
    from socnav_stream.worker.service import WorkerService

    logging.getLogger("socnav").setLevel(logging.WARNING)  # the table is the output; keep the log quiet
    archive = Path(args.archive)
    scorer = Scorer(args.model, context_table=demo_table())
    session = open_session()  # no endpoints: process-local, nothing leaves this process
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    results: list[dict[str, Any]] = []
    lock = threading.Lock()
    printed = threading.Event()

    def on_score(sample: Any) -> None:
        res = json.loads(sample.payload.to_bytes())
        with lock:
            results.append(res)
            print(_row(res), flush=True)
        printed.set()

    sub = session.declare_subscriber(keys.ALL_SCORES, on_score)
    agg = AggregatorService(session, archive, ident="demo-aggregator").start()
    worker = WorkerService(session, scorer, ident="demo-worker").start()
    info = scorer.info
    print(f"socnav demo: {args.robots} simulated robots for {args.duration:g} s, archive {archive.resolve()}")
    print(f"model {info.model_id} ({info.flavour}) trained on {info.training_data}"
          + ("" if info.human_aligned else ": NOT a human-aligned metric"))
    print()
    print(f"{COLUMNS[0]:<10} {COLUMNS[1]:<30} {COLUMNS[2]:>8} {COLUMNS[3]:<18} {COLUMNS[4]:>6} {COLUMNS[5]:>10} "
          f"{COLUMNS[6]:>9}")
    fleet = make_fleet(session, args.robots, seed=args.seed, fleet="demo")
    try:
        run_fleet(fleet, args.duration, rate=args.rate, stop=stop)
    finally:
        for r in fleet:
            r.producer.close()
        agg.close_open("demo stopped").wait(30)  # whatever is still open; the worker scores it
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # until every closed episode is scored and its score recorded
            closed = agg.core.counters["episodes_closed"]
            if closed and len(results) >= closed and agg.core.counters["scores_recorded"] >= closed:
                break
            time.sleep(0.1)
        agg.stop()
        worker.stop()
        sub.undeclare()
        session.close()
    with lock:
        n = len(results)
        scored = [r for r in results if r.get("score") is not None]
    print()
    print(f"{n} episodes archived and scored ({len(scored)} with a score) in {archive.resolve()}")
    mcaps = sorted(archive.rglob("*.mcap"))
    if mcaps:
        print(f"  e.g. {mcaps[-1]}  (+ the SocNav trajectory .json and .score.<model>.json beside it)")
    print("Open an .mcap in Foxglove (https://app.foxglove.dev or the desktop app): File > Open local file;")
    print("each stream is a topic (/robot, /humans, /objects, /task, /env, /episode), the trajectory is an")
    print("attachment and the episode, close reason and score are metadata.")
    sys.stdout.flush()
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="simulate, aggregate, archive and score in one process (no router, no data)")
    p.add_argument("--robots", type=int, default=3)
    p.add_argument("--duration", type=float, default=60.0, help="simulated seconds (60)")
    p.add_argument("--rate", type=_rate, default=1.0, help="1.0 = real time, 4 = four times faster, max")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--archive", default="socnav-data", help="archive directory (./socnav-data)")
    p.add_argument("--model", help="SN26 ONNX model (default: the bundled demo model)")
    p.set_defaults(run=cmd_demo)
