"""Benchmark: a simulated robot fleet through a router to sharded aggregators and workers (`python bench/fleet.py`).

Every component is a separate process on this machine, talking over 127.0.0.1 only (a fresh set per step):
  * router: `python -m socnav_stream.cli router --listen tcp/127.0.0.1:PORT`;
  * K=2 aggregators: `... aggregator --archive TMP --keys 'socnav/benchF<k>/**' --id agg<k> --connect ...
    --rate-limit 100000 --idle-timeout 30` (robot i belongs to fleet benchF<i % K>);
  * K=2 workers: `... worker --shard k/K --id w<k> --connect ...` (the bundled SN26 demo model and table);
  * P=2 producer processes (`bench/_fleet_producer.py`), each driving N/P robots with
    `socnav_stream.producer.Producer` on a client session at real time, 10 Hz: per robot per tick `humans`,
    `objects`, `robot` from its current pre-simulated episode (`socnav_stream.sim.scenario.run_episode`),
    `environment` + `task` + `start` at an episode's start and `end(<outcome>)` after its last frame;
    ticks follow a monotonic schedule and the lateness of every tick is recorded;
  * a collector (this process, client session): `socnav/*/*/episodes/*/closed`, `.../score` and the
    services' `socnav/@svc/*/*/status`.
Each robot starts inside an episode drawn as in a fleet that has been running (probability proportional
to length, uniform position), and every step sends for a warm-up and then a measured window, so most
episodes closing in the window are complete ones. Per step of N robots: samples sent (producer counts) and
received by the aggregators (status counters["samples"]), lost / queue_dropped / throttled, peak queue
depth, how long the aggregators took to catch up after the last send, producer schedule lateness (whole
run); episodes closed in the window vs scored, scoring lag (score.scored_at - score.closed_at, both wall
clock on this machine) and CPU per process from /proc (window only).
Also: the aggregators' processing rate inside the window (status counters), the episode's last robot
sample -> closed_at and -> scored_at, CPU per process and per thread, and other processes using the CPU
(a step that shared the machine is flagged NOT QUIET).
A step is *sustained* when the producers offered >= 99 % of the target rate, >= 99.9 % of the samples
sent were received, nothing was lost, dropped or throttled, the aggregators processed >= 98 % of the
per-tick rate (humans + objects + robot) inside the window (their queue was not growing), and they had
caught up within DRAIN_OK_S of the last send (status messages come once a second).
"""

from __future__ import annotations

import argparse
import datetime
import importlib.metadata
import json
import os
import pickle
import platform
import re
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

ROBOTS = (10, 25, 50, 100, 200, 300, 350, 400, 500)
ROBOTS_QUICK = (10, 50, 100)
STEP_S, STEP_S_QUICK = 25.0, 10.0  # measured window
WARMUP_S, WARMUP_S_QUICK = 30.0, 6.0  # sending before the window: most episodes closing in it are complete
EPISODES, EPISODES_QUICK = 48, 24  # pre-simulated pool (robots cycle through it)
RATE_HZ = 10.0
K = 2  # aggregators = workers = fleets
P = 2  # producer processes
SEED = 2026
SETTLE_S = 1.5  # after every producer is declared, before tick 0 (subscriptions reach the router)
OFFERED_MIN, RECEIVED_MIN, DRAIN_OK_S = 0.99, 0.999, 2.0
PACE_MIN = 0.98  # aggregators' processing rate inside the window / the per-tick rate sent (below: queue grows)
DRAIN_MAX_S, SCORE_WAIT_S = 30.0, 30.0
CHILD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
CLK_TCK = os.sysconf("SC_CLK_TCK")
NATURAL = ("success", "timeout")  # episode end reasons sent by the producers (anything else: a service closed it)
_REASON = re.compile(rb'"reason":"([^"]*)"')
_CLOSED_AT = re.compile(rb'"closed_at":([-0-9.eE+]+)')
_T_END = re.compile(rb'"t_end":([-0-9.eE+]+)')
_FRAMES = re.compile(rb'"frames":([0-9]+)')

_children: list[subprocess.Popen[Any]] = []
KEEP = False  # --keep: leave the logs and archives in the work directory


# ----------------------------------------------------------------------------- processes and /proc

