"""One producer process of bench/fleet.py: drives a slice of the simulated fleet at real time (10 Hz).

Run by bench/fleet.py as `python bench/_fleet_producer.py --connect EP --episodes FILE --robots A:B ...`.
Protocol on stdin/stdout (one line each):
  -> "ready"                 after the session is open and every robot's Producer is declared
  <- "go <t0> <duration>"    t0 on time.monotonic() (CLOCK_MONOTONIC is shared by all processes)
  -> "result <json>"         samples sent per stream, ticks, schedule lateness, own CPU time
  <- "quit" (or EOF)         close the producers and the session, exit

Robot i is `socnav/benchF<i % K>/r<i:03d>`. It cycles through the pre-simulated episodes (pickle of
SocNav trajectory dicts) from a random one (probability proportional to its length) and, for that first
episode only, from a random frame (seeded per robot), as if the fleet had been running for a while: episode
ends fall evenly over time instead of all at once. Per tick
it publishes `humans`, `objects`, `robot` of the current frame; at an episode's first frame
`environment`, `task(task_id=...)` and `start` first; after its last frame `end(<outcome>)`.
Timestamps are the scheduled wall-clock times of the ticks (millisecond-rounded).
"""

from __future__ import annotations

import argparse
import json
import pickle
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from socnav_stream.bus import open_session
from socnav_stream.producer import Producer
from socnav_stream.wire.messages import ObjectMsg, PersonMsg

MIN_FIRST_FRAMES = 20  # the shortened first episode keeps at least 2 s


@dataclass
class Episode:
    walls: list[list[float]]
    goal: dict[str, Any]
    context: str | None
    outcome: str
    shape: dict[str, Any]
    frames: list[tuple[list[PersonMsg], list[ObjectMsg], tuple[float, float, float, float, float]]]


def convert(traj: dict[str, Any]) -> Episode:
    """A SocNav dict -> what the loop publishes, with people/objects as wire models built once up front (a
    real robot builds its own messages on its own CPU; here that would only load the shared machine)."""
    frames = []
    objects_cache: dict[str, list[ObjectMsg]] = {}
    for f in traj["sequence"]:
        people = [PersonMsg(id=int(p["id"]), x=float(p["x"]), y=float(p["y"]), angle=float(p["angle"]))
                  for p in f["people"]]
        okey = json.dumps(f["objects"], sort_keys=True)
        objs = objects_cache.get(okey)
        if objs is None:
            objs = objects_cache[okey] = [ObjectMsg.model_validate(o) for o in f["objects"]]
        r = f["robot"]
        frames.append((people, objs, (r["x"], r["y"], r["angle"], r["speed_x"], r["speed_a"])))
    first = traj["sequence"][0]
    meta = json.loads(traj["metadata"]) if isinstance(traj["metadata"], str) else traj["metadata"]
    shape = {k: first["robot"]["shape"][k] for k in ("type", "width", "length")}
    return Episode(traj["walls"], first["goal"], traj.get("context_description"), str(meta.get("outcome") or "end"),
                   shape, frames)


@dataclass
class Robot:
    index: int
    producer: Producer
    episode: int
    frame: int
    tasks: int = 0
    counts: dict[str, int] = field(default_factory=lambda: {s: 0 for s in ("env", "task", "episode", "humans",
                                                                             "objects", "robot")})

    def tick(self, episodes: list[Episode], t: float) -> None:
        p, ep, c = self.producer, episodes[self.episode], self.counts
        first = self.frame == 0 or self.tasks == 0  # an episode's first tick (the first may start mid-way)
        if first:
            g = ep.goal
            p.environment(ep.walls, t=t)
            self.tasks += 1
            p.task(g["x"], g["y"], g["angle"], task_id=f"task-{self.tasks}", pos_threshold=g["pos_threshold"],
                   angle_threshold=g["angle_threshold"], context=ep.context, t=t)
            p.start(t=t)
            c["env"] += 1
            c["task"] += 1
            c["episode"] += 1
        people, objs, (x, y, a, vx, va) = ep.frames[self.frame]
        p.humans(people, t=t)
        p.objects(objs, t=t)
        p.robot(x, y, a, t=t, speed_x=vx, speed_a=va, shape=ep.shape if first else None, drive="differential")
        c["humans"] += 1
        c["objects"] += 1
        c["robot"] += 1
        self.frame += 1
        if self.frame >= len(ep.frames):
            p.end(ep.outcome, t=t)
            c["episode"] += 1
            self.episode = (self.episode + 1) % len(episodes)
            self.frame = 0


