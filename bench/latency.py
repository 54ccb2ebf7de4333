"""Benchmark: episode close -> score published latency with 100 live robots (`python bench/latency.py [--quick]`).

Episodes of 150 raw frames at 10 Hz (`bench/_episodes.make_episode`, a pool of 10 seeds with 3-8 people,
3 objects, 4-7 walls) are generated in advance. One producer process (client session, a `Producer` per
robot) replays them for 100 robots in real time: per robot and episode `environment`, `task` (with the
10 context values) and `start(episode=<id>)` through the SDK, then per frame humans, objects and robot
samples (pre-validated dicts, `json.dumps` + `Producer.publish_raw`; the first robot sample carries the
shape), then `end`. Robot i starts at i * stagger, so episodes close at different times.

Two server layouts, each on its own listening peer session on 127.0.0.1 (all others are clients):
  * in-process (`socnav up` layout): `pipeline.LocalPipeline` as `socnav up` runs it: the aggregator in one
    process, its worker a `socnav worker` child process on a private Unix socket (worker="process");
  * separate processes: an aggregator process and a worker process (`AggregatorService`, `WorkerService`).
This process subscribes to `socnav/*/*/episodes/*/score` and, for every result, takes
`scored_at - closed_at` (worker wall clock minus the aggregator's wall clock at close, same machine), its own
receive time minus `closed_at`, and its receive time minus the producer's wall clock when it sent `end`.
The worker's scorer is warmed with one episode before the run (a running service is warm).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

BENCH = Path(__file__).resolve().parent
for p in (BENCH, BENCH.parent):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from _common import free_port, machine, percentile, service_logging, table  # noqa: E402
from _episodes import CONTEXT, make_episode  # noqa: E402

from socnav_stream.bus import open_session  # noqa: E402
from socnav_stream.wire import keys  # noqa: E402

FLEET = "lat"
ROBOTS = 100
FRAMES = 150
POOL = 10
EPISODES, EPISODES_QUICK = 3, 1
GAP_S = 1.0  # between a robot's episodes
P50_TARGET_MS, P99_TARGET_MS = 15.0, 50.0  # separate processes (issue 11)
UP_P50_TARGET_MS = 25.0  # the `socnav up` layout
BUNDLED = BENCH.parent / "socnav_stream" / "data" / "sn26-demo.onnx"


def pool() -> list[dict[str, Any]]:
    return [make_episode(FRAMES, 1000 + i, n_people=3 + i % 6, n_objects=3, n_walls=4 + i % 4) for i in range(POOL)]


# ----------------------------------------------------------------------------- server processes

def _warm(scorer: Any) -> None:
    from socnav_stream.spec.reading import read_trajectory

    ep = make_episode(FRAMES, 1000, n_people=3, n_objects=3, n_walls=4)
    scorer.score_many([(read_trajectory(ep), list(CONTEXT))])


def _server(role: str, endpoint: str, archive: str, model: str, conn: Any) -> None:
    """role: "up" (`LocalPipeline`, listening; its worker in a child process), "aggregator" (listening) or
    "worker" (client)."""
    from socnav_stream.aggregator.assembly import Rules
    from socnav_stream.aggregator.service import AggregatorService
    from socnav_stream.pipeline import LocalPipeline
    from socnav_stream.sn26 import Scorer
    from socnav_stream.worker.service import WorkerService

    log_counts = service_logging()
    services: list[Any] = []
    agg = worker = pipe = None
    if role == "up":
        pipe = LocalPipeline(archive, model=model, listen=[endpoint], rules=Rules(idle_timeout=30),
                             aggregator_id="agg-up", worker_id="w-up", worker="process",
                             worker_log=subprocess.DEVNULL).start()
        session, agg = pipe.session, pipe.aggregator
    else:
        session = open_session(mode="client", connect=[endpoint]) if role == "worker" else \
            open_session(listen=[endpoint])
    if role == "aggregator":
        agg = AggregatorService(session, archive, rules=Rules(idle_timeout=30), ident=f"agg-{role}")
        services.append(agg)
    if role == "worker":
        scorer = Scorer(model, threads=1)
        _warm(scorer)
        worker = WorkerService(session, scorer, ident=f"w-{role}")
        services.append(worker)
    for s in services:
        s.start()
    depths: dict[str, list[int]] = {"aggregator": [], "worker": []}
    stop = threading.Event()

    def watch() -> None:  # queue depths every 50 ms: a backlog shows up here
        while not stop.wait(0.05):
            if agg is not None:
                depths["aggregator"].append(agg.queue.qsize())
            if worker is not None:
                depths["worker"].append(worker.queue_depth())

    threading.Thread(target=watch, daemon=True).start()
    cpu0 = time.process_time()
    conn.send("ready")
    conn.recv()  # "stop"
    cpu = time.process_time() - cpu0
    stop.set()
    stats: dict[str, Any] = {"cpu_s": cpu, "role": role, "log": dict(log_counts)}
    for name, xs in depths.items():
        if xs:
            stats[f"{name}_queue"] = (percentile(xs, 50), percentile(xs, 99), max(xs))
    if agg is not None:
        stats["aggregator"] = dict(agg.core.counters)
    if worker is not None:
        stats["worker"] = dict(worker.counters)
    for s in services:
        s.stop()
    if pipe is not None:
        pipe.stop()
    else:
        session.close()
    conn.send(stats)


def _producer(endpoint: str, robots: int, episodes: int, stagger: float, conn: Any) -> None:
    from socnav_stream.producer import Producer
    from socnav_stream.wire import HumansSample, ObjectsSample, RobotSample, to_dict

    eps = pool()
    frames = []  # per pool episode: per frame (robot dict, humans dict, objects dict), t stripped
    for ep in eps:
        rows = []
        for k, f in enumerate(ep["sequence"]):
            r = f["robot"]
            robot = to_dict(RobotSample(t=0.0, x=r["x"], y=r["y"], angle=r["angle"], speed_x=r["speed_x"],
                                        speed_y=r["speed_y"], speed_a=r["speed_a"],
                                        shape=r["shape"] if k == 0 else None))
            humans = to_dict(HumansSample(t=0.0, people=f["people"]))
            objects = to_dict(ObjectsSample(t=0.0, objects=f["objects"]))
            rows.append((robot, humans, objects))
        frames.append(rows)
    session = open_session(mode="client", connect=[endpoint])
    producers = [Producer(session, FLEET, f"r{i:03d}") for i in range(robots)]
    duration = (FRAMES - 1) * 0.1
    conn.send("ready")
    t_zero = conn.recv()  # wall clock of the schedule's origin
    events = []  # (wall time, robot, episode index, frame index or -1 = open / FRAMES = end)
    for i in range(robots):
        for j in range(episodes):
            start = t_zero + i * stagger + j * (duration + GAP_S)
            events.append((start - 0.05, i, j, -1))
            events += [(start + 0.1 * k, i, j, k) for k in range(FRAMES)]
            events.append((start + duration + 0.001, i, j, FRAMES))
    events.sort()
    ends: dict[str, float] = {}
    lag: list[float] = []
    seqs = [[0, 0, 0] for _ in range(robots)]
    for when, i, j, k in events:
        delay = when - time.time()
        if delay > 0:
            time.sleep(delay)
        lag.append(time.time() - when)
        p = producers[i]
        pool_ep = (i + j) % POOL
        if k < 0:
            ep = eps[pool_ep]
            t = round(when, 3)
            p.environment(ep["walls"], t=t)
            p.task(ep["sequence"][0]["goal"]["x"], ep["sequence"][0]["goal"]["y"],
                   ep["sequence"][0]["goal"]["angle"], task_id=f"t{i:03d}-{j}", context_values=list(CONTEXT),
                   pos_threshold=ep["sequence"][0]["goal"]["pos_threshold"],
                   angle_threshold=ep["sequence"][0]["goal"]["angle_threshold"], t=t)
            p.start(f"e{j:02d}", t=t)
        elif k == FRAMES:
            p.end("bench", t=round(when, 3))
            ends[f"r{i:03d}/e{j:02d}"] = time.time()
        else:
            t = round(when, 3)
            robot, humans, objects = frames[pool_ep][k]
            for n, (stream, msg) in enumerate((("humans", humans), ("objects", objects), ("robot", robot))):
                d = dict(msg, t=t, seq=seqs[i][n])
                seqs[i][n] += 1
                p.publish_raw(stream, json.dumps(d, separators=(",", ":")).encode())
    conn.send({"ends": ends, "lag_p50": percentile(lag, 50), "lag_p99": percentile(lag, 99), "lag_max": max(lag),
               "cpu_s": time.process_time()})
    conn.recv()
    for p in producers:
        p.close()
    session.close()


class Child:
    def __init__(self, target: Any, *args: Any) -> None:
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=target, args=(*args, child), daemon=True)
        self.proc.start()

    def recv(self, timeout: float = 120.0) -> Any:
        deadline = time.monotonic() + timeout
        while not self.conn.poll(0.2):
            if not self.proc.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"child process {self.proc.pid} did not answer")
        return self.conn.recv()

    def send(self, value: Any) -> None:
        self.conn.send(value)

    def join(self) -> None:
        self.proc.join(timeout=30)
        if self.proc.is_alive():
            self.proc.terminate()


# ----------------------------------------------------------------------------- one layout

def run_layout(layout: str, model: str, robots: int, episodes: int, stagger: float) -> dict[str, Any]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    tmp = tempfile.TemporaryDirectory(prefix="socnav-latency-")
    servers = []
    if layout == "in-process":
        servers.append(Child(_server, "up", endpoint, tmp.name, model))
        servers[0].recv()
    else:
        servers.append(Child(_server, "aggregator", endpoint, tmp.name, model))
        servers[0].recv()
        servers.append(Child(_server, "worker", endpoint, tmp.name, model))
        servers[1].recv()
    session = open_session(mode="client", connect=[endpoint])
    results: list[dict[str, Any]] = []
    lock = threading.Lock()

    def on_score(sample: Any) -> None:
        rx = time.time()
        d = json.loads(sample.payload.to_bytes())
        with lock:
            results.append({"rx": rx, "closed_at": d["closed_at"], "scored_at": d["scored_at"], "robot": d["robot"],
                            "episode": d["episode"], "steps": d["steps"], "error": d.get("error"),
                            "timings": d.get("timings_ms", {})})

    sub = session.declare_subscriber(keys.ALL_SCORES, on_score)
    producer = Child(_producer, endpoint, robots, episodes, stagger)
    producer.recv()
    time.sleep(1.0)  # let the producers' publishers and the subscriptions meet
    t_zero = time.time() + 0.5
    producer.send(t_zero)
    expected = robots * episodes
    duration = (FRAMES - 1) * 0.1
    run_s = (robots - 1) * stagger + episodes * (duration + GAP_S)
    prod = producer.recv(timeout=run_s + 120)
    deadline = time.time() + 30
    while len(results) < expected and time.time() < deadline:
        time.sleep(0.1)
    time.sleep(0.5)
    sub.undeclare()
    stats = []
    for s in servers:
        s.send("stop")
        stats.append(s.recv())
        s.join()
    producer.send("stop")
    producer.join()
    session.close()
    tmp.cleanup()
    return {"results": results, "producer": prod, "servers": stats, "expected": expected, "t_zero": t_zero,
            "episodes": episodes}


def summarise(layout: str, run: dict[str, Any]) -> tuple[list[list[str]], dict[str, float]]:
    res = run["results"]
    ends = run["producer"]["ends"]
    ok = [r for r in res if r["error"] is None]
    # the aggregator names episodes itself (the task opens the episode before `start` can name it), so the
    # j-th score of a robot, by closed_at, is the robot's episode j
    by_robot: dict[str, list[dict[str, Any]]] = {}
    for r in res:
        by_robot.setdefault(r["robot"], []).append(r)
    for robot, rs in by_robot.items():
        if len(rs) == run["episodes"]:
            for j, r in enumerate(sorted(rs, key=lambda r: r["closed_at"])):
                r["key"] = f"{robot}/e{j:02d}"
    close_score = [1e3 * (r["scored_at"] - r["closed_at"]) for r in ok]
    close_rx = [1e3 * (r["rx"] - r["closed_at"]) for r in ok]
    end_rx = [1e3 * (r["rx"] - ends[r["key"]]) for r in ok if r.get("key") in ends]
    def timing(name: str) -> list[float]:
        return [r["timings"][name] for r in ok if name in r["timings"]]

    batch = [r["timings"].get("batch", float("nan")) for r in ok]
    rows = []
    for name, xs in (("closed_at -> scored_at", close_score), ("closed_at -> received here", close_rx),
                     ("end sent -> received here", end_rx),
                     ("worker: announcement decode (header + inline trajectory -> arrays)", timing("decode")),
                     ("worker: reception -> scoring starts (queue, decode)", timing("wait")),
                     ("worker: trajectory + context per episode (after the decode)", timing("prepare")),
                     ("worker: score_many per batch", timing("score_batch"))):
        if xs:
            rows.append([layout, name, f"{percentile(xs, 50):.1f}", f"{percentile(xs, 90):.1f}",
                         f"{percentile(xs, 99):.1f}", f"{max(xs):.1f}", f"{statistics.fmean(xs):.1f}", str(len(xs))])
    rx = sorted(r["rx"] for r in ok)
    span = rx[-1] - rx[0] if len(rx) > 1 else float("nan")
    facts = {"scored": len(ok), "errors": len(res) - len(ok), "expected": run["expected"],
             "eps_per_s": (len(rx) - 1) / span if span == span and span > 0 else float("nan"),
             "p50": percentile(close_score, 50) if close_score else float("nan"),
             "p99": percentile(close_score, 99) if close_score else float("nan"),
             "batch_mean": statistics.fmean(batch) if batch else float("nan"), "batch_max": max(batch, default=0),
             "steps": statistics.median([r["steps"] for r in ok]) if ok else 0}
    return rows, facts


def stage_costs(model: str, n: int) -> list[tuple[str, float, float]]:
    """The close -> score path stage by stage on one thread, nothing else running: (stage, p50 ms, max ms)."""
    from socnav_stream.aggregator.assembly import Rules
    from socnav_stream.aggregator.core import Aggregator
    from socnav_stream.archive import Layout, ScoreStore
    from socnav_stream.sn26 import Scorer
    from socnav_stream.spec.reading import read_trajectory
    from socnav_stream.wire import (
        Environment,
        EpisodeClosed,
        EpisodeControl,
        HumansSample,
        ObjectsSample,
        RobotSample,
        ScoreResult,
        Task,
        decode,
        encode,
    )
    from socnav_stream.worker.core import ScoringCore, read_announcement

    scorer = Scorer(model, threads=1)
    _warm(scorer)
    eps = pool()
    stages: dict[str, list[float]] = {}

    def timed(name: str, fn: Any) -> Any:
        t0 = time.perf_counter()
        out = fn()
        stages.setdefault(name, []).append(1e3 * (time.perf_counter() - t0))
        return out

    with tempfile.TemporaryDirectory(prefix="socnav-latency-stages-") as root:
        published: list[tuple[str, bytes]] = []
        announced_at: list[float] = []

        def publish(k: str, v: bytes) -> None:
            if k.endswith("/closed"):
                announced_at.append(time.time())
            published.append((k, v))

        jobs: list[Any] = []
        agg = Aggregator(root, publish, rules=Rules(idle_timeout=30), closer=jobs.append)  # phase B timed apart
        for m in range(n):
            ep = eps[m % POOL]
            g = ep["sequence"][0]["goal"]
            robot = f"s{m:03d}"

            def put(stream: str, msg: Any, robot: str = robot) -> None:
                agg.handle_sample(keys.stream(FLEET, robot, stream), encode(msg))

            t0 = 1000.0 * (m + 1)
            put("env", Environment(t=t0, walls=[tuple(w) for w in ep["walls"]]))
            put("task", Task(t=t0, task_id=f"t{m}", x=g["x"], y=g["y"], angle=g["angle"],
                             pos_threshold=g["pos_threshold"], angle_threshold=g["angle_threshold"],
                             context_values=list(CONTEXT)))
            put("episode", EpisodeControl(t=t0, action="start"))
            for k, f in enumerate(ep["sequence"]):
                t = round(t0 + 0.1 * k, 3)
                r = f["robot"]
                put("humans", HumansSample(t=t, people=f["people"]))
                put("objects", ObjectsSample(t=t, objects=f["objects"]))
                put("robot", RobotSample(t=t, x=r["x"], y=r["y"], angle=r["angle"], speed_x=r["speed_x"],
                                         speed_y=r["speed_y"], speed_a=r["speed_a"],
                                         shape=r["shape"] if k == 0 else None))
            state = agg.robots[(FLEET, robot)]
            timed("aggregator: build the trajectory dict (EpisodeBuilder.trajectory)",
                  lambda state=state: state.episode.builder.trajectory("bench", "agg"))
            published.clear()
            timed("aggregator: close phase A, processing thread (trajectory + grid, JSON commit + fsync, announce)",
                  lambda put=put, t0=t0: put("episode", EpisodeControl(t=t0 + 20, action="end")))
            timed("aggregator: close phase B on the closer thread (scene + Foxglove messages, MCAP finish + fsync)",
                  lambda: jobs.pop()())
            payload = next(v for k, v in published if k.endswith("/closed"))
            msg = decode(EpisodeClosed, payload, 64 << 20)
            stages.setdefault("aggregator: of which closed_at -> announcement published", []).append(
                1e3 * (announced_at[-1] - msg.closed_at))
            timed("aggregator: of which encode(EpisodeClosed) with the inline trajectory",
                  lambda msg=msg: encode(msg))
            stages.setdefault("(announcement size, KiB)", []).append(len(payload) / 1024)
            core = ScoringCore(scorer, lambda k, v: None, ident="stages")
            timed("worker: ScoringCore.offer + run (what the worker does per announcement, all of it)",
                  lambda core=core, payload=payload, robot=robot, msg=msg: (
                      core.offer(keys.closed(FLEET, robot, msg.episode), payload), core.run()))
            fused = timed("worker: of which the one-pass decode (header as raw JSON + trajectory -> arrays)",
                          lambda payload=payload: read_announcement(payload))
            assert fused is not None, "the announcement took the general path"
            timed("worker: of which the header's wire model (EpisodeClosed without the trajectory)",
                  lambda fused=fused: decode(EpisodeClosed, fused[0], 64 << 20))
            episode = fused[1]
            res = timed("worker: of which Scorer.score_many([episode]) (features + GRU)",
                        lambda episode=episode: scorer.score_many([(episode, list(CONTEXT))])[0])
            timed("worker: (for comparison: the pydantic reader of the same trajectory, never on this path)",
                  lambda payload=payload: read_trajectory(decode(EpisodeClosed, payload, 64 << 20).trajectory))
            out = ScoreResult(fleet=FLEET, robot=robot, episode=msg.episode, model_id=res.model_id, flavour=res.flavour,
                              training_data=res.training_data, feature_mode=res.feature_mode, score=res.value,
                              steps=res.steps, context=res.context.as_dict(),
                              metrics={k: v for k, v in res.metrics.items() if v == v and abs(v) != float("inf")})
            timed("worker: encode(ScoreResult)", lambda out=out: encode(out))
            layout = Layout(root)
            ref = layout.parse(msg.archive.trajectory)
            assert ref is not None
            timed("aggregator, on the score: ScoreStore.record (score record only; the MCAP is final)",
                  lambda ref=ref, out=out, layout=layout: ScoreStore(layout).record(ref, out.model_dump(mode="json")))
            blob = os.urandom(len(payload))

            def write_fsync(blob: bytes = blob, root: str = root) -> None:
                with open(os.path.join(root, "fsync-probe"), "wb") as fh:
                    fh.write(blob)
                    fh.flush()
                    os.fsync(fh.fileno())

            timed("(reference: write the announcement's size + fsync on the archive filesystem)", write_fsync)
    return [(name, statistics.median(v), max(v)) for name, v in stages.items()]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="1 episode per robot and only the in-process layout unless --layout says (< 60 s)")
    parser.add_argument("--layout", choices=("both", "in-process", "separate"), default=None,
                        help="default: both (in-process with --quick)")
    args = parser.parse_args()
    start = time.perf_counter()
    from importlib.metadata import version

    import numpy as np
    import onnxruntime as ort

    for line in machine([("numpy", np.__version__), ("onnxruntime", ort.__version__),
                         ("eclipse-zenoh", version("eclipse-zenoh"))]):
        print(line)
    tmp_model = None
    if BUNDLED.is_file():
        model = str(BUNDLED)
        model_note = f"bundled model {BUNDLED.relative_to(BENCH.parent)}"
    else:
        import torch

        from socnav_stream.sn26 import ModelInfo
        from socnav_stream.training.model import SN26GRU, Architecture
        from socnav_stream.training.onnx_export import export

        arch = Architecture()
        torch.manual_seed(123456)
        module = SN26GRU(arch).eval()
        tmp_model = tempfile.TemporaryDirectory(prefix="socnav-latency-model-")
        model = os.path.join(tmp_model.name, "sn26-random.onnx")
        export({k: v.detach().numpy() for k, v in module.state_dict().items()}, arch,
               ModelInfo(training_data="random weights (benchmark)", architecture=arch.as_dict()), model, module)
        model_note = ("paper-size random-weight export (47 -> GRU 4x256 -> 266 -> 256 -> 1; "
                      f"{BUNDLED.relative_to(BENCH.parent)} does not exist)")
    from socnav_stream.sn26 import Scorer

    print(f"model: {Scorer(model).info.model_id}, {model_note}; onnxruntime 1 thread in the worker")
    episodes = EPISODES_QUICK if args.quick else EPISODES
    duration = (FRAMES - 1) * 0.1
    stagger = (duration + GAP_S) / ROBOTS
    print(f"load: {ROBOTS} robots x {episodes} episode(s) of {FRAMES} frames at 10 Hz ({duration:.1f} s, "
          f"{1 + 1 + 1} samples per frame: humans, objects, robot -> {ROBOTS * 30} samples/s); robot i starts at "
          f"i x {stagger * 1e3:.0f} ms, so closes arrive ~{1 / stagger:.1f}/s; {GAP_S:g} s between a robot's "
          "episodes")
    costs = stage_costs(model, 5 if args.quick else 20)
    print()
    print(f"close -> score path stage by stage, offline (no Zenoh, one thread, idle), {5 if args.quick else 20} "
          f"episodes of {FRAMES} frames, ms:")
    print()
    print(table(("stage", "median", "max"), [(n, f"{a:.2f}", f"{b:.2f}") for n, a, b in costs]))
    med = {n: a for n, a, _ in costs}
    announce = med["aggregator: of which closed_at -> announcement published"]
    worker = med["worker: ScoringCore.offer + run (what the worker does per announcement, all of it)"]
    print(f"uncontended floor of closed_at -> scored_at (closed_at is taken after the trajectory and its grid are "
          f"built): aggregator {announce:.1f} ms (closed_at -> announcement published) + worker {worker:.1f} ms = "
          f"{announce + worker:.1f} ms, plus Zenoh transfer and queueing (phase B of the close, the scene "
          "messages and the MCAP finish, runs after the announcement on the aggregator's closer thread)")
    print()
    layout_arg = args.layout or ("in-process" if args.quick else "both")
    layouts = ("in-process", "separate") if layout_arg == "both" else (layout_arg,)
    rows: list[list[str]] = []
    facts = {}
    runs = {}
    for layout in layouts:
        runs[layout] = run_layout(layout, model, ROBOTS, episodes, stagger)
        r, f = summarise(layout, runs[layout])
        rows += r
        facts[layout] = f
        print(f"  {layout}: {f['scored']}/{f['expected']} scored, p50 {f['p50']:.1f} ms, p99 {f['p99']:.1f} ms",
              flush=True)
    print()
    print("latency in ms (all wall clocks on this machine):")
    print()
    print(table(("layout", "interval", "p50", "p90", "p99", "max", "mean", "n"), rows))
    print()
    for layout in layouts:
        f, run = facts[layout], runs[layout]
        prod = run["producer"]
        cpu = ", ".join(f"{s['role']} {s['cpu_s']:.1f} s" for s in run["servers"])
        queues = "; ".join(f"{k.removesuffix('_queue')} queue depth p50/p99/max {v[0]:.0f}/{v[1]:.0f}/{v[2]}"
                           for s in run["servers"] for k, v in s.items() if k.endswith("_queue"))
        counters = [s.get("aggregator") or s.get("worker") for s in run["servers"]]
        print(f"{layout}: {f['scored']}/{f['expected']} episodes scored ({f['errors']} errors), "
              f"{f['eps_per_s']:.1f} episodes/s while closes arrived, median {f['steps']:.0f} kept steps, "
              f"worker batches mean {f['batch_mean']:.2f} max {f['batch_max']:.0f}; producer send lag p50 "
              f"{1e3 * prod['lag_p50']:.1f} ms p99 {1e3 * prod['lag_p99']:.1f} ms max {1e3 * prod['lag_max']:.0f} ms, "
              f"producer CPU {prod['cpu_s']:.1f} s; server CPU {cpu}; {queues}")
        for c in counters:
            if c:
                print("   counters: " + ", ".join(f"{k}={v}" for k, v in c.items() if v))
        print("   log records (CLI format, INFO, to /dev/null): "
              + "; ".join(f"{s['role']} {s['log']}" for s in run["servers"]))
        t50 = UP_P50_TARGET_MS if layout == "in-process" else P50_TARGET_MS
        ok50, ok99 = f["p50"] <= t50, f["p99"] <= P99_TARGET_MS
        p99_note = (f"({'meets' if ok99 else 'does NOT meet'} <= {P99_TARGET_MS:g} ms)" if layout == "separate"
                    else "(no target)")
        print(f"   closed_at -> scored_at p50 {f['p50']:.1f} ms ({'meets' if ok50 else 'does NOT meet'} <= "
              f"{t50:g} ms), p99 {f['p99']:.1f} ms {p99_note}")
    if tmp_model is not None:
        tmp_model.cleanup()
    print(f"total wall time {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
