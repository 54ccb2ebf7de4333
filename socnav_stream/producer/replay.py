"""Replaying SocNav trajectory files as the separate live streams a real robot would send."""

from __future__ import annotations

import time
from pathlib import Path

from socnav_stream.producer.producer import Producer
from socnav_stream.spec.reading import read_trajectory
from socnav_stream.spec.trajectory import Frame, Trajectory


def _task_of(frame: Frame, task_id: str, context: str | None) -> dict[str, object]:
    g = frame.goal
    return {"x": g.x, "y": g.y, "angle": g.angle, "task_id": task_id, "type": g.type,
            "pos_threshold": g.pos_threshold if g.pos_threshold is not None else 0.3,
            "angle_threshold": g.angle_threshold if g.angle_threshold is not None else 3.2,
            "context": context, "human": g.human if isinstance(g.human, int) else None}


def _int_id(d: dict[str, object]) -> dict[str, object]:
    v = d.get("id")
    if isinstance(v, float) and v.is_integer():
        d["id"] = int(v)
    return d


def replay_trajectory(producer: Producer, traj: Trajectory, *, rate: float | None = 1.0, task_id: str = "replay",
                      episode: str | None = None, context: str | None = None, t_offset: float = 0.0) -> int:
    """Publish one episode: environment, task, start, then per frame humans, objects and robot, then end.

    producer: the `Producer` to send with (its fleet and robot ids name the keys).
    traj: the trajectory (`spec.read_trajectory(path)`); a changed goal pose is sent as a new task sample.
    rate: speed relative to real time (2.0 = twice as fast); None sends as fast as possible.
    task_id: task id of the task messages.
    episode: episode id for the start control (None: the aggregator names it).
    context: context description for the task (default: the file's `context_description`).
    t_offset: seconds added to every timestamp (the file's own otherwise, so the aggregator rebuilds the
        same frames), e.g. to send one file twice as two episodes.
    Returns the number of frames sent."""
    if not traj.sequence:
        return 0
    ctx = context if context is not None else traj.context_description
    t0 = traj.sequence[0].timestamp + t_offset
    producer.environment(traj.walls, grid=traj.grid.model_dump(exclude_none=True) if traj.grid else None,
                         area_semantics=traj.area_semantics, t=t0)
    producer.task(**_task_of(traj.sequence[0], task_id, ctx), t=t0)  # type: ignore[arg-type]
    producer.start(episode, t=t0)
    wall0 = time.monotonic()
    last_goal = None
    for frame in traj.sequence:
        t = frame.timestamp + t_offset
        if rate is not None:
            delay = (frame.timestamp - traj.sequence[0].timestamp) / rate - (time.monotonic() - wall0)
            if delay > 0:
                time.sleep(delay)
        g = frame.goal
        goal = (g.x, g.y, g.angle, g.pos_threshold, g.angle_threshold)
        if last_goal is not None and goal != last_goal:
            producer.task(**_task_of(frame, task_id, ctx), t=t)  # type: ignore[arg-type]
        last_goal = goal
        producer.humans([_int_id(p.model_dump(exclude_none=True)) for p in frame.people], t=t)
        producer.objects([_int_id(o.model_dump(exclude_none=True)) for o in frame.objects], t=t)
        r = frame.robot
        shape = r.shape.model_dump(include={"type", "width", "length"})
        producer.robot(r.x, r.y, r.angle, t=t, speed_x=r.speed_x, speed_y=r.speed_y, speed_a=r.speed_a,
                       shape=shape if shape != (producer.shape.model_dump() if producer.shape else None) else None,
                       drive=r.drive)
    producer.end("replay finished", t=traj.sequence[-1].timestamp + t_offset)
    return len(traj.sequence)


def replay_paths(producer: Producer, paths: list[Path], **kw: object) -> int:
    """Replay trajectory files one after another (one episode each); returns the frames sent.

    producer: the `Producer` to send with. paths: SocNav trajectory JSON files.
    kw: passed to `replay_trajectory` (rate, task_id, episode, context, t_offset).
    """
    total = 0
    for p in paths:
        total += replay_trajectory(producer, read_trajectory(p), **kw)  # type: ignore[arg-type]
    return total