def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def spawn(cmd: list[str], log: Path | None, *, pipes: bool = False) -> subprocess.Popen[Any]:
    """A child in its own process group (Ctrl-C reaches only this script, which then stops them in order)."""
    env = {**os.environ, **CHILD_ENV}
    stderr = open(log, "w") if log is not None else subprocess.DEVNULL
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stderr=stderr, process_group=0, text=True,
                            stdin=subprocess.PIPE if pipes else subprocess.DEVNULL,
                            stdout=subprocess.PIPE if pipes else subprocess.DEVNULL)
    if log is not None:
        stderr.close()
    _children.append(proc)
    return proc


def stop(procs: list[subprocess.Popen[Any]], grace: float = 10.0, wait_first: float = 0.0) -> None:
    """SIGINT (the services close cleanly on it), then SIGKILL whatever is left after `grace` seconds.
    With `wait_first`, give them that long to exit on their own before the SIGINT."""
    deadline = time.monotonic() + wait_first
    for p in procs:
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
    for p in procs:
        if p.poll() is None:
            try:
                p.send_signal(signal.SIGINT)
            except ProcessLookupError:
                pass
    deadline = time.monotonic() + grace
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
    for p in procs:
        if p in _children:
            _children.remove(p)


def stop_all() -> None:
    stop(list(_children), grace=5.0)


