"""Turning one episode's samples into a SocNav trajectory (the dataset format of SN26_SPEC §A).

Rules (all in `Rules`, all documented in `socnav aggregator --help`):
* a frame is made at every robot sample time; two robot samples with the same timestamp keep the one
  received last;
* people and objects come from the latest humans / objects sample not newer than the frame
  (sample-and-hold), if it is at most `staleness` seconds older; otherwise the frame has none;
* the goal comes from the latest task not newer than the frame (the opening task before that);
* a sample older than the newest robot timestamp minus `reorder_window` is *late*: it is archived raw
  and counted, but not used (frames already handed on would otherwise change);
* walls, grid and area semantics come from the latest environment message.
"""

from __future__ import annotations

import bisect
import json
from array import array
from dataclasses import dataclass, field
from typing import Any

from socnav_stream.wire.messages import Environment, ShapeMsg, Task

DEFAULT_SHAPE = ShapeMsg(type="circle", width=0.5, length=0.5)


@dataclass(frozen=True)
class Rules:
    idle_timeout: float = 5.0
    """Close an episode after this many seconds without a robot sample (receive time of the robot's samples
    against the processing position, so a lagging queue never closes live episodes)."""
    max_duration: float = 900.0
    """Close an episode whose producer-time span exceeds this; the next one starts with the same task."""
    staleness: float = 0.5
    """Use a humans/objects sample for a frame only if it is at most this much older than the frame."""
    reorder_window: float = 0.5
    """Samples up to this much older than the newest robot sample are put in place; older ones are late."""
    flush_interval: float = 1.0
    """Flush the open MCAP to the OS at least this often (0: after every sample)."""
    pre_episode: float = 2.0
    """Keep humans/objects received this long before an episode opens, for its first frames."""
    inline_limit: int = 4 << 20
    """Announcements carry the trajectory inline up to this many bytes (else: query it)."""
    max_message_bytes: int = 1 << 20
    """Reject larger samples before parsing."""
    rate_limit: float = 2000.0
    """Robot, humans and objects samples per second per robot; more are dropped (counted, an error record per
    second, the episode's `rejected_samples`; their sequence numbers are still accounted, so they are never
    reported as lost in transit)."""
    control_rate_limit: float = 100.0
    """Task, episode and env messages per second per robot (own limiter: samples never throttle them)."""
    rate_burst: float = 30.0
    """Both limits are sustained rates: a robot may send up to this many seconds' worth at once (what its
    cache recovers after an outage or a restart arrives as one burst; default the 30 s cache window)."""
    lost_grace: float = 5.0
    """Close with `robot-lost` this long after the robot's liveliness token disappears, unless it comes
    back or samples resume first (a router restart drops every token for a moment)."""
    outage_grace: float = 30.0
    """While this aggregator has no transport at all (its router is down), idle and robot-lost timeouts are
    suspended for at most this many s (default: the producers' default cache window). On reconnection the
    idle clocks and lost timers restart from then, so samples recovered from the producers' caches land in
    their episodes; a robot whose token is still gone then closes `lost_grace` s later."""
    time_window: float = 86400.0
    """Accept a sample time t (seconds since the epoch) only within this many s of the receive clock;
    a relative clock (0 <= t < 1e9 s: simulation or replay time) is accepted as it is. Else: rejected."""
    clock_jump: float = 300.0
    """A robot sample jumping more than this many s against the episode's clock is archived, not used."""
    clock_jump_confirm: int = 3
    """This many consecutive consistent clock jumps close the episode as `clock-jump` (clock was stepped)."""
    max_episode_memory: int = 128 << 20
    """Estimated bytes one open episode may hold; samples beyond it are rejected (`budget`), episode kept."""
    max_robot_memory: int = 160 << 20
    """Estimated bytes per robot (open episode plus the pre-episode buffer)."""
    max_total_memory: int = 2 << 30
    """Estimated bytes over all robots; samples beyond it are rejected (`budget`)."""
    max_robots: int = 20000
    """Robots tracked at once; idle ones (no open episode) are evicted first, else new robots are refused."""
    robot_evict_after: float = 300.0
    """Forget a robot's state (latched task/env, sequence numbers) after this many s without samples."""
    max_rejected_bytes: int = 4 << 20
    """Raw bytes of rejected payloads archived per episode; beyond it only the error record remains."""
    min_frames: int = 2
    """Episodes with fewer frames are not archived (an `episode-rejected` error record instead)."""
    gap_window: float = 10.0
    """A sequence gap not filled by late (recovered) samples within this many s is reported as lost."""
    error_burst: int = 20
    """Error records let through at once per error key and kind; then `error_rate` per second."""
    error_rate: float = 1.0
    """Error records per second per error key and kind after the burst; the rest are summarised."""
    error_summary: float = 10.0
    """Seconds between summary records of suppressed error records."""
    max_open_writers: int = 256
    """MCAP files kept open at once; the least recently written are suspended (file closed) beyond it."""
    announce_retry: float = 10.0
    """Re-announce a closed, unscored episode after this many s, doubling up to `announce_retry_max`."""
    announce_retry_max: float = 600.0
    """Longest pause between re-announcements of an unscored episode."""


