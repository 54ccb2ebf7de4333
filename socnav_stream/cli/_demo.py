"""`socnav demo`: the whole pipeline on this machine, with no router and no data (`pipeline.LocalPipeline`).

The Zenoh session is process-local (plus a private Unix socket for the worker process); nothing leaves
the machine.

Simulated robots publish samples; the aggregator archives episodes into ./socnav-data; the worker scores
them with the bundled model; every scored episode is printed as a table row, and every open episode a
provisional row ("recording... so far", score of the episode so far, every 10 s of episode time, marked
"~"). Ctrl-C stops the robots,
closes their open episodes and waits for their scores, so nothing closed is lost.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from socnav_stream._argtypes import archive_dir, non_negative_float, non_negative_int, positive_int
from socnav_stream.cli._stream import _rate, add_catalogue_arg, add_model_dir_arg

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


def _provisional_row(res: dict[str, Any]) -> str:
    """A row for the provisional score of an open episode (the episode so far; marked with "~")."""
    score = f"~{res['score']:.3f}" if res.get("score") is not None else "-"
    return (f"{res['robot']:<10} {res['episode']:<30} {res.get('frames', 0):>5} fr "
            f"{'recording... so far':<18} {score:>6}")


def _show_worker_problems(log_file: Any) -> None:
    """Print the worker process's warnings and errors (its log is kept out of the table)."""
    log_file.seek(0)
    lines = [ln for ln in log_file.read().decode(errors="replace").splitlines()
             if " WARNING " in ln or " ERROR " in ln or "Traceback" in ln]
    log_file.close()
    for line in lines[-10:]:
        print(f"worker: {line}", file=sys.stderr)


def cmd_demo(args: argparse.Namespace) -> int:
    from socnav_stream.context.table import demo_table
    from socnav_stream.pipeline import LocalPipeline
    from socnav_stream.producer.simulate import make_fleet, run_fleet
    from socnav_stream.sn26 import Scorer
    from socnav_stream.wire import keys

    logging.getLogger("socnav").setLevel(logging.WARNING)  # the table is the output; keep the log quiet
    archive = Path(args.archive)
    table = demo_table()
    scorer = Scorer(args.model, context_table=table)  # also checks the model before anything starts
    # no router, no network: the session is process-local; the worker runs in its own process, connected
    # over a private Unix socket (or in this process if that fails)
    worker_log = tempfile.TemporaryFile()
    pipe = LocalPipeline(archive, scorer=scorer, model=args.model, context_table=str(table.source),
                         aggregator_id="demo-aggregator", worker_id="demo-worker", worker_log=worker_log,
                         catalogue=args.catalogue, model_dir=args.model_dir)
    session = pipe.session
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
            final.add(res.get("episode", ""))
            print(_row(res), flush=True)
        printed.set()

    final: set[str] = set()

    def on_provisional(sample: Any) -> None:  # rows for open episodes, until their final row
        res = json.loads(sample.payload.to_bytes())
        with lock:
            if res.get("provisional") and res.get("episode") not in final:
                print(_provisional_row(res), flush=True)

    sub = session.declare_subscriber(keys.ALL_SCORES, on_score)
    prov_sub = session.declare_subscriber(keys.ALL_PROVISIONAL, on_provisional)
    pipe.start()
    agg = pipe.aggregator
    info = scorer.info
    print(f"socnav demo: {args.robots} simulated robots for {args.duration:g} s, archive {archive.resolve()}")
    print(f"model {info.model_id} ({info.flavour}) trained on {info.training_data}"
          + ("" if info.human_aligned else ": NOT a human-aligned metric"))
    print()
    print(f"{COLUMNS[0]:<10} {COLUMNS[1]:<30} {COLUMNS[2]:>8} {COLUMNS[3]:<18} {COLUMNS[4]:>6} {COLUMNS[5]:>10} "
          f"{COLUMNS[6]:>9}")
    fleet = make_fleet(session, args.robots, seed=args.seed, fleet="demo")
    try:
        shown: set[str] = set()

        def show_open(k: int) -> None:  # open episodes get a row at once; their score row follows at close
            if k % 5:
                return
            try:
                opened = agg.core.open_episodes()
            except RuntimeError:  # changed while being read by the processing thread: next time
                return
            for robot, episode in sorted(opened.items()):
                if episode not in shown:
                    shown.add(episode)
                    with lock:
                        print(f"{robot.split('/')[-1]:<10} {episode:<30} {'':>8} {'recording...':<18}", flush=True)

        run_fleet(fleet, args.duration, rate=args.rate, stop=stop, on_tick=show_open)
    finally:
        for r in fleet:
            r.producer.close()
        pipe.drain(close="demo stopped", timeout=60)  # close what is open; wait until all is scored and recorded
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and len(results) < agg.core.counters["episodes_closed"]:
            time.sleep(0.05)  # the last rows are on their way to this process's subscriber
        sub.undeclare()
        prov_sub.undeclare()
        pipe.stop()
        _show_worker_problems(worker_log)
    with lock:
        n = len(results)
        scored = [r for r in results if r.get("score") is not None]
    print()
    print(f"{n} episodes archived and scored ({len(scored)} with a score) in {archive.resolve()}")
    mcaps = sorted(archive.rglob("*.mcap"))
    if mcaps:
        print(f"  e.g. {mcaps[-1]}  (+ the SocNav trajectory .json beside it, score records in .scores/)")
    print("Open an .mcap in Foxglove (https://app.foxglove.dev or the desktop app): File > Open local file,")
    print("with the layout deploy/foxglove-layout.json: /scene, /tf and /events draw the episode; each raw")
    print("stream is a topic (/robot, /humans, ...), the trajectory an attachment, episode and close metadata.")
    print("Scores: `socnav ls ARCHIVE` and `socnav info EPISODE --archive ARCHIVE`.")
    sys.stdout.flush()
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="simulate, aggregate, archive and score in one process (no router, no data)")
    p.add_argument("--robots", type=positive_int, default=3, help="simulated robots (3)")
    p.add_argument("--duration", type=non_negative_float, default=60.0, help="simulated seconds (60)")
    p.add_argument("--rate", type=_rate, default=1.0, help="1.0 = real time, 4 = four times faster, max")
    p.add_argument("--seed", type=non_negative_int, default=0, help="scenario seed (0)")
    p.add_argument("--archive", default="socnav-data", type=archive_dir,
                   help="archive directory (./socnav-data; created if missing, must be writable)")
    p.add_argument("--model", help="SN26 ONNX model (default: the bundled demo model)")
    add_catalogue_arg(p)
    add_model_dir_arg(p)
    p.set_defaults(run=cmd_demo)