def percentile(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    s = sorted(xs)
    pos = (len(s) - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--episodes", required=True, help="pickle of a list of SocNav trajectory dicts")
    ap.add_argument("--robots", required=True, help="A:B, robot indices A..B-1")
    ap.add_argument("--fleets", type=int, default=2)
    ap.add_argument("--rate", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    with open(args.episodes, "rb") as fh:
        episodes = [convert(t) for t in pickle.load(fh)]
    a, b = (int(v) for v in args.robots.split(":"))
    session = open_session(mode="client", connect=[args.connect])
    robots = []
    weights = [len(e.frames) for e in episodes]
    for i in range(a, b):
        # a fleet that has been running: the episode in progress is drawn with probability proportional to its
        # length, at a uniform position in it (the renewal equilibrium), so episode ends are spread evenly
        rng = random.Random(f"{args.seed}/{i}")
        e = rng.choices(range(len(episodes)), weights)[0]
        start = rng.randrange(0, max(1, weights[e] - MIN_FIRST_FRAMES))
        robots.append(Robot(i, Producer(session, f"benchF{i % args.fleets}", f"r{i:03d}"), e, start))
    print("ready", flush=True)

    line = sys.stdin.readline().split()
    if not line or line[0] != "go":
        session.close()
        return 1
    t0, duration = float(line[1]), float(line[2])
    dt = 1.0 / args.rate
    ticks = round(duration * args.rate)
    hard_stop = t0 + 1.5 * duration  # if publishing cannot keep up, stop anyway (reported as ticks missing)
    cpu0 = time.process_time()
    delay = t0 - time.monotonic()
    if delay > 0:
        time.sleep(delay)
    wall0 = time.time() + (t0 - time.monotonic())  # wall-clock time of tick 0
    late_start: list[float] = []
    busy: list[float] = []
    done = 0
    errors = 0
    for k in range(ticks):
        due = t0 + k * dt
        now = time.monotonic()
        if now < due:
            time.sleep(due - now)
            now = time.monotonic()
        if now > hard_stop:
            break
        late_start.append(now - due)
        t = round(wall0 + k * dt, 3)
        for r in robots:
            try:
                r.tick(episodes, t)
            except Exception as exc:  # a closed session at Ctrl-C: count, keep the result line coming
                errors += 1
                if errors == 1:
                    print(f"publish failed: {exc}", file=sys.stderr)
        busy.append(time.monotonic() - now)
        done += 1
    t_end = time.monotonic()
    cpu = time.process_time() - cpu0
    counts: dict[str, int] = {}
    for r in robots:
        for s, n in r.counts.items():
            counts[s] = counts.get(s, 0) + n
    result = {
        "robots": len(robots), "ticks_planned": ticks, "ticks_done": done, "errors": errors,
        "counts": counts, "sent": sum(counts.values()),
        "tick_samples": counts["humans"] + counts["objects"] + counts["robot"],
        "elapsed_s": t_end - t0, "cpu_s": cpu,
        "late_p50_ms": percentile(late_start, 50) * 1e3, "late_p99_ms": percentile(late_start, 99) * 1e3,
        "late_max_ms": max(late_start, default=float("nan")) * 1e3,
        "ticks_late": sum(1 for v in late_start if v > dt),
        "busy_p50_ms": percentile(busy, 50) * 1e3, "busy_max_ms": max(busy, default=float("nan")) * 1e3,
        "busy_frac": sum(busy) / max(t_end - t0, 1e-9),
    }
    print("result " + json.dumps(result), flush=True)
    sys.stdin.readline()  # "quit" or EOF
    for r in robots:
        try:
            r.producer.close()
        except Exception:
            pass
    session.close()
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:  # bench/fleet.py stops a producer that did not quit in time with SIGINT
        sys.exit(130)