RULE_HELP = {
    "outage_grace": "while this aggregator has no transport (router down), no idle or robot-lost close for "
                    "at most this many s; the timers restart on reconnection",
    "time_window": "accept sample times (epoch s) only within this many s of the receive clock",
    "clock_jump": "robot samples jumping more than this many s against the episode clock are not used",
    "clock_jump_confirm": "consecutive consistent clock jumps that close the episode as clock-jump",
    "max_episode_memory": "estimated bytes one open episode may hold (then samples are rejected)",
    "max_robot_memory": "estimated bytes per robot (open episode + pre-episode buffer)",
    "max_total_memory": "estimated bytes over all robots",
    "max_robots": "robots tracked at once (idle ones evicted first)",
    "robot_evict_after": "forget an idle robot's state after this many s without samples",
    "max_rejected_bytes": "raw rejected payload bytes archived per episode",
    "min_frames": "episodes with fewer frames are not archived",
    "gap_window": "a sequence gap not filled within this many s is reported as lost",
    "error_burst": "error records at once per error key and kind",
    "error_rate": "error records per second per error key and kind after the burst",
    "error_summary": "seconds between summaries of suppressed error records",
    "max_open_writers": "MCAP files open at once (least recently written suspended beyond it)",
    "announce_retry": "first re-announcement of an unscored episode after this many s (doubling)",
    "announce_retry_max": "longest pause between re-announcements",
}


@dataclass
class _Series:
    """Samples sorted by producer time; ties keep receive order."""

    times: list[float] = field(default_factory=list)
    items: list[Any] = field(default_factory=list)

    def insert(self, t: float, item: Any) -> None:
        times = self.times
        if not times or t >= times[-1]:  # the common case: in order
            times.append(t)
            self.items.append(item)
            return
        i = bisect.bisect_right(times, t)
        times.insert(i, t)
        self.items.insert(i, item)

    def latest_at(self, t: float) -> Any | None:
        i = bisect.bisect_right(self.times, t)
        return self.items[i - 1] if i else None

    def time_at(self, t: float) -> float | None:
        i = bisect.bisect_right(self.times, t)
        return self.times[i - 1] if i else None

    def __len__(self) -> int:
        return len(self.times)


_PLAIN = (None, None)
ROBOT_COLUMNS = 6  # x, y, angle, speed_x, speed_y, speed_a
FrameRow = tuple[float, int, Any, int, int, Any, Any]
"""One frame as `EpisodeBuilder.frame_rows` walks it: (t, robot sample, task, humans, objects, shape, drive)."""


class _RobotSeries:
    """Robot samples sorted by producer time (ties keep receive order), packed as doubles: `times` and six
    values per sample in `values` (x, y, angle, speed_x, speed_y, speed_a), plus a shared (shape, drive)
    pair per sample (`_PLAIN` when neither is given): ~70 bytes per sample instead of ~300 as tuples."""

    __slots__ = ("_pairs", "extra", "times", "values")

    def __init__(self) -> None:
        self.times = array("d")
        self.values = array("d")
        self.extra: list[tuple[dict[str, Any] | None, str | None]] = []
        self._pairs: dict[tuple[Any, ...], tuple[dict[str, Any] | None, str | None]] = {}

    def insert(self, t: float, values: tuple[float, ...], shape: dict[str, Any] | None, drive: str | None) -> None:
        pair: tuple[dict[str, Any] | None, str | None] = _PLAIN
        if shape is not None or drive is not None:  # one shared pair per distinct (shape, drive)
            k = (drive, *shape.values()) if shape is not None else (drive,)
            pair = self._pairs.get(k) or self._pairs.setdefault(k, (shape, drive))
        times = self.times
        if not times or t >= times[-1]:  # the common case: in order
            times.append(t)
            self.values.extend(values)
            self.extra.append(pair)
            return
        i = bisect.bisect_right(times, t)
        times.insert(i, t)
        self.values[ROBOT_COLUMNS * i:ROBOT_COLUMNS * i] = array("d", values)
        self.extra.insert(i, pair)

    def __len__(self) -> int:
        return len(self.times)


def _shape_dict(shape: Any) -> dict[str, Any]:
    """A shape message (pydantic or the codec's Struct) as `ShapeMsg.model_dump()` gives it."""
    return {"type": shape.type, "width": shape.width, "length": shape.length}