def wait_port(port: int, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise RuntimeError(f"router did not listen on port {port} within {timeout:.0f} s")


def proc_ticks(pid: int | str) -> int:
    """utime + stime of a process (all its threads) or of one thread (`pid/task/tid`), in clock ticks."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])


def thread_ticks(pid: int) -> dict[int, tuple[str, int]]:
    out = {}
    for d in Path(f"/proc/{pid}/task").iterdir():
        try:
            out[int(d.name)] = ((d / "comm").read_text().strip(), proc_ticks(f"{pid}/task/{d.name}"))
        except (OSError, IndexError, ValueError):
            pass
    return out


def system_ticks() -> tuple[int, int]:
    """(busy, total) jiffies of all CPUs from /proc/stat."""
    v = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = v[3] + (v[4] if len(v) > 4 else 0)
    total = sum(v[:8])
    return total - idle, total


@dataclass
class Member:
    name: str
    kind: str  # router, aggregator, worker, producer, collector
    pid: int
    proc: subprocess.Popen[Any] | None = None


@dataclass
class CpuSnap:
    t: float
    procs: dict[str, int]
    threads: dict[str, dict[int, tuple[str, int]]]
    system: tuple[int, int]
    others: dict[int, int]  # every other process on the machine: pid -> ticks


def all_pids() -> list[int]:
    return [int(d.name) for d in Path("/proc").iterdir() if d.name.isdigit()]


def cmdline(pid: int) -> str:
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        return raw or "[" + Path(f"/proc/{pid}/comm").read_text().strip() + "]"
    except OSError:
        return "?"


def cpu_snapshot(members: list[Member]) -> CpuSnap:
    procs, threads, others = {}, {}, {}
    ours = {m.pid for m in members}
    for m in members:
        try:
            procs[m.name] = proc_ticks(m.pid)
            threads[m.name] = thread_ticks(m.pid)
        except (OSError, IndexError):
            pass
    for pid in all_pids():
        if pid not in ours:
            try:
                others[pid] = proc_ticks(pid)
            except (OSError, IndexError):
                pass
    return CpuSnap(time.monotonic(), procs, threads, system_ticks(), others)


def other_use(a: CpuSnap, b: CpuSnap, min_pct: float = 3.0) -> list[tuple[str, float]]:
    """Processes that are not part of the benchmark and used >= min_pct of a core between the snapshots."""
    dt = max(b.t - a.t, 1e-9)
    out = [(cmdline(pid), (t - a.others.get(pid, 0)) / CLK_TCK / dt * 100) for pid, t in b.others.items()]
    return sorted([o for o in out if o[1] >= min_pct], key=lambda o: -o[1])


def foreign_benchmarks() -> list[str]:
    """Other benchmark scripts running right now (they would distort this one on a small machine)."""
    me = os.getpid()
    mine = {p.pid for p in _children}
    found = []
    for pid in all_pids():
        if pid != me and pid not in mine:
            cmd = cmdline(pid)
            if "bench/" in cmd and "_fleet_producer" not in cmd and "bench/fleet.py" not in cmd:
                found.append(f"{pid}: {cmd[:100]}")
    return found


def cpu_use(a: CpuSnap, b: CpuSnap) -> tuple[dict[str, float], dict[str, list[tuple[str, float]]], float]:
    """Per process % of one core, per process its 3 hottest threads (name, % of one core), machine busy % of all
    cores together."""
    dt = max(b.t - a.t, 1e-9)
    per = {n: (b.procs[n] - a.procs[n]) / CLK_TCK / dt * 100 for n in b.procs if n in a.procs}
    hot = {}
    for n, ths in b.threads.items():
        use = []
        for tid, (comm, ticks) in ths.items():
            before = a.threads.get(n, {}).get(tid)
            use.append((comm, (ticks - (before[1] if before else 0)) / CLK_TCK / dt * 100))
        hot[n] = sorted(use, key=lambda u: -u[1])[:3] or [("-", 0.0)]
    busy = (b.system[0] - a.system[0]) / max(b.system[1] - a.system[1], 1) * 100 * (os.cpu_count() or 1)
    return per, hot, busy


# ----------------------------------------------------------------------------- collector

@dataclass
class Collector:
    """Client session of this process: episode announcements, scores and service status."""

    endpoint: str
    closed: list[tuple[str, str, float, float, int]] = field(default_factory=list)  # key, reason, closed_at,
    # t_end (the last robot sample's time: its scheduled wall-clock time), frames
    scores: list[Any] = field(default_factory=list)
    status: dict[str, Any] = field(default_factory=dict)  # latest per service id
    status_rx: dict[str, float] = field(default_factory=dict)
    peak_depth: dict[str, int] = field(default_factory=dict)
    history: list[tuple[str, float, int, int]] = field(default_factory=list)  # id, t, queue depth, samples

    def __post_init__(self) -> None:
        from socnav_stream.bus import open_session
        from socnav_stream.wire import keys

        self._lock = threading.Lock()
        self.session = open_session(mode="client", connect=[self.endpoint])
        self._subs = [self.session.declare_subscriber(keys.ALL_CLOSED, self._on_closed),
                      self.session.declare_subscriber(keys.ALL_SCORES, self._on_score),
                      self.session.declare_subscriber(keys.ALL_STATUS, self._on_status)]

    def _on_closed(self, sample: Any) -> None:
        payload = sample.payload.to_bytes()  # no full parse: the trajectory is inline (100s of kB)
        m, c, e, f = (_REASON.search(payload), _CLOSED_AT.search(payload), _T_END.search(payload),
                      _FRAMES.search(payload))
        with self._lock:
            self.closed.append((str(sample.key_expr), m.group(1).decode() if m else "?",
                                float(c.group(1)) if c else 0.0, float(e.group(1)) if e else 0.0,
                                int(f.group(1)) if f else 0))

    def _on_score(self, sample: Any) -> None:
        from socnav_stream.wire.codec import decode
        from socnav_stream.wire.messages import ScoreResult

        res = decode(ScoreResult, sample.payload.to_bytes(), 8 << 20)
        with self._lock:
            self.scores.append(res)

    def _on_status(self, sample: Any) -> None:
        from socnav_stream.wire.codec import decode
        from socnav_stream.wire.messages import ServiceStatus

        st = decode(ServiceStatus, sample.payload.to_bytes())
        with self._lock:
            self.status[st.id] = st
            self.status_rx[st.id] = time.time()
            self.peak_depth[st.id] = max(self.peak_depth.get(st.id, 0), st.queue_depth)
            self.history.append((st.id, st.t, st.queue_depth, st.counters.get("samples", 0)))

    def snapshot(self) -> tuple[dict[str, Any], dict[str, float]]:
        with self._lock:
            return dict(self.status), dict(self.status_rx)

    def wait_status(self, ids: set[str], timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if ids <= set(self.snapshot()[0]):
                return
            time.sleep(0.1)
        raise RuntimeError(f"no status from {sorted(ids - set(self.snapshot()[0]))} within {timeout:.0f} s")

    def reset_peaks(self) -> None:
        with self._lock:
            self.peak_depth = {k: v.queue_depth for k, v in self.status.items()}

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self.session.close()


# ----------------------------------------------------------------------------- episodes

def simulate_pool(n: int) -> tuple[list[dict[str, Any]], float]:
    from socnav_stream.context import demo_table
    from socnav_stream.sim.scenario import Scenario, run_episode

    contexts = sorted(demo_table().rows)
    t0 = time.perf_counter()
    pool = [run_episode(Scenario.from_seed(SEED * 1000 + i, contexts=contexts)) for i in range(n)]
    return pool, time.perf_counter() - t0


# ----------------------------------------------------------------------------- one step

def pct(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    s = sorted(xs)
    pos = (len(s) - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "socnav_stream.cli", *args]


def run_step(n: int, warmup: float, duration: float, episodes_file: Path, work: Path) -> dict[str, Any]:
    """Producers send for warmup + duration seconds; CPU, scoring lag and closed/scored count over the last
    `duration` seconds (the measured window); samples sent/received, loss and queue peaks over the whole run."""
    step_dir = work / f"n{n}"
    step_dir.mkdir()
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    members: list[Member] = []
    services: list[subprocess.Popen[Any]] = []
    producers: list[subprocess.Popen[Any]] = []
    collector: Collector | None = None
    phase = {"start": time.monotonic()}
    try:
        router = spawn(_cli("router", "--listen", ep), step_dir / "router.log")
        services.append(router)
        members.append(Member("router", "router", router.pid, router))
        wait_port(port)
        collector = Collector(ep)
        members.append(Member("collector", "collector", os.getpid()))
        for k in range(K):
            p = spawn(_cli("aggregator", "--archive", str(step_dir / "archive"), "--keys", f"socnav/benchF{k}/**",
                           "--id", f"agg{k}", "--connect", ep, "--rate-limit", "100000", "--idle-timeout", "30"),
                      step_dir / f"agg{k}.log")
            services.append(p)
            members.append(Member(f"agg{k}", "aggregator", p.pid, p))
        for k in range(K):
            p = spawn(_cli("worker", "--shard", f"{k}/{K}", "--id", f"w{k}", "--connect", ep), step_dir / f"w{k}.log")
            services.append(p)
            members.append(Member(f"w{k}", "worker", p.pid, p))
        collector.wait_status({*(f"agg{k}" for k in range(K)), *(f"w{k}" for k in range(K))}, timeout=120)

        bounds = [round(n * j / P) for j in range(P + 1)]
        for j in range(P):
            p = spawn([sys.executable, str(BENCH / "_fleet_producer.py"), "--connect", ep, "--episodes",
                       str(episodes_file), "--robots", f"{bounds[j]}:{bounds[j + 1]}", "--fleets", str(K),
                       "--rate", str(RATE_HZ), "--seed", str(SEED)], step_dir / f"prod{j}.log", pipes=True)
            producers.append(p)
            members.append(Member(f"prod{j}", "producer", p.pid, p))
        for j, p in enumerate(producers):
            line = p.stdout.readline().strip() if p.stdout else ""
            if line != "ready":
                raise RuntimeError(f"producer {j} did not start (see {step_dir}/prod{j}.log): {line!r}")
        time.sleep(SETTLE_S)
        phase["ready"] = time.monotonic()

        t0 = time.monotonic() + 0.5
        for p in producers:
            assert p.stdin is not None
            p.stdin.write(f"go {t0!r} {warmup + duration!r}\n")
            p.stdin.flush()
        collector.reset_peaks()
        time.sleep(max(0.0, t0 + warmup - time.monotonic()))
        window_wall = time.time()
        cpu_a = cpu_snapshot(members)
        time.sleep(max(0.0, t0 + warmup + duration - time.monotonic()))
        cpu_b = cpu_snapshot(members)
        window_end_wall = time.time()
        results = []
        for j, p in enumerate(producers):
            line = p.stdout.readline() if p.stdout else ""
            if not line.startswith("result "):
                raise RuntimeError(f"producer {j} gave no result (see {step_dir}/prod{j}.log): {line!r}")
            results.append(json.loads(line.split(" ", 1)[1]))
        send_end = t0 + max(r["elapsed_s"] for r in results)
        send_end_wall = time.time() - (time.monotonic() - send_end)
        sent = sum(r["sent"] for r in results)

        # the aggregators have caught up when a status published after the last send shows every sample
        agg_ids = [f"agg{k}" for k in range(K)]
        drain_s = float("nan")
        deadline = time.monotonic() + DRAIN_MAX_S
        while time.monotonic() < deadline:
            st, _ = collector.snapshot()
            fresh = [st[a] for a in agg_ids if a in st and st[a].t >= send_end_wall]
            if len(fresh) == K and sum(s.counters.get("samples", 0) for s in fresh) >= sent and \
                    all(s.queue_depth == 0 for s in fresh):
                drain_s = max(0.0, max(s.t for s in fresh) - send_end_wall)
                break
            time.sleep(0.1)
        # every episode the producers ended gets its score (or the wait times out)
        deadline = time.monotonic() + SCORE_WAIT_S
        while time.monotonic() < deadline:
            with collector._lock:
                closed = {c[0].rsplit("/", 1)[0] for c in collector.closed if c[1] in NATURAL}
                scored = {f"socnav/{s.fleet}/{s.robot}/episodes/{s.episode}" for s in collector.scores}
            if closed <= scored:
                break
            time.sleep(0.2)
        phase["drained"] = time.monotonic()
        time.sleep(1.2)  # one more status round after the last score
        st, _ = collector.snapshot()
        with collector._lock:
            closed_list = list(collector.closed)
            scores = list(collector.scores)
            peaks = dict(collector.peak_depth)
            history = list(collector.history)
    finally:
        for p in producers:
            try:
                if p.stdin is not None and p.poll() is None:
                    p.stdin.write("quit\n")
                    p.stdin.close()
            except (BrokenPipeError, OSError):
                pass
        stop(producers, grace=10.0, wait_first=10.0)
        if collector is not None:
            collector.close()
        stop(services[::-1], grace=15.0)
    phase["stopped"] = time.monotonic()
    per, hot, busy = cpu_use(cpu_a, cpu_b)
    others = other_use(cpu_a, cpu_b)
    # aggregator throughput inside the measured window, from the status counters (published once a second)
    processed, depths = 0.0, []
    for k in range(K):
        h = [x for x in history if x[0] == f"agg{k}"]
        inside = [x for x in h if window_wall <= x[1] <= window_end_wall]
        depths += [x[2] for x in inside]
        if len(inside) >= 2:
            processed += (inside[-1][3] - inside[0][3]) / max(inside[-1][1] - inside[0][1], 1e-9)

    warnings = {}
    for log in sorted(step_dir.glob("*.log")):
        text = log.read_text(errors="replace")
        warnings[log.stem] = text.count(" WARNING ") + text.count(" ERROR ") + text.count("Traceback")
    if not KEEP:
        shutil.rmtree(step_dir, ignore_errors=True)

    aggs = [st.get(f"agg{k}") for k in range(K)]
    workers = [st.get(f"w{k}") for k in range(K)]
    ctr = lambda sts, name: sum(s.counters.get(name, 0) for s in sts if s is not None)  # noqa: E731
    closed_nat = [c for c in closed_list if c[1] in NATURAL and c[2] >= window_wall]
    nat_ids = {c[0].rsplit("/", 1)[0] for c in closed_nat}
    sc_nat = [s for s in scores if f"socnav/{s.fleet}/{s.robot}/episodes/{s.episode}" in nat_ids]
    lags = [(s.scored_at - s.closed_at) * 1e3 for s in sc_nat if s.closed_at]
    # the aggregator's part before that: last robot sample (scheduled time) -> closed_at, and the whole chain
    t_end = {c[0].rsplit("/", 1)[0]: c[3] for c in closed_nat if c[3]}
    close_lags = [(c[2] - c[3]) * 1e3 for c in closed_nat if c[3]]
    e2e = [(s.scored_at - t_end[k]) * 1e3 for s in sc_nat
           if (k := f"socnav/{s.fleet}/{s.robot}/episodes/{s.episode}") in t_end]
    per_ep_ms = [s.timings_ms.get("prepare", 0.0) + s.timings_ms.get("score_batch", 0.0) /
                 max(s.timings_ms.get("batch", 1.0), 1.0) for s in sc_nat]
    elapsed = max(r["elapsed_s"] for r in results)
    tick_samples = sum(r["tick_samples"] for r in results)
    target = n * RATE_HZ * 3
    return {
        "robots": n, "warmup_s": warmup, "duration_s": duration, "elapsed_s": elapsed,
        "target_sps": target, "sent": sent, "tick_samples": tick_samples,
        "offered": tick_samples / (target * max(elapsed, warmup + duration)),  # late producers stretch the run
        "sent_sps": sent / elapsed,
        "received": ctr(aggs, "samples"),
        "lost": ctr(aggs, "lost"), "queue_dropped": ctr(aggs, "queue_dropped") + ctr(workers, "queue_dropped"),
        "throttled": ctr(aggs, "throttled"), "rejected": ctr(aggs, "rejected"), "late": ctr(aggs, "late"),
        "peak_queue": max((peaks.get(f"agg{k}", 0) for k in range(K)), default=0),
        "mean_queue": statistics.fmean(depths) if depths else float("nan"), "processed_sps": processed,
        "others": others,
        "peak_worker_queue": max((peaks.get(f"w{k}", 0) for k in range(K)), default=0),
        "drain_s": drain_s,
        "late_p99_ms": max(r["late_p99_ms"] for r in results), "late_max_ms": max(r["late_max_ms"] for r in results),
        "ticks_late": sum(r["ticks_late"] for r in results),
        "ticks_missing": sum(r["ticks_planned"] - r["ticks_done"] for r in results),
        "prod_busy": max(r["busy_frac"] for r in results), "prod_errors": sum(r["errors"] for r in results),
        "closed": len(closed_nat), "closed_all": len(closed_list),
        "closed_other": sum(1 for c in closed_list if c[1] not in NATURAL),
        "scored": len(sc_nat), "failed": sum(1 for s in sc_nat if s.error),
        "close_p50_ms": pct(close_lags, 50), "close_p99_ms": pct(close_lags, 99),
        "e2e_p99_ms": pct(e2e, 99), "e2e_max_ms": max(e2e, default=float("nan")),
        "lag_p50_ms": pct(lags, 50), "lag_p99_ms": pct(lags, 99), "lag_max_ms": max(lags, default=float("nan")),
        "score_ms_mean": statistics.fmean(per_ep_ms) if per_ep_ms else float("nan"),
        "steps_mean": statistics.fmean([s.steps for s in sc_nat]) if sc_nat else float("nan"),
        "frames_mean": statistics.fmean([c[4] for c in closed_nat]) if closed_nat else float("nan"),
        "batch_max": max((int(s.timings_ms.get("batch", 1)) for s in sc_nat), default=0),
        "cpu": per, "hot": hot, "busy": busy, "warnings": warnings,
        "setup_s": phase["ready"] - phase["start"], "wait_s": phase["drained"] - send_end,
        "teardown_s": phase["stopped"] - phase["drained"],
    }


def verdict_of(r: dict[str, Any]) -> list[str]:
    """Why a step is not sustained (empty: it is)."""
    why = []
    if r["offered"] < OFFERED_MIN:
        why.append(f"producers offered {r['offered']:.1%} of the target")
    if r["received"] < RECEIVED_MIN * r["sent"]:
        why.append(f"received {r['received'] / max(r['sent'], 1):.2%}")
    for name in ("lost", "queue_dropped", "throttled"):
        if r[name]:
            why.append(f"{name} {r[name]}")
    tick_sps = r["tick_samples"] / r["elapsed_s"]  # humans + objects + robot: the steady part of what is sent
    if r["processed_sps"] < PACE_MIN * tick_sps:
        why.append(f"aggregators processed {r['processed_sps'] / tick_sps:.1%} of the per-tick rate in the window")
    if not r["drain_s"] <= DRAIN_OK_S:
        why.append("aggregators not caught up after " + (f"{r['drain_s']:.1f} s" if r["drain_s"] == r["drain_s"]
                                                         else f"{DRAIN_MAX_S:.0f} s"))
    return why


# ----------------------------------------------------------------------------- output

def table(header: list[str], rows: list[list[object]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _f(v: float, fmt: str = ".0f") -> str:
    return "-" if v != v else format(v, fmt)


def machine(pool_info: str) -> list[str]:
    cpu = "unknown"
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            cpu = line.split(":", 1)[1].strip()
            break
    vers = []
    for pkg in ("eclipse-zenoh", "pydantic", "numpy", "onnxruntime"):
        try:
            vers.append(f"{pkg} {importlib.metadata.version(pkg)}")
        except importlib.metadata.PackageNotFoundError:
            pass
    return [
        f"date: {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}",
        f"machine: nproc={os.cpu_count()}, CPU: {cpu}, {platform.system()} {platform.machine()}, "
        f"load average {' / '.join(f'{v:.2f}' for v in os.getloadavg())}",
        f"python {platform.python_version()}, " + ", ".join(vers),
        pool_info,
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help=f"robots {ROBOTS_QUICK}, {STEP_S_QUICK:.0f} s per step")
    ap.add_argument("--robots", help="comma-separated fleet sizes, e.g. 10,25,50")
    ap.add_argument("--duration", type=float, help="measured window per step in seconds")
    ap.add_argument("--warmup", type=float, help="seconds of sending before the measured window")
    ap.add_argument("--keep", action="store_true", help="keep the work directory (service logs, archives)")
    args = ap.parse_args()
    global KEEP
    KEEP = args.keep
    sizes = tuple(int(v) for v in args.robots.split(",")) if args.robots else (ROBOTS_QUICK if args.quick else ROBOTS)
    duration = args.duration or (STEP_S_QUICK if args.quick else STEP_S)
    warmup = args.warmup if args.warmup is not None else (WARMUP_S_QUICK if args.quick else WARMUP_S)

    interrupted = []

    def on_signal(*_: object) -> None:
        if not interrupted:  # the first Ctrl-C / SIGTERM stops the run; more do not interrupt the clean-up
            interrupted.append(True)
            raise KeyboardInterrupt

    signal.signal(signal.SIGINT, on_signal)  # also when started with SIGINT ignored (a background job)
    signal.signal(signal.SIGTERM, on_signal)
    work = Path(tempfile.mkdtemp(prefix="socnav-fleet-"))
    rows = []
    try:
        pool, sim_s = simulate_pool(EPISODES_QUICK if args.quick else EPISODES)
        frames = [len(t["sequence"]) for t in pool]
        people = [statistics.fmean(len(f["people"]) for f in t["sequence"]) for t in pool]
        objects = [len(t["sequence"][0]["objects"]) for t in pool]
        pool_info = (f"episodes: {len(pool)} simulated in {sim_s:.1f} s, {min(frames)}-{max(frames)} frames "
                     f"(mean {statistics.fmean(frames):.0f}), people/frame {statistics.fmean(people):.1f}, "
                     f"objects {statistics.fmean(objects):.1f}")
        episodes_file = work / "episodes.pkl"
        with open(episodes_file, "wb") as fh:
            pickle.dump(pool, fh)
        for line in machine(pool_info):
            print(line)
        print(f"K={K} aggregators + {K} workers, P={P} producer processes, {RATE_HZ:.0f} Hz, "
              f"{warmup:.0f} s warm-up + {duration:.0f} s measured per step, robots {','.join(map(str, sizes))}")
        print(flush=True)
        for f in foreign_benchmarks():
            print(f"WARNING: another benchmark is running ({f}); the figures will be distorted", flush=True)
        for n in sizes:
            foreign = foreign_benchmarks()
            r = run_step(n, warmup, duration, episodes_file, work)
            r["foreign"] = sorted(set(foreign) | set(foreign_benchmarks()))
            rows.append(r)
            why = verdict_of(r)
            print(f"  {n} robots: sent {r['sent']} ({r['sent_sps']:.0f}/s), received {r['received']}, "
                  f"drain {_f(r['drain_s'], '.1f')} s, closed {r['closed']}, scored {r['scored']}, lag p99 "
                  f"{_f(r['lag_p99_ms'])} ms, machine {r['busy']:.0f} %: {'; '.join(why) or 'sustained'} "
                  f"[setup {r['setup_s']:.1f} s, drain+scores {r['wait_s']:.1f} s, teardown {r['teardown_s']:.1f} s]",
                  flush=True)
    except KeyboardInterrupt:
        print("interrupted: stopping every process", file=sys.stderr)
        return 130
    finally:
        stop_all()
        if KEEP:
            print(f"work directory kept: {work}", file=sys.stderr)
        else:
            shutil.rmtree(work, ignore_errors=True)

    print()
    print(table(
        ["robots", "target samples/s", "sent/s (offered)", "agg processed/s (window)", "received",
         "lost/q-drop/throttled", "agg queue mean/peak", "caught up after (s)", "producer late p99/max (ms)",
         "episodes closed/scored", "scoring lag p50/p99/max (ms)", "end->closed p50/p99 (ms)",
         "end->scored p99/max (ms)", "ms/episode scored (frames/steps)", "sustained"],
        [[r["robots"], f"{r['target_sps']:.0f}", f"{r['sent_sps']:.0f} ({r['offered']:.1%})",
          f"{r['processed_sps']:.0f}", f"{r['received'] / max(r['sent'], 1):.2%}",
          f"{r['lost']}/{r['queue_dropped']}/{r['throttled']}", f"{_f(r['mean_queue'])}/{r['peak_queue']}",
          _f(r["drain_s"], ".1f"), f"{r['late_p99_ms']:.1f}/{r['late_max_ms']:.0f}",
          f"{r['closed']}/{r['scored']}" + (f" ({r['failed']} failed)" if r["failed"] else ""),
          f"{_f(r['lag_p50_ms'])}/{_f(r['lag_p99_ms'])}/{_f(r['lag_max_ms'])}",
          f"{_f(r['close_p50_ms'])}/{_f(r['close_p99_ms'])}", f"{_f(r['e2e_p99_ms'])}/{_f(r['e2e_max_ms'])}",
          f"{_f(r['score_ms_mean'])} ({_f(r['frames_mean'])}/{_f(r['steps_mean'])})",
          "yes" if not verdict_of(r) else "NO"]
         for r in rows]))
    print()
    print("CPU during the measured window, % of one core (machine: % of all cores together, max "
          f"{100 * (os.cpu_count() or 1)}; not ours: machine minus the processes listed); hottest thread = name "
          "and % of one core")
    print()
    names = ["router", *(f"agg{k}" for k in range(K)), *(f"w{k}" for k in range(K)), *(f"prod{j}" for j in range(P)),
             "collector"]
    print(table(
        ["robots", "machine", "not ours", *names, "hottest threads (agg0 / w0 / router)"],
        [[r["robots"], f"{r['busy']:.0f}", f"{r['busy'] - sum(r['cpu'].values()):.0f}",
          *(f"{r['cpu'].get(m, float('nan')):.0f}" for m in names),
          " / ".join(f"{r['hot'][m][0][0]} {r['hot'][m][0][1]:.0f}" for m in ("agg0", "w0", "router")
                     if m in r["hot"])]
         for r in rows]))
    def per_sample(r: dict[str, Any], names: list[str]) -> float:
        return sum(r["cpu"].get(m, 0.0) for m in names) / 100 * 1e6 / max(r["processed_sps"], 1e-9)

    agg_names = [f"agg{k}" for k in range(K)]
    extra = [f"{r['robots']}: CPU per processed sample: aggregators {per_sample(r, agg_names):.0f} us, all listed "
             f"processes {per_sample(r, names):.0f} us; producer busy {r['prod_busy']:.0%}, "
             f"ticks >1 period late {r['ticks_late']}, missing "
             f"{r['ticks_missing']}; peak worker queue {r['peak_worker_queue']}, max batch {r['batch_max']}; "
             f"closed by a service {r['closed_other']}; late {r['late']}, rejected {r['rejected']}; "
             f"log warnings {sum(r['warnings'].values())}; top threads " +
             "; ".join(f"{m}: " + ", ".join(f"{c} {v:.0f}" for c, v in r["hot"].get(m, [])) for m in
                       ("router", "agg0", "w0", "prod0")) for r in rows]
    print()
    print("\n".join(extra))
    for r in rows:
        if r["others"] or r["foreign"]:
            print(f"{r['robots']}: NOT QUIET: " + "; ".join([*(f"{c[:70]} {v:.0f} %" for c, v in r["others"][:4]),
                                                           *(f"benchmark running: {f}" for f in r["foreign"])]))
    print()
    ok = [r for r in rows if not verdict_of(r)]
    bad = [r for r in rows if verdict_of(r)]
    if ok:
        best = max(ok, key=lambda r: r["robots"])
        line = (f"sustained {best['robots']} robots x {RATE_HZ:.0f} Hz = {best['sent_sps']:.0f} samples/s "
                f"without loss; scoring lag p99 {_f(best['lag_p99_ms'])} ms")
    else:
        line = "no step was sustained"
    above = [r for r in bad if not ok or r["robots"] > max(o["robots"] for o in ok)]
    if above:
        first = min(above, key=lambda r: r["robots"])
        line += f" (first failing step: {first['robots']} robots, {'; '.join(verdict_of(first))})"
    print(line)
    return 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    # every child is stopped and the work directory removed by now; zenoh's callback threads are not daemon
    # threads and were seen to keep the interpreter from exiting after an interrupt, so leave without them
    os._exit(code)
