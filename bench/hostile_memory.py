"""Aggregator memory under the hostile floods of issue 10 case 5, fed straight into the real core.

    python bench/hostile_memory.py                      # this tree
    PYTHONPATH=/tmp/old python bench/hostile_memory.py   # another version (e.g. `git archive` of HEAD)

Scenarios (each in a fresh process, so RSS figures do not mix):
  humans   300 humans samples of 500 people x 18 keypoints into one open episode
  robots   20,000 new robot ids, one robot sample and one humans sample each (no episode: state only),
           then the idle robots' state is evicted (clock moved past `robot_evict_after`)
  episodes 10,000 robots with an open episode each under `ulimit -n 1024` (case 11), then all closed
Prints RSS (MB) before, after the flood and after eviction, and the aggregator's counters.
"""

from __future__ import annotations

import argparse
import gc
import json
import subprocess
import sys
import tempfile
import time


def rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return 0.0


def _core(root: str):
    from socnav_stream.aggregator.assembly import Rules
    from socnav_stream.aggregator.core import Aggregator

    sent = {"n": 0}

    def publish(key: str, payload: bytes) -> None:
        sent["n"] += 1

    return Aggregator(root, publish, rules=Rules(rate_limit=1e9, idle_timeout=1e6)), sent


def scenario_humans(root: str) -> dict[str, object]:
    agg, sent = _core(root)
    key = "socnav/fleetH/big/{}"
    now = time.time()
    agg.handle_sample(key.format("task"), json.dumps({"t": now, "task_id": "a", "x": 1.0, "y": 0.0}).encode(), rx=0.0)
    agg.handle_sample(key.format("robot"), json.dumps({"t": now, "x": 0.0, "y": 0.0, "angle": 0.0}).encode(), rx=0.0)
    people = [{"id": i, "x": 1.0 + i * 0.01, "y": 2.0, "angle": 0.1,
               "keypoints": [[0.1 * k, 0.2 * k, 0.3] for k in range(18)]} for i in range(500)]
    gc.collect()
    before = rss_mb()
    wire = 0
    for k in range(300):
        payload = json.dumps({"t": now + 0.01 * k, "people": people}).encode()
        wire += len(payload)
        agg.handle_sample(key.format("humans"), payload, rx=0.01 * k)
    gc.collect()
    after = rss_mb()
    c = agg.counters
    return {"scenario": "humans 300 x (500 people x 18 keypoints)", "wire_MB": round(wire / 2**20, 1),
            "rss_before_MB": round(before, 1), "rss_after_MB": round(after, 1),
            "added_MB": round(after - before, 1), "budget_rejected": c.get("budget_rejected", "-"),
            "records_published": sent["n"]}


def scenario_robots(root: str, n: int = 20000) -> dict[str, object]:
    agg, sent = _core(root)
    now = time.time()
    gc.collect()
    before = rss_mb()
    humans = json.dumps({"t": now, "people": [{"id": 1, "x": 1.0, "y": 2.0, "angle": 0.0}]}).encode()
    robot = json.dumps({"t": now, "x": 0.0, "y": 0.0, "angle": 0.0}).encode()
    for i in range(n):
        agg.handle_sample(f"socnav/fleetH/r{i}/robot", robot, rx=0.001 * i)
        agg.handle_sample(f"socnav/fleetH/r{i}/humans", humans, rx=0.001 * i)
    gc.collect()
    flooded = rss_mb()
    tracked = len(agg.robots)
    agg.tick(1e5)  # long after: idle robot state may be evicted
    gc.collect()
    evicted = rss_mb()
    return {"scenario": f"{n} new robot ids", "rss_before_MB": round(before, 1), "rss_after_MB": round(flooded, 1),
            "added_MB": round(flooded - before, 1), "robots_tracked": tracked,
            "rss_after_eviction_MB": round(evicted, 1), "robots_tracked_after_eviction": len(agg.robots),
            "robots_evicted": agg.counters.get("robots_evicted", "-"), "records_published": sent["n"]}


def scenario_episodes(root: str, n: int = 10000) -> dict[str, object]:
    """n robots with an open episode each under `ulimit -n 1024` (case 11), then all closed."""
    import resource

    resource.setrlimit(resource.RLIMIT_NOFILE, (1024, 1024))
    agg, _ = _core(root)
    now = time.time()
    task = json.dumps({"t": now, "task_id": "a", "x": 1.0, "y": 0.0}).encode()
    t0 = time.perf_counter()
    for i in range(n):
        agg.handle_sample(f"socnav/fleetH/r{i}/task", task, rx=0.0)
        for k in range(2):
            body = json.dumps({"t": now + 0.1 * k, "x": 0.0, "y": 0.0, "angle": 0.0}).encode()
            agg.handle_sample(f"socnav/fleetH/r{i}/robot", body, rx=0.0)
    opened = time.perf_counter() - t0
    open_now = len(agg.open_episodes())
    rss = rss_mb()
    agg.shutdown()
    closed = sum(1 for _ in agg.layout.iter_closed()) if hasattr(agg, "layout") else "-"
    return {"scenario": f"{n} open episodes, ulimit -n 1024", "open": open_now, "open_s": round(opened, 1),
            "rss_MB": round(rss, 1), "closed_archived": closed, "rejected": agg.counters.get("rejected", 0),
            "episodes_closed": agg.counters.get("episodes_closed", 0)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", choices=("humans", "robots", "episodes"))
    args = ap.parse_args()
    if args.scenario:
        with tempfile.TemporaryDirectory() as root:
            fn = {"humans": scenario_humans, "robots": scenario_robots, "episodes": scenario_episodes}[args.scenario]
            print(json.dumps(fn(root)))
        return
    for name in ("humans", "robots", "episodes"):
        out = subprocess.run([sys.executable, __file__, "--scenario", name], capture_output=True, text=True,
                             check=False)
        line = out.stdout.strip().splitlines()[-1] if out.stdout.strip() else out.stderr[-500:]
        print(line)


if __name__ == "__main__":
    main()
