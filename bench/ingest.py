"""Benchmark: robot-sample ingest over loopback Zenoh (run as `python bench/ingest.py [--quick]`).

One publisher process (multiprocessing, spawn) holds a `Producer` per robot (BLOCK congestion control,
reliable) on a Zenoh client session connected to this process's listening peer session on 127.0.0.1 (a
free port). For each total rate (samples/s, spread round-robin over R robots, bounded step duration) it
publishes valid `RobotSample` JSON with `Producer.publish_raw` (pre-formatted bytes with increasing t and
a per-robot seq; one of them is checked with `wire.decode` first) to, in turn:
  (a) raw: a Zenoh subscriber whose callback only validates (`wire.decode(RobotSample, payload)`);
  (b) aggregator: `AggregatorService(session, tmpdir, rules=Rules(rate_limit=1e9, idle_timeout=60))`, with
      archiving on and one episode open per robot (environment + task + start sent first); processed
      samples are `service.core.counters["samples"]` (delta over the timed step), drops
      `counters["queue_dropped"]`.
A rate is *sustained* when the publisher actually offered it (achieved >= 99 % of the target), >= 99.9 %
of what was sent was processed, nothing was dropped, and the backlog was gone within 1 s of the last send.
Capacity: the publisher unpaced for one step against raw, "raw, queued" (the service's enqueue + one
dequeuing thread that validates), "raw, Zenoh FIFO channel" (the same without a Python callback: Zenoh's
Rust-side queue drained by one thread) and the aggregator. Aggregator RSS (VmRSS of this process, measured first
while the heap is fresh) with 0 and 100 open episodes of 600 robot samples each (and 100 more of 600 robot +
600 humans samples). Logging is configured like the CLI (INFO) but written to /dev/null and counted.
"""

from __future__ import annotations

import argparse
import gc
import itertools
import multiprocessing as mp
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

BENCH = Path(__file__).resolve().parent
for p in (BENCH, BENCH.parent):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from _common import free_port, machine, rss_bytes, service_logging, table  # noqa: E402

from socnav_stream.aggregator.assembly import Rules  # noqa: E402
from socnav_stream.aggregator.service import AggregatorService  # noqa: E402
from socnav_stream.bus import open_session  # noqa: E402
from socnav_stream.wire import RobotSample, decode  # noqa: E402

FLEET = "bench"
ROBOTS = 20
RATES = (500, 1000, 2000, 5000, 10000, 20000, 40000, 80000, 150000)
RATES_QUICK = (1000, 5000, 20000)
STEP_S, STEP_S_QUICK = 5.0, 2.0
RSS_EPISODES, RSS_SAMPLES = 100, 600
DELIVERED_MIN, OFFERED_MIN, DRAIN_MAX_S = 0.999, 0.99, 1.0
_RUNS = itertools.count()
HOLD_S = 3.0  # bus.advanced.CausalOrder's default hold
TICK_TARGET = 2048  # bytes of open-episode memory per 10 Hz tick with 5 people (issue 11)
RATIO_TARGET = 50.0
ROBOT_FMT = ('{"v":1,"t":%.4f,"seq":%d,"x":%.4f,"y":%.4f,"angle":%.4f,"speed_x":0.5,"speed_y":0.0,'
             '"speed_a":0.1}')
HUMANS_FMT = '{"v":1,"t":%.4f,"seq":%d,"people":[%s]}'


# ----------------------------------------------------------------------------- publisher process