def _pack_people(people: Any) -> Any:
    """One humans sample's people: (id, x, y, angle) of each as doubles in one array (ids are at most 2^53
    in magnitude, so exact as doubles), with a tuple of per-person keypoint arrays (or None) beside it
    only when someone has keypoints."""
    flat = array("d")
    kps = None
    for p in people:
        flat.extend((p.id, p.x, p.y, p.angle))
        if p.keypoints is not None:
            kps = kps or {}
            kps[len(flat) // 4 - 1] = array("d", [v for k in p.keypoints for v in k])
    if kps is None:
        return flat
    return flat, tuple(kps.get(i) for i in range(len(flat) // 4))


def _people(item: Any) -> list[dict[str, Any]]:
    """The frame's `people` of a packed humans sample (`_pack_people`)."""
    if type(item) is array:
        it = iter(item)
        return [{"id": int(pid), "x": x, "y": y, "angle": angle}
                for pid, x, y, angle in zip(it, it, it, it, strict=False)]  # 4 values per person
    flat, kps = item
    out = []
    for i in range(0, len(flat), 4):
        d: dict[str, Any] = {"id": int(flat[i]), "x": flat[i + 1], "y": flat[i + 2], "angle": flat[i + 3]}
        keypoints = kps[i // 4]
        if keypoints is not None:
            d["keypoints"] = [list(keypoints[j:j + 3]) for j in range(0, len(keypoints), 3)]
        out.append(d)
    return out


@dataclass
class EpisodeBuilder:
    fleet: str
    robot: str
    episode: str
    rules: Rules
    env: Environment | None = None
    robot_samples: _RobotSeries = field(default_factory=_RobotSeries)
    humans: _Series = field(default_factory=_Series)
    objects: _Series = field(default_factory=_Series)
    tasks: _Series = field(default_factory=_Series)
    counts: dict[str, int] = field(default_factory=dict)
    late: int = 0
    rejected: int = 0
    lost: int = 0
    newest: float = float("-inf")
    first_task: Task | None = None

    def is_late(self, t: float) -> bool:
        return t < self.newest - self.rules.reorder_window

    def add(self, stream: str, msg: Any) -> bool:
        """Add a decoded sample (a wire model or the codec's Struct of one); False if it was late (the caller
        archives it raw anyway)."""
        counts = self.counts
        counts[stream] = counts.get(stream, 0) + 1
        if stream == "robot":  # first: the most frequent
            t = msg.t
            if t < self.newest - self.rules.reorder_window:
                self.late += 1
                return False
            shape = msg.shape
            self.robot_samples.insert(t, (msg.x, msg.y, msg.angle, msg.speed_x, msg.speed_y, msg.speed_a),
                                      _shape_dict(shape) if shape is not None else None, msg.drive)
            if t > self.newest:
                self.newest = t
            return True
        if stream == "env":
            self.env = msg
            return True
        if stream == "task":
            if self.first_task is None:
                self.first_task = msg
            self.tasks.insert(msg.t, msg)
            return True
        if self.is_late(msg.t):
            self.late += 1
            return False
        # kept packed, not as message objects: an open episode holds every sample until it closes (the raw
        # bytes are in the MCAP anyway)
        if stream == "humans":
            self.humans.insert(msg.t, _pack_people(msg.people))
        elif stream == "objects":
            self.objects.insert(msg.t, tuple((o.id, o.type, o.x, o.y, o.angle, o.shape.type, o.shape.width,
                                              o.shape.length) for o in msg.objects))
        return True

    @property
    def span(self) -> float:
        return self.robot_samples.times[-1] - self.robot_samples.times[0] if len(self.robot_samples) else 0.0

    @property
    def task(self) -> Task | None:
        return self.tasks.items[-1] if len(self.tasks) else self.first_task

    def frames(self) -> list[dict[str, Any]]:
        """Every frame of the episode (one per robot sample time, the rules in the module docstring)."""
        return self.frames_from(0, float("inf"), DEFAULT_SHAPE.model_dump())[0]

    def frame_rows(self, start: int, cutoff: float, shape: Any) -> tuple[list[FrameRow], int, Any]:
        """The frames of robot samples `start`, ... with t < `cutoff`, as rows (the one walk behind
        `frames_from` and the provisional feed's encoder): (t, i, task, h, o, shape, drive) with i the robot
        sample (its values at ``ROBOT_COLUMNS * i``), task the one in force (None: none yet), h / o one past the
        humans / objects sample in force (0: none, or more than `staleness` older), shape the footprint in
        force and drive the sample's drive. Returns (rows, index of the next sample, shape in force after)."""
        rows: list[FrameRow] = []
        series = self.robot_samples
        times, extra = series.times, series.extra
        n = len(times)
        k = start
        if k >= n or times[k] >= cutoff:
            return rows, k, shape
        staleness = self.rules.staleness
        # the humans/objects/task in force are found by walking each series along the (sorted) frame times:
        # index j of a series is bisect_right(series.times, t), so j - 1 is its latest sample not newer than t
        # (ties: the one received last); a humans/objects sample more than `staleness` older is not used
        h_times, o_times = self.humans.times, self.objects.times
        g_times, g_items = self.tasks.times, self.tasks.items
        first = times[k]
        hj, oj, gj = (bisect.bisect_right(h_times, first), bisect.bisect_right(o_times, first),
                      bisect.bisect_right(g_times, first))
        nh, no, ng = len(h_times), len(o_times), len(g_times)
        first_task = self.first_task
        append = rows.append
        while k < n and times[k] < cutoff:
            t = times[k]
            r_shape, drive = extra[k]
            if r_shape is not None:
                shape = r_shape
            k += 1
            if k < n and times[k] == t:
                continue  # same timestamp: keep the sample received last
            while gj < ng and g_times[gj] <= t:
                gj += 1
            while hj < nh and h_times[hj] <= t:
                hj += 1
            while oj < no and o_times[oj] <= t:
                oj += 1
            append((t, k - 1, (g_items[gj - 1] if gj else None) or first_task,
                    hj if hj and t - h_times[hj - 1] <= staleness else 0,
                    oj if oj and t - o_times[oj - 1] <= staleness else 0, shape, drive))
        return rows, k, shape

    def frames_from(self, start: int, cutoff: float, shape: dict[str, Any]) -> tuple[list[dict[str, Any]], int,
                                                                                      dict[str, Any]]:
        """The frames of robot samples `start`, ... with t < `cutoff`.

        start: index of the first robot sample; cutoff: producer time the frames stay below; shape: the robot
        shape in force before `start`. Returns (frames, index of the next sample, shape in force after them),
        so a caller can build the frames in pieces (provisional deltas) exactly as `frames()` builds them.
        """
        rows, k, shape = self.frame_rows(start, cutoff, shape)
        out: list[dict[str, Any]] = []
        values = self.robot_samples.values
        h_items, o_items = self.humans.items, self.objects.items
        goal_of: Any = None  # the task whose goal dict `goal_base` is
        goal_base: dict[str, Any] = {}
        for t, i, task, h, o, r_shape, drive in rows:
            x, y, angle, vx, vy, va = values[ROBOT_COLUMNS * i:ROBOT_COLUMNS * (i + 1)]
            goal: dict[str, Any]
            if task is None:
                goal = {"type": "go-to", "human": None, "x": x, "y": y, "angle": angle,
                        "pos_threshold": 0.0, "angle_threshold": 0.0}
            else:
                if task is not goal_of:
                    goal_of = task
                    goal_base = {"type": task.type, "human": task.human, "x": task.x, "y": task.y,
                                 "angle": task.angle, "pos_threshold": task.pos_threshold,
                                 "angle_threshold": task.angle_threshold}
                goal = goal_base.copy()
            robot = {"x": x, "y": y, "angle": angle, "speed_x": vx, "speed_y": vy, "speed_a": va,
                     "shape": r_shape.copy()}
            if drive:
                robot["drive"] = drive
            people = _people(h_items[h - 1]) if h else []
            objects = [{"id": oid, "type": kind, "x": ox, "y": oy, "angle": oa,
                        "shape": {"type": st, "width": w, "length": ln}}
                       for oid, kind, ox, oy, oa, st, w, ln in (o_items[o - 1] if o else ())]
            out.append({"timestamp": t, "robot": robot, "goal": goal, "people": people, "objects": objects})
        return out, k, shape

    def trajectory(self, reason: str, aggregator: str) -> dict[str, Any]:
        env = self.env
        task = self.task
        traj: dict[str, Any] = {
            "sequence": self.frames(),
            "walls": [list(w) for w in env.walls] if env else [],
            "metadata": json.dumps({"fleet": self.fleet, "robot": self.robot, "episode": self.episode,
                                    "close_reason": reason, "aggregator": aggregator,
                                    "task_id": task.task_id if task else None}),
        }
        if env is not None and env.grid is not None:
            traj["grid"] = env.grid
        if env is not None and env.area_semantics:
            traj["area_semantics"] = env.area_semantics
        if task is not None and task.context:
            traj["context_description"] = task.context
        if task is not None and task.context_values is not None:
            traj["context_values"] = list(task.context_values)
        return traj


def same_task(a: Task | None, b: Task) -> bool:
    """Whether `b` continues the task `a` (same id; or, without ids, same type, context and goal)."""
    if a is None:
        return False
    if a.task_id is not None or b.task_id is not None:
        return a.task_id == b.task_id
    return (a.type, a.context, a.x, a.y, a.angle) == (b.type, b.context, b.x, b.y, b.angle)
