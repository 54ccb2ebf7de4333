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
    """Samples per second per robot (all streams); more are dropped with an error record."""
    lost_grace: float = 5.0
    """Close with `robot-lost` this long after the robot's liveliness token disappears, unless it comes
    back or samples resume first (a router restart drops every token for a moment)."""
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
        i = bisect.bisect_right(self.times, t)
        self.times.insert(i, t)
        self.items.insert(i, item)

    def latest_at(self, t: float) -> Any | None:
        i = bisect.bisect_right(self.times, t)
        return self.items[i - 1] if i else None

    def time_at(self, t: float) -> float | None:
        i = bisect.bisect_right(self.times, t)
        return self.times[i - 1] if i else None

    def __len__(self) -> int:
        return len(self.times)


@dataclass
class EpisodeBuilder:
    fleet: str
    robot: str
    episode: str
    rules: Rules
    env: Environment | None = None
    robot_samples: _Series = field(default_factory=_Series)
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
        """Add a decoded sample; False if it was late (the caller archives it raw anyway)."""
        self.counts[stream] = self.counts.get(stream, 0) + 1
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
        # kept as plain tuples, not pydantic objects: an open episode holds every sample until it closes
        # (about 7x less memory; the raw bytes are in the MCAP anyway)
        if stream == "robot":
            shape = msg.shape.model_dump() if msg.shape is not None else None
            self.robot_samples.insert(msg.t, (msg.x, msg.y, msg.angle, msg.speed_x, msg.speed_y, msg.speed_a,
                                              shape, msg.drive))
            self.newest = max(self.newest, msg.t)
        elif stream == "humans":
            # keypoints packed as doubles (3 per point): ~8x less memory than tuples of floats
            self.humans.insert(msg.t, tuple((p.id, p.x, p.y, p.angle,
                                             array("d", [v for k in p.keypoints for v in k])
                                             if p.keypoints is not None else None) for p in msg.people))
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

    def frames_from(self, start: int, cutoff: float, shape: dict[str, Any]) -> tuple[list[dict[str, Any]], int,
                                                                                      dict[str, Any]]:
        """The frames of robot samples `start`, ... with t < `cutoff`.

        start: index of the first robot sample; cutoff: producer time the frames stay below; shape: the robot
        shape in force before `start`. Returns (frames, index of the next sample, shape in force after them),
        so a caller can build the frames in pieces (provisional deltas) exactly as `frames()` builds them.
        """
        out: list[dict[str, Any]] = []
        times, items = self.robot_samples.times, self.robot_samples.items
        n = len(times)
        k = start
        while k < n and times[k] < cutoff:
            t = times[k]
            x, y, angle, vx, vy, va, r_shape, drive = items[k]
            if r_shape is not None:
                shape = r_shape
            k += 1
            if k < n and times[k] == t:
                continue  # same timestamp: keep the sample received last
            task = self.tasks.latest_at(t) or self.first_task
            goal: dict[str, Any]
            if task is None:
                goal = {"type": "go-to", "human": None, "x": x, "y": y, "angle": angle,
                        "pos_threshold": 0.0, "angle_threshold": 0.0}
            else:
                goal = {"type": task.type, "human": task.human, "x": task.x, "y": task.y, "angle": task.angle,
                        "pos_threshold": task.pos_threshold, "angle_threshold": task.angle_threshold}
            robot = {"x": x, "y": y, "angle": angle, "speed_x": vx, "speed_y": vy, "speed_a": va,
                     "shape": dict(shape)}
            if drive:
                robot["drive"] = drive
            people = [_person(p) for p in self._held(self.humans, t)]
            objects = [{"id": i, "type": kind, "x": ox, "y": oy, "angle": oa,
                        "shape": {"type": st, "width": w, "length": ln}}
                       for i, kind, ox, oy, oa, st, w, ln in self._held(self.objects, t)]
            out.append({"timestamp": t, "robot": robot, "goal": goal, "people": people, "objects": objects})
        return out, k, shape

    def _held(self, series: _Series, t: float) -> tuple[Any, ...]:
        t_s = series.time_at(t)
        if t_s is None or t - t_s > self.rules.staleness:
            return ()
        return series.latest_at(t)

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


def _person(p: tuple[Any, ...]) -> dict[str, Any]:
    pid, x, y, angle, keypoints = p
    d: dict[str, Any] = {"id": pid, "x": x, "y": y, "angle": angle}
    if keypoints is not None:
        d["keypoints"] = [list(keypoints[i:i + 3]) for i in range(0, len(keypoints), 3)]
    return d


def same_task(a: Task | None, b: Task) -> bool:
    """Whether `b` continues the task `a` (same id; or, without ids, same type, context and goal)."""
    if a is None:
        return False
    if a.task_id is not None or b.task_id is not None:
        return a.task_id == b.task_id
    return (a.type, a.context, a.x, a.y, a.angle) == (b.type, b.context, b.x, b.y, b.angle)