def _publisher(endpoint: str, conn: Any, advanced: bool = True) -> None:
    from socnav_stream.producer import Producer

    session = open_session(mode="client", connect=[endpoint])
    producers: dict[str, Producer] = {}
    clock: dict[str, float] = {}  # next producer timestamp per robot (strictly increasing)
    seq: dict[tuple[str, str], int] = {}

    def prod(name: str) -> Producer:
        if name not in producers:
            producers[name] = Producer(session, FLEET, name, advanced=advanced)
            clock[name] = 1000.0
        return producers[name]

    def robot_payload(name: str) -> bytes:
        t = clock[name]
        clock[name] = t + 0.01
        k = seq.get((name, "robot"), 0)
        seq[(name, "robot")] = k + 1
        return (ROBOT_FMT % (t, k, 0.001 * (k % 5000), 0.5, 0.0)).encode()

    def humans_payload(name: str) -> bytes:
        t = clock[name] - 0.005
        k = seq.get((name, "humans"), 0)
        seq[(name, "humans")] = k + 1
        people = ",".join(f'{{"id":{j},"x":{1.0 + j:.3f},"y":{0.01 * (k % 300):.3f},"angle":0.0}}' for j in range(5))
        return (HUMANS_FMT % (t, k, people)).encode()

    clock["check"] = 0.0
    decode(RobotSample, robot_payload("check"))  # the bytes we send are valid samples
    conn.send("ready")
    while True:
        cmd = conn.recv()
        op = cmd[0]
        if op == "open":  # environment, task and start for each robot (opens its episode)
            for name in cmd[1]:
                p = prod(name)
                p.environment([[0.0, 0.0, 10.0, 0.0], [10.0, 0.0, 10.0, 10.0]], t=clock[name])
                p.task(8.0, 8.0, task_id=f"task-{name}-{clock[name]:.0f}", context_values=[50.0] * 10, t=clock[name])
                p.start(t=clock[name])
            conn.send(3 * len(cmd[1]))
        elif op == "run":  # ("run", robots, rate, duration, with_humans)
            names, rate, duration, with_humans = cmd[1], cmd[2], cmd[3], cmd[4]
            for name in names:
                prod(name)
            per = 2 if with_humans else 1
            unpaced = rate is None  # as fast as the publisher (and back-pressure) allows, for `duration`
            total = 1 << 62 if unpaced else int(rate * duration)
            deadline = duration if unpaced else duration + 2.0
            sent = 0
            n = len(names)
            t0 = time.perf_counter()
            while sent < total:
                elapsed = time.perf_counter() - t0
                if elapsed > deadline:
                    break
                due = min(total, sent + 200) if unpaced else min(total, int(elapsed * rate) + 1)
                if sent >= due:
                    time.sleep(min(0.001, (sent + 1) / rate - elapsed))
                    continue
                while sent < due:
                    name = names[(sent // per) % n]
                    if with_humans and sent % 2 == 0:
                        producers[name].publish_raw("humans", humans_payload(name))
                    else:
                        producers[name].publish_raw("robot", robot_payload(name))
                    sent += 1
            conn.send((sent, time.perf_counter() - t0))
        elif op == "end":
            for name in cmd[1]:
                producers[name].end("bench", t=clock[name])
            conn.send(len(cmd[1]))
        elif op == "quit":
            break
    for p in producers.values():
        p.close()
    session.close()
    conn.send("bye")


class Publisher:
    def __init__(self, endpoint: str, advanced: bool = True) -> None:
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_publisher, args=(endpoint, child, advanced), daemon=True)
        self.proc.start()
        assert self._answer(60, "start") == "ready"

    def call(self, *cmd: Any, timeout: float = 120.0) -> Any:
        self.conn.send(cmd)
        return self._answer(timeout, cmd[0])

    def _answer(self, timeout: float, what: str) -> Any:
        deadline = time.monotonic() + timeout
        while not self.conn.poll(0.2):
            if not self.proc.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"publisher process did not answer {what!r}")
        return self.conn.recv()

    def close(self) -> None:
        try:
            self.call("quit", timeout=30)
        finally:
            self.proc.join(timeout=10)
            if self.proc.is_alive():
                self.proc.terminate()


# ----------------------------------------------------------------------------- consumers

def wait_count(read: Any, target: int, stall_s: float = 1.5, limit_s: float = 20.0) -> tuple[int, float]:
    """Poll `read()` until it reaches `target` or stops growing for `stall_s`; (count, time it last grew)."""
    last, last_change = read(), time.perf_counter()
    deadline = last_change + limit_s
    while last < target and time.perf_counter() < deadline:
        time.sleep(0.01)
        now_v = read()
        if now_v != last:
            last, last_change = now_v, time.perf_counter()
        elif time.perf_counter() - last_change > stall_s:
            break
    return last, last_change


def run_raw(session: Any, pub: Publisher, names: list[str], rate: float | None, duration: float,
            validate: Callable[[bytes], object] | None = None) -> dict[str, Any]:
    """A raw subscriber that validates each robot sample in its callback (default: pydantic `decode`)."""
    check = validate or (lambda data: decode(RobotSample, data))
    counts = {"ok": 0, "bad": 0}

    def on_sample(sample: Any) -> None:
        try:
            check(sample.payload.to_bytes())
            counts["ok"] += 1
        except Exception:
            counts["bad"] += 1

    sub = session.declare_subscriber(f"socnav/{FLEET}/*/robot", on_sample)
    time.sleep(0.5)
    sent, elapsed = pub.call("run", names, rate, duration, False)
    t_end = time.perf_counter()
    _, t_last = wait_count(lambda: counts["ok"] + counts["bad"], sent)
    sub.undeclare()
    return {"sent": sent, "elapsed": elapsed, "received": counts["ok"], "bad": counts["bad"], "dropped": 0,
            "drain": max(0.0, t_last - t_end), "depth": 0}


def run_raw_fast(session: Any, pub: Publisher, names: list[str], rate: float | None,
                 duration: float) -> dict[str, Any] | None:
    """Like `run_raw`, validating with the aggregator's own decoder (`wire.codec.decode_stream`: the compiled
    shortcut, pydantic on any refusal); None if this code has no such decoder."""
    from socnav_stream.wire import codec

    fast = getattr(codec, "decode_stream", None)
    if fast is None:
        return None
    return run_raw(session, pub, names, rate, duration, lambda data: fast("robot", data))


def run_queued(session: Any, pub: Publisher, names: list[str], rate: float | None, duration: float) -> dict[str, Any]:
    """Like `run_raw`, but with the aggregator service's hand-off: the callback only enqueues what
    `AggregatorService._on_sample` enqueues, and one thread dequeues and validates (no archive, no assembly)."""
    import queue

    q: queue.Queue[tuple[Any, ...]] = queue.Queue(maxsize=20000)
    counts = {"ok": 0, "bad": 0, "dropped": 0, "depth": 0}
    stop = threading.Event()

    def on_sample(sample: Any) -> None:
        try:
            q.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), time.monotonic(), time.time_ns()))
        except queue.Full:
            counts["dropped"] += 1

    def work() -> None:
        while not stop.is_set():
            try:
                item = q.get(timeout=0.05)
            except queue.Empty:
                continue
            counts["depth"] = max(counts["depth"], q.qsize())
            try:
                decode(RobotSample, item[1])
                counts["ok"] += 1
            except Exception:
                counts["bad"] += 1

    worker = threading.Thread(target=work, daemon=True)
    worker.start()
    sub = session.declare_subscriber(f"socnav/{FLEET}/*/robot", on_sample)
    time.sleep(0.5)
    sent, elapsed = pub.call("run", names, rate, duration, False)
    t_end = time.perf_counter()
    _, t_last = wait_count(lambda: counts["ok"] + counts["bad"] + counts["dropped"], sent)
    sub.undeclare()
    stop.set()
    worker.join()
    return {"sent": sent, "elapsed": elapsed, "received": counts["ok"], "bad": counts["bad"],
            "dropped": counts["dropped"], "drain": max(0.0, t_last - t_end), "depth": counts["depth"]}


def run_channel(session: Any, pub: Publisher, names: list[str], rate: float | None, duration: float) -> dict[str, Any]:
    """Like `run_queued`, with Zenoh's own FIFO channel handler instead of a Python callback: the samples wait
    in a Rust-side queue and one thread drains it (`try_recv`, a short sleep when it is empty) and validates.
    What the service's hand-off would cost without a Python callback per sample (not what the service does)."""
    import zenoh

    counts = {"ok": 0, "bad": 0}
    stop = threading.Event()
    sub = session.declare_subscriber(f"socnav/{FLEET}/*/robot", zenoh.handlers.FifoChannel(20000))

    def work() -> None:
        while not stop.is_set():
            sample = sub.try_recv()
            if sample is None:
                time.sleep(0.0005)
                continue
            _ = (str(sample.key_expr), time.monotonic(), time.time_ns())  # what the service's callback reads
            try:
                decode(RobotSample, sample.payload.to_bytes())
                counts["ok"] += 1
            except Exception:
                counts["bad"] += 1

    worker = threading.Thread(target=work, daemon=True)
    worker.start()
    time.sleep(0.5)
    sent, elapsed = pub.call("run", names, rate, duration, False)
    t_end = time.perf_counter()
    _, t_last = wait_count(lambda: counts["ok"] + counts["bad"], sent)
    stop.set()
    worker.join()
    sub.undeclare()
    return {"sent": sent, "elapsed": elapsed, "received": counts["ok"], "bad": counts["bad"], "dropped": 0,
            "drain": max(0.0, t_last - t_end), "depth": 0}


LIVE_PROFILE: Any = None  # a cProfile.Profile of the processing thread's batches during timed runs (--profile-live)


def _profiled(svc: AggregatorService, on: threading.Event) -> None:
    """Profile `svc.handle_batch` (the processing thread's per-sample work) into LIVE_PROFILE while `on` is set."""
    handle = svc.handle_batch

    def handle_batch(batch: Any) -> None:
        if not on.is_set():
            return handle(batch)
        LIVE_PROFILE.enable()
        try:
            return handle(batch)
        finally:
            LIVE_PROFILE.disable()

    svc.handle_batch = handle_batch  # type: ignore[method-assign]


def run_aggregator(session: Any, pub: Publisher, names: list[str], rate: float | None, duration: float,
                   root: Path) -> dict[str, Any]:
    # robots new to the publisher process, and only their samples counted: a new aggregator's advanced
    # subscriber fetches the earlier steps' samples from the producers' caches (late-join history)
    tag = next(_RUNS)
    names = [f"{n}a{tag}" for n in names]
    svc = AggregatorService(session, root, rules=Rules(rate_limit=1e9, idle_timeout=60))
    timed = threading.Event()
    if LIVE_PROFILE is not None:
        _profiled(svc, timed)
    svc.start()
    c = svc.core.counters
    try:
        time.sleep(0.5)
        n_open = pub.call("open", names)
        wait_count(lambda: c["samples"], n_open, stall_s=1.0)
        time.sleep(0.5)  # the latched env/task replies to the start-up query are counted too; let them land
        base_drop, base_lost = c["queue_dropped"], c.get("lost", 0)
        depth = {"max": 0}
        stop = threading.Event()

        def watch() -> None:
            while not stop.is_set():
                depth["max"] = max(depth["max"], svc.queue.qsize())
                time.sleep(0.02)

        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        robots = [(FLEET, n) for n in names]

        def processed() -> int:  # robot samples in this step's episodes (the history of earlier steps' robots,
            total = 0  # which a new advanced subscriber fetches from their caches, is not counted)
            for k in robots:
                st = svc.core.robots.get(k)
                ep = st.episode if st is not None else None
                total += ep.builder.counts.get("robot", 0) if ep is not None else 0
            return total

        timed.set()
        sent, elapsed = pub.call("run", names, rate, duration, False)
        t_end = time.perf_counter()
        # samples behind a gap left by a queue drop wait up to CausalOrder.hold (3 s) for a recovery: wait longer
        _, t_last = wait_count(lambda: processed() + c["queue_dropped"] - base_drop, sent, stall_s=1.5 + HOLD_S)
        timed.clear()
        stop.set()
        watcher.join()
        result = {"sent": sent, "elapsed": elapsed, "received": processed(), "bad": c["rejected"],
                  "dropped": c["queue_dropped"] - base_drop, "lost": c.get("lost", 0) - base_lost,
                  "drain": max(0.0, t_last - t_end), "depth": depth["max"], "open": len(svc.core.open_episodes())}
        pub.call("end", names)
    finally:
        svc.stop()
    return result


def sustained(r: dict[str, Any], rate: float, duration: float) -> bool:
    offered = r["sent"] / r["elapsed"] >= OFFERED_MIN * rate and r["sent"] >= OFFERED_MIN * rate * duration
    return (offered and r["received"] >= DELIVERED_MIN * r["sent"] and r["dropped"] == 0
            and r["drain"] <= DRAIN_MAX_S)


def rss_test(session: Any, pub: Publisher, root: Path, humans: bool = True) -> list[tuple[str, int, int]]:
    """(label, open episodes, RSS bytes) after each phase."""
    svc = AggregatorService(session, root, rules=Rules(rate_limit=1e9, idle_timeout=600)).start()
    c = svc.core.counters
    out = []
    try:
        time.sleep(0.5)
        # warm-up: one episode through its whole life, so every code path is loaded before the baseline
        pub.call("open", ["warm"])
        pub.call("run", ["warm"], 5000.0, RSS_SAMPLES / 5000.0, True)
        pub.call("end", ["warm"])
        wait_count(lambda: c["episodes_closed"], 1)
        time.sleep(0.5)
        gc.collect()
        out.append(("0 open episodes (after a warm-up episode)", len(svc.core.open_episodes()), rss_bytes()))
        phases = [("robot samples only", "m", False), ("robot + humans (5 people)", "h", True)]
        for label, prefix, with_humans in phases[:2 if humans else 1]:
            names = [f"{prefix}{i:03d}" for i in range(RSS_EPISODES)]
            before = c["samples"]
            n_open = pub.call("open", names)
            per = RSS_SAMPLES * (2 if with_humans else 1)
            sent, _ = pub.call("run", names, 8000.0, RSS_EPISODES * per / 8000.0, with_humans)
            wait_count(lambda before=before: c["samples"] - before, n_open + sent, limit_s=60)
            time.sleep(0.5)
            gc.collect()
            out.append((f"+{RSS_EPISODES} open episodes, {RSS_SAMPLES} {label} each",
                        len(svc.core.open_episodes()), rss_bytes()))
        if c["queue_dropped"]:
            print(f"warning: {c['queue_dropped']} samples dropped during the RSS test")
        active = sum(f.stat().st_size for f in root.rglob("*.mcap.active"))
        out.append((f"(archive on disk: {active / 2**20:.1f} MiB in open .mcap.active files)", -1, 0))
        opened = [f"{prefix}{i:03d}" for _, prefix, _ in phases[:2 if humans else 1] for i in range(RSS_EPISODES)]
        pub.call("end", opened)
        wait_count(lambda: c["episodes_closed"], 1 + len(opened), limit_s=120)
        gc.collect()
        out.append(("after closing all of them", len(svc.core.open_episodes()), rss_bytes()))
    finally:
        svc.stop()
    return out


def profile_handle(n: int = 20000) -> None:
    """cProfile of `Aggregator.handle_sample` (the processing thread's per-sample work) on n robot samples of
    20 robots with open episodes, no Zenoh."""
    import cProfile
    import io
    import pstats

    from socnav_stream.aggregator.core import Aggregator
    from socnav_stream.wire import Environment, EpisodeControl, Task, encode

    with tempfile.TemporaryDirectory(prefix="socnav-ingest-prof-") as root:
        agg = Aggregator(root, lambda k, v: None, rules=Rules(rate_limit=1e9, idle_timeout=60))
        names = [f"p{i:02d}" for i in range(ROBOTS)]
        for name in names:
            agg.handle_sample(f"socnav/{FLEET}/{name}/env", encode(Environment(t=1.0, walls=[(0.0, 0.0, 1.0, 0.0)])))
            agg.handle_sample(f"socnav/{FLEET}/{name}/task", encode(Task(t=1.0, task_id="t", x=1.0, y=1.0)))
            agg.handle_sample(f"socnav/{FLEET}/{name}/episode", encode(EpisodeControl(t=1.0, action="start")))
        payloads = [(f"socnav/{FLEET}/{names[k % ROBOTS]}/robot",
                     (ROBOT_FMT % (2.0 + 0.01 * (k // ROBOTS), k // ROBOTS, 0.001 * k, 0.5, 0.0)).encode())
                    for k in range(n)]
        t0 = time.perf_counter()
        for key, payload in payloads[: n // 2]:
            agg.handle_sample(key, payload)
        plain = (time.perf_counter() - t0) / (n // 2)
        prof = cProfile.Profile()
        prof.enable()
        for key, payload in payloads[n // 2:]:
            agg.handle_sample(key, payload)
        prof.disable()
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(14)
    text = out.getvalue()
    site = str(Path(pstats.__file__).resolve().parent) + "/"
    print(f"Aggregator.handle_sample without Zenoh: {1e6 * plain:.1f} us per robot sample "
          f"(= {1 / plain:.0f} samples/s on one thread); cProfile of {n - n // 2} more, top 14 by own time:")
    print(text[text.find("ncalls"):].rstrip().replace(str(BENCH.parent) + "/", "").replace(site, ""))


def _core_setup(root: str, names: list[str]) -> Any:
    from socnav_stream.aggregator.core import Aggregator
    from socnav_stream.wire import Environment, EpisodeControl, Task, encode

    agg = Aggregator(root, lambda k, v: None, rules=Rules(rate_limit=1e9, idle_timeout=60))
    for name in names:
        agg.handle_sample(f"socnav/{FLEET}/{name}/env", encode(Environment(t=1.0, walls=[(0.0, 0.0, 1.0, 0.0)])))
        agg.handle_sample(f"socnav/{FLEET}/{name}/task", encode(Task(t=1.0, task_id="t", x=1.0, y=1.0)))
        agg.handle_sample(f"socnav/{FLEET}/{name}/episode", encode(EpisodeControl(t=1.0, action="start")))
    return agg


def core_samples(n: int, humans: bool, first: int = 0) -> list[tuple[str, bytes]]:
    """(key, payload) of n samples over ROBOTS robots, as the publisher formats them: robot samples only, or
    alternating humans (5 people) and robot samples (one 10 Hz tick = 1 robot + 1 humans sample)."""
    out = []
    for k in range(first, first + n):
        tick, name = (k // 2, f"p{(k // 2) % ROBOTS:02d}") if humans else (k, f"p{k % ROBOTS:02d}")
        i = tick // ROBOTS
        t = 2.0 + 0.01 * i
        if humans and k % 2 == 0:
            people = ",".join(f'{{"id":{j},"x":{1.0 + j:.3f},"y":{0.01 * (i % 300):.3f},"angle":0.0}}'
                              for j in range(5))
            out.append((f"socnav/{FLEET}/{name}/humans", (HUMANS_FMT % (t - 0.005, i, people)).encode()))
        else:
            out.append((f"socnav/{FLEET}/{name}/robot", (ROBOT_FMT % (t, i, 0.001 * i, 0.5, 0.0)).encode()))
    return out


def core_cost(n: int = 20000, repeats: int = 5) -> dict[str, float]:
    """Best-of-`repeats` CPU µs (this thread's CPU time, so other load on the machine counts less) per sample
    of `Aggregator.handle_sample` (no Zenoh, archiving on) over n samples
    of 20 robots with open episodes: robot samples only, and robot + humans (5 people) alternating."""
    out: dict[str, float] = {}
    names = [f"p{i:02d}" for i in range(ROBOTS)]
    for label, humans in (("robot", False), ("robot+humans", True)):
        best = float("inf")
        with tempfile.TemporaryDirectory(prefix="socnav-ingest-core-") as root:
            agg = _core_setup(root, names)
            for r in range(repeats + 1):
                batch = core_samples(n, humans, first=r * n)
                gc.collect()
                t0 = time.thread_time()
                for key, payload in batch:
                    agg.handle_sample(key, payload)
                dt = (time.thread_time() - t0) / n
                if r:  # the first round warms up
                    best = min(best, dt)
            assert agg.counters["rejected"] == 0, agg.counters
        out[label] = 1e6 * best
    return out


def service_cost(n: int = 20000, repeats: int = 5, batch: int = 256) -> float:
    """Best-of-`repeats` CPU µs per robot sample of the aggregator service's processing thread without Zenoh:
    `Inbound` items as its callback makes them (with the producers' order attachment), handed to
    `AggregatorService.handle_batch` in batches of `batch` (CausalOrder, control hold, core, latched check), each
    followed by `tick` as the processing thread runs it (flushes, sweeps, provisional frame deltas: the bench's
    robot clock runs at 100 Hz, so each episode sends a delta of 1000 frames per 10 s of episode time)."""
    from socnav_stream.bus.service import Inbound
    from socnav_stream.testing import MemorySession

    names = [f"p{i:02d}" for i in range(ROBOTS)]
    instances = {name: bytes([i + 1]) * 8 for i, name in enumerate(names)}
    order = dict.fromkeys(names, 0)
    best = float("inf")
    with tempfile.TemporaryDirectory(prefix="socnav-ingest-svc-") as root:
        svc = AggregatorService(MemorySession(), root, rules=Rules(rate_limit=1e9, idle_timeout=600))

        def items(pairs: list[tuple[str, bytes]], kind: str = "sample") -> list[Any]:
            out = []
            for key, payload in pairs:
                name = key.split("/")[2]
                att = (instances[name], order[name])
                out.append(Inbound(kind, key, payload, time.monotonic(), time.time_ns(), att))
                order[name] += 1
            return out

        from socnav_stream.wire import Environment, EpisodeControl, Task, encode

        opening = []
        for name in names:
            opening += [(f"socnav/{FLEET}/{name}/env", encode(Environment(t=1.0, walls=[(0.0, 0.0, 1.0, 0.0)]))),
                        (f"socnav/{FLEET}/{name}/task", encode(Task(t=1.0, task_id="t", x=1.0, y=1.0))),
                        (f"socnav/{FLEET}/{name}/episode", encode(EpisodeControl(t=1.0, action="start")))]
        svc.handle_batch(items(opening, "control"))
        time.sleep(svc._order.settle + 0.1)  # new producers are buffered `settle` s before their first release
        svc.handle_batch([])
        for r in range(repeats + 1):
            todo = items(core_samples(n, False, first=r * n))
            gc.collect()
            t0 = time.thread_time()
            for k in range(0, n, batch):
                svc.handle_batch(todo[k:k + batch])
                svc.core._last_sweep = float("-inf")  # sweep at every tick: every due delta inside the timing
                svc.tick(time.monotonic())
            dt = (time.thread_time() - t0) / n
            if r:
                best = min(best, dt)
        assert svc.core.counters["rejected"] == 0 and not svc._order.waiting(), svc.core.counters
        assert svc.core.counters["samples"] >= (repeats + 1) * n, svc.core.counters
    return 1e6 * best


def builder_bytes_per_tick(ticks: int = 6000) -> float:
    """Python heap bytes (tracemalloc) an `EpisodeBuilder` holds per 10 Hz tick of one robot sample and one
    humans sample with 5 people, decoded as the aggregator decodes them (no Zenoh, no archive)."""
    import tracemalloc

    from socnav_stream.aggregator.assembly import EpisodeBuilder
    from socnav_stream.wire import codec
    from socnav_stream.wire.messages import STREAM_MODELS

    dec = getattr(codec, "decode_stream", None)
    samples = [(k, p) for k, p in core_samples(2 * ROBOTS * ticks, True) if k.split("/")[2] == "p00"]  # one robot
    msgs = []
    for key, payload in samples:
        stream = key.rsplit("/", 1)[1]
        msgs.append((stream, dec(stream, payload) if dec else decode(STREAM_MODELS[stream], payload)))
    gc.collect()
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    b = EpisodeBuilder(FLEET, "m", "e", Rules())
    for stream, msg in msgs:
        b.add(stream, msg)
    del msgs  # only what the builder keeps
    gc.collect()
    held = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert b.counts.get("robot") == b.counts.get("humans") == len(samples) // 2, b.counts
    return held / (len(samples) // 2)


def publisher_cost(session: Any, endpoint: str, names: list[str], duration: float, root: Path,
                   rounds: int = 2) -> None:
    """Unpaced ingest with plain vs `zenoh.ext` advanced publishers (cache, miss detection, heartbeat,
    publisher detection): raw subscriber and aggregator throughput, best of `rounds` alternating runs."""
    best: dict[tuple[str, str], float] = {}
    for k in range(rounds):
        for advanced in (False, True):
            pub = Publisher(endpoint, advanced=advanced)
            try:
                time.sleep(0.5)
                label = "advanced" if advanced else "plain"
                for kind in ("raw", "aggregator"):
                    r = (run_raw(session, pub, names, None, duration) if kind == "raw" else
                         run_aggregator(session, pub, names, None, duration, root / f"cost-{label}-{k}"))
                    rate = r["received"] / (r["elapsed"] + r["drain"])
                    best[(kind, label)] = max(best.get((kind, label), 0.0), rate)
            finally:
                pub.close()
    rows = []
    for kind in ("raw", "aggregator"):
        plain, adv = best[(kind, "plain")], best[(kind, "advanced")]
        cost = 100 * (1 - adv / plain) if plain else float("nan")
        rows.append((kind, f"{plain:.0f}", f"{adv:.0f}", f"{cost:+.1f} %", "yes" if cost <= 15 else "NO"))
    print(f"advanced vs plain publishers, unpaced {duration:g} s, {len(names)} robots, best of {rounds} "
          "(processed /s over send time + backlog):")
    print()
    print(table(("consumer", "plain publishers /s", "advanced publishers /s", "cost", "<= 15 %"), rows))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3 rates, 2 s steps (< 60 s)")
    parser.add_argument("--profile", action="store_true", help="also cProfile Aggregator.handle_sample offline")
    parser.add_argument("--core", action="store_true",
                        help="only the Zenoh-free core: Aggregator.handle_sample in us per sample (best of 5)")
    parser.add_argument("--rss-only", action="store_true",
                        help="only the RSS phases (robot, then robot + humans with 5 people) and the per-tick figure")
    parser.add_argument("--capacity-only", action="store_true",
                        help="only the unpaced capacity runs (no rate steps, no RSS)")
    parser.add_argument("--profile-live", action="store_true",
                        help="cProfile the aggregator's processing thread (handle_batch) during the timed runs")
    parser.add_argument("--rounds", type=int, default=1,
                        help="capacity runs per consumer, alternating; the best of each is kept (default 1)")
    parser.add_argument("--publisher-cost", action="store_true",
                        help="only compare plain and advanced (zenoh.ext) publishers, unpaced")
    args = parser.parse_args()
    start = time.perf_counter()
    if args.profile_live:
        import cProfile

        global LIVE_PROFILE
        LIVE_PROFILE = cProfile.Profile()
    from importlib.metadata import version

    import pydantic

    for line in machine([("eclipse-zenoh", version("eclipse-zenoh")), ("pydantic", pydantic.__version__),
                         ("mcap", version("mcap"))]):
        print(line)
    log_counts = service_logging()
    if args.core:
        for label, us in core_cost().items():
            print(f"Aggregator.handle_sample without Zenoh, {label}: {us:.2f} CPU us per sample "
                  f"(= {1e6 / us:.0f} samples/s on one thread; best of 5 x 20000)")
        per_tick = builder_bytes_per_tick()
        print(f"EpisodeBuilder heap per 10 Hz tick (1 robot + 1 humans sample with 5 people; tracemalloc): "
              f"{per_tick:.0f} B")
        us = service_cost()
        print(f"AggregatorService.handle_batch + tick without Zenoh (Inbound batches of 256, robot samples): "
              f"{us:.2f} CPU us per sample (= {1e6 / us:.0f} samples/s; best of 5 x 20000)")
        print(f"total wall time {time.perf_counter() - start:.1f} s")
        return 0
    rates = () if args.capacity_only or args.rss_only else RATES_QUICK if args.quick else RATES
    duration = STEP_S_QUICK if args.quick else STEP_S
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    session = open_session(listen=[endpoint])
    names = [f"r{i:02d}" for i in range(ROBOTS)]
    if args.publisher_cost:
        with tempfile.TemporaryDirectory(prefix="socnav-ingest-") as root:
            publisher_cost(session, endpoint, names, duration, Path(root), rounds=max(2, args.rounds))
        session.close()
        print(f"total wall time {time.perf_counter() - start:.1f} s")
        return 0
    # plain publishers: with zenoh.ext advanced ones (their default), every new aggregator of a step would first
    # ingest the earlier steps' samples from the publishers' caches (late-join history); --publisher-cost
    # measures what the advanced publishers cost
    pub = Publisher(endpoint, advanced=False)
    print(f"topology: this process = listening peer on {endpoint} (consumer); 1 publisher process = client "
          f"session, {ROBOTS} Producers (BLOCK, reliable), raw puts of RobotSample JSON (~150 B), round-robin; "
          f"{duration:g} s per step")
    tmp = tempfile.TemporaryDirectory(prefix="socnav-ingest-")
    results: dict[tuple[str, int], dict[str, Any]] = {}
    try:
        time.sleep(1.0)
        # first, while this process's heap is fresh: freed memory from the rate steps would hide growth
        rss = [] if args.capacity_only else rss_test(session, pub, Path(tmp.name) / "rss",
                                                     humans=args.rss_only or not args.quick)
        for rate in rates:
            results[("raw", rate)] = run_raw(session, pub, names, rate, duration)
            results[("aggregator", rate)] = run_aggregator(session, pub, names, rate, duration,
                                                           Path(tmp.name) / f"agg-{rate}")
            r, a = results[("raw", rate)], results[("aggregator", rate)]
            print(f"  {rate:>6}/s: raw {r['received']}/{r['sent']}, aggregator {a['received']}/{a['sent']} "
                  f"(dropped {a['dropped']}); log records so far {log_counts}", flush=True)
        capacity: dict[str, dict[str, Any]] = {}
        runs = {"raw": lambda: run_raw(session, pub, names, None, duration),
                "raw, decode_stream": lambda: run_raw_fast(session, pub, names, None, duration),
                "raw, queued (the service's hand-off)": lambda: run_queued(session, pub, names, None, duration),
                "raw, Zenoh FIFO channel drained by a thread": lambda: run_channel(session, pub, names, None, duration),
                "aggregator": lambda k: run_aggregator(session, pub, names, None, duration,
                                                       Path(tmp.name) / f"agg-max-{k}")}
        for k in range(0 if args.rss_only else max(1, args.rounds)):
            for kind, run in runs.items():
                r = run(k) if kind == "aggregator" else run()
                if r is None:
                    continue
                rate = r["received"] / (r["elapsed"] + r["drain"])
                old = capacity.get(kind)
                if old is None or rate > old["received"] / (old["elapsed"] + old["drain"]):
                    capacity[kind] = r
    finally:
        pub.close()
        session.close()
        tmp.cleanup()

    if rates:
        print()
        rows = []
        best = {"raw": 0, "aggregator": 0}
        for (kind, rate), r in results.items():
            ok = sustained(r, rate, duration)
            if ok:
                best[kind] = max(best[kind], rate)
            rows.append((kind, rate, r["sent"], f"{r['sent'] / r['elapsed']:.0f}", r["received"],
                         f"{100 * r['received'] / max(1, r['sent']):.2f} %", r["dropped"], r.get("lost", "-"),
                         r["depth"] if kind == "aggregator" else "-", f"{r['drain']:.2f}", "yes" if ok else "no"))
        rows.sort(key=lambda row: (row[0] != "raw", row[1]))
        print(table(("consumer", "target /s", "sent", "achieved send /s", "processed", "processed/sent",
                     "queue drops", "seq gaps", "max queue depth", "backlog after last send (s)", "sustained"), rows))
        print()
        print("per rate, aggregator vs raw (processed/sent):")
        for rate in rates:
            r, a = results[("raw", rate)], results[("aggregator", rate)]
            print(f"  {rate:>6}/s: raw {100 * r['received'] / max(1, r['sent']):.2f} %, aggregator "
                  f"{100 * a['received'] / max(1, a['sent']):.2f} %")
        top = max(rates)
        for kind in ("raw", "aggregator"):
            above = " (the highest rate tried; the limit may be higher)" if best[kind] == top else ""
            print(f"{kind}: sustained without loss up to {best[kind]} samples/s{above}")
        ratio = 100 * best["aggregator"] / best["raw"] if best["raw"] else float("nan")
        verdict = "meets" if ratio >= RATIO_TARGET else "does NOT meet"
        bound = " (an upper bound: raw was not pushed to its limit)" if best["raw"] == top else ""
        print(f"aggregator/raw sustained rate: {ratio:.0f} %{bound}: {verdict} the >= {RATIO_TARGET:g} % target")
        print()
    if capacity:
        rounds = f", best of {args.rounds} alternating runs each" if args.rounds > 1 else ""
        print(f"capacity: the publisher unpaced for {duration:g} s{rounds} (BLOCK congestion control: a slow consumer "
              "slows it):")
        print()
        crows = []
        for kind, r in capacity.items():
            busy = r["elapsed"] + r["drain"]
            crows.append((kind, r["sent"], f"{r['sent'] / r['elapsed']:.0f}", r["received"],
                          f"{100 * r['received'] / max(1, r['sent']):.2f} %", r["dropped"],
                          r["depth"] if kind != "raw" else "-", f"{r['drain']:.2f}", f"{r['received'] / busy:.0f}"))
        print(table(("consumer", "sent", "achieved send /s", "processed", "processed/sent", "queue drops",
                     "max queue depth", "backlog after last send (s)", "processed /s (send time + backlog)"), crows))
        def per_s(kind: str) -> float:
            r = capacity[kind]
            return r["received"] / (r["elapsed"] + r["drain"])

        for ref in ("raw", "raw, decode_stream"):
            if ref not in capacity:
                continue
            cap_ratio = 100 * per_s("aggregator") / max(1e-9, per_s(ref))
            verdict = "meets" if cap_ratio >= RATIO_TARGET else "does NOT meet"
            what = "" if ref == "raw" else " (raw validating with the aggregator's decoder)"
            print(f"aggregator/{ref} processing rate, unpaced{what}: {cap_ratio:.0f} %: {verdict} the >= "
                  f"{RATIO_TARGET:g} % target")
    print(f"log records (CLI format, INFO, written to /dev/null): {log_counts}")
    print()
    if rss:
        print("aggregator RSS (VmRSS of this process; the aggregator, its session and nothing else running):")
        print()
        base = rss[0][2]
        rrows = []
        prev = base
        for label, n_open, value in rss:
            if n_open < 0:
                rrows.append((label, "", "", "", ""))
                continue
            rrows.append((label, n_open, f"{value / 2**20:.1f}", f"{(value - base) / 2**20:+.1f}",
                          f"{(value - prev) / RSS_EPISODES / 1024:.0f}" if value != base and "+" in label else ""))
            prev = value
        print(table(("state", "open episodes", "RSS (MiB)", "vs 0 open (MiB)", "KiB per added episode"), rrows))
        by = {label: value for label, _, value in rss}
        human_phase = next((v for k, v in by.items() if "humans" in k), None)
        robot_phase = next((v for k, v in by.items() if "robot samples only" in k), None)
        if human_phase is not None and robot_phase is not None:
            # each episode of the robot + humans phase received RSS_SAMPLES ticks of 1 robot + 1 humans sample
            per_tick = (human_phase - robot_phase) / (RSS_EPISODES * RSS_SAMPLES)
            verdict = "meets" if per_tick <= TICK_TARGET else "does NOT meet"
            print(f"open-episode memory per 10 Hz tick (1 robot + 1 humans sample with 5 people): "
                  f"{per_tick:.0f} B ({verdict} the <= {TICK_TARGET} B target)")
    if args.profile:
        print()
        profile_handle()
    if LIVE_PROFILE is not None:
        import io
        import pstats

        out = io.StringIO()
        pstats.Stats(LIVE_PROFILE, stream=out).sort_stats("tottime").print_stats(25)
        text = out.getvalue()
        print()
        print("cProfile of the aggregator's processing thread (handle_batch) during the timed runs, top 25 by own "
              "time (the Zenoh callback thread's enqueue is not in it):")
        print(text[text.find("ncalls"):].rstrip().replace(str(BENCH.parent) + "/", ""))
    print(f"total wall time {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
