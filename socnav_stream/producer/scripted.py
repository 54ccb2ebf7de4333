"""Scripted robots with known sequences, and a check of what reached the archive (chaos tests and bench).

Each `ScriptedRobot` runs back-to-back episodes with producer-chosen ids (``<robot>-e000``, ...): env (once),
task, start, then per tick one humans and one robot sample (relative clock, `dt` s apart), then end. The
ledger (`ScriptedRobot.episodes`) records every robot sample time sent per episode. `check_archive`
compares it with the archive, the collected announcements and scores: what was sent, archived, lost and
reported, lost silently, episodes lost / split / merged / archived twice, scored twice or not at all.
"""

from __future__ import annotations

import json
import threading
import time
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from socnav_stream.archive import ArchiveError, Layout, read_episode
from socnav_stream.producer.producer import Producer

CONTEXT = "A delivery robot is navigating in a museum."
WALLS = [[-1.0, -3.0, 30.0, -3.0], [-1.0, 3.0, 30.0, 3.0]]


@dataclass
class Planned:
    """One episode as the robot sent it: its id and the time of every robot sample (`ended`: end sent)."""

    robot: str
    episode: str
    times: list[float] = field(default_factory=list)
    ended: bool = False
    ended_at: float = 0.0  # time.monotonic() when the end was sent


class ScriptedRobot:
    """A robot publishing known sequences through `producer` (see the module docstring).

    producer: its `Producer`. ticks: robot samples per episode. dt: seconds between samples (its clock).
    """

    def __init__(self, producer: Producer, ticks: int = 40, dt: float = 0.05) -> None:
        self.producer = producer
        self.ticks = ticks
        self.dt = dt
        self.k = 0  # ticks sent so far (all episodes)
        self.episodes: list[Planned] = []
        self._in_episode = 0

    @property
    def name(self) -> str:
        """The robot id."""
        return self.producer.robot_id

    def tick(self) -> None:
        """Publish the next tick: the episode boundary if due, one humans and one robot sample."""
        p, t = self.producer, round(self.k * self.dt, 6)
        if not self.episodes:
            p.environment(WALLS, t=t)
        if self._in_episode == 0:
            n = len(self.episodes)
            ep = Planned(self.name, f"{self.name}-e{n:03d}")
            self.episodes.append(ep)
            p.task(25.0, 0.0, task_id=f"task-{n}", context=CONTEXT, t=t)
            p.start(ep.episode, t=t)
        ep = self.episodes[-1]
        p.humans([(1, 2.0 + 0.01 * self.k, 1.0, 0.0)], t=t)
        p.robot(0.01 * self.k, 0.0, 0.0, t=t, speed_x=0.2)
        ep.times.append(t)
        self.k += 1
        self._in_episode += 1
        if self._in_episode >= self.ticks:
            p.end("goal reached", t=t)
            ep.ended, ep.ended_at = True, time.monotonic()
            self._in_episode = 0

    def finish(self, min_ticks: int = 5) -> None:
        """End the open episode (if any), after at least `min_ticks` samples (a 1-frame episode is refused)."""
        while 0 < self._in_episode < min_ticks:
            self.tick()
        if self._in_episode and self.episodes:
            t = round((self.k - 1) * self.dt, 6)
            self.producer.end("goal reached", t=t)
            self.episodes[-1].ended, self.episodes[-1].ended_at = True, time.monotonic()
            self._in_episode = 0


class Runner:
    """Ticks `robots` at `rate` Hz (all robots each tick) on a thread until `stop()`, then ends their episodes."""

    def __init__(self, robots: Sequence[ScriptedRobot], rate: float = 20.0) -> None:
        self.robots = list(robots)
        self.rate = rate
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="scripted-robots", daemon=True)
        self.error: BaseException | None = None

    def start(self) -> Runner:
        """Start ticking; returns self."""
        self._thread.start()
        return self

    def _run(self) -> None:
        t0 = time.monotonic()
        k = 0
        try:
            while not self._stop.is_set():
                for r in self.robots:
                    r.tick()
                k += 1
                delay = k / self.rate - (time.monotonic() - t0)
                if delay > 0:
                    self._stop.wait(delay)
            for r in self.robots:
                r.finish()
        except BaseException as exc:  # surfaced by stop()
            self.error = exc

    def stop(self) -> None:
        """Stop ticking and end every open episode; re-raises an error of the ticking thread."""
        self._stop.set()
        self._thread.join(60)
        if self.error is not None:
            raise self.error


@dataclass
class ChaosReport:
    """What `check_archive` found (counts over all robots)."""

    sent: int = 0  # robot samples sent (one per frame)
    archived: int = 0  # of them, found as frames of an archived episode
    lost_reported: int = 0  # robot samples the archive says were lost (all streams if not told per stream)
    lost_silent: int = 0  # robot samples neither archived nor covered by a report
    episodes_sent: int = 0
    episodes_archived: int = 0
    episodes_lost: int = 0  # ended episodes with nothing archived
    split: int = 0  # sent episodes whose frames are in more than one archived episode
    merged: int = 0  # archived episodes holding frames of more than one sent episode
    renamed: int = 0  # archived under another id than the robot's
    scored: int = 0
    scored_twice: int = 0  # episodes with more than one distinct result (a re-published result is the same one)
    unscored: int = 0
    problems: list[str] = field(default_factory=list)

    def row(self) -> dict[str, int]:
        """The figures as a dict (without `problems`)."""
        return {k: v for k, v in self.__dict__.items() if k != "problems"}


def _archived(root: Path, fleet: str) -> list[tuple[str, str, list[float], int]]:
    """(robot, episode, frame times, lost_samples) of every closed episode of `fleet` in the archive."""
    layout = Layout(root)
    out = []
    for ref in layout.iter_closed(finishing=True):  # committed (JSON) episodes, final MCAP or not yet
        if ref.fleet != fleet:
            continue
        traj = json.loads(layout.trajectory_path(ref).read_text())
        times = [round(float(f["timestamp"]), 6) for f in traj.get("sequence", [])]
        try:  # the journal while its MCAP is being finished (it holds the close metadata too)
            close = read_episode(layout.closed_mcap(ref) or layout.mcap_path(ref)).meta.get("socnav.close", {})
        except ArchiveError:  # renamed to the final .mcap between the two calls
            close = read_episode(layout.mcap_path(ref)).meta.get("socnav.close", {})
        if close.get("lost_streams"):  # per stream: the ledger counts robot samples
            lost = int(json.loads(close["lost_streams"]).get("robot", 0))
        else:
            lost = int(close.get("lost_samples", "0") or 0)
        out.append((ref.robot, ref.episode, times, lost))
    return out


def _rejected_lost(root: Path, fleet: str) -> Counter[str]:
    """Robot samples of episodes that were not archived (too few frames), per robot: those reported lost
    into them, and those they held (the record counts them, with the reason the episode was refused)."""
    lost: Counter[str] = Counter()
    for ref, path in Layout(root).iter_rejected():
        if ref.fleet != fleet:
            continue
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        streams = record.get("lost_streams") or {}
        lost[ref.robot] += int(streams.get("robot", 0) if streams else record.get("lost_samples", 0) or 0)
        lost[ref.robot] += int((record.get("samples") or {}).get("robot", 0) or 0)
    return lost


def check_archive(root: str | Path, fleet: str, robots: Iterable[ScriptedRobot],
                  scores: Iterable[dict[str, Any]], model_id: str | None = None) -> ChaosReport:
    """Compare what `robots` sent with the archive at `root` and the collected score messages.

    root: the archive directory. fleet: the robots' fleet. robots: the scripted robots (their ledgers).
    scores: every `ScoreResult` received (as dicts). model_id: count only this model's scores (None: all).
    """
    rep = ChaosReport()
    planned = [e for r in robots for e in r.episodes]
    archived = _archived(Path(root), fleet)
    owner: dict[tuple[str, float], str] = {}
    for e in planned:
        rep.sent += len(e.times)
        rep.episodes_sent += 1
        for t in e.times:
            owner[(e.robot, t)] = e.episode
    seen: Counter[tuple[str, float]] = Counter()
    holders: dict[str, set[str]] = {}
    lost_by_robot: Counter[str] = Counter()
    for robot, episode, times, lost in archived:
        rep.episodes_archived += 1
        lost_by_robot[robot] += lost
        rep.lost_reported += lost
        sources = {owner[(robot, t)] for t in times if (robot, t) in owner}
        if len(sources) > 1:
            rep.merged += 1
            rep.problems.append(f"{robot}/{episode} holds frames of {sorted(sources)}")
        for s in sources:
            holders.setdefault(s, set()).add(episode)
            if s != episode:
                rep.renamed += 1
                rep.problems.append(f"frames of {s} archived as {robot}/{episode}")
        for t in times:
            seen[(robot, t)] += 1
    for robot, n in _rejected_lost(Path(root), fleet).items():  # reported in a not-archived episode's record
        lost_by_robot[robot] += n
        rep.lost_reported += n
    for e in planned:
        eps = holders.get(e.episode, set())
        if len(eps) > 1:
            rep.split += 1
            rep.problems.append(f"{e.robot}/{e.episode} split over {sorted(eps)}")
        if e.ended and not eps:
            rep.episodes_lost += 1
            rep.problems.append(f"{e.robot}/{e.episode} never archived")
    missing: Counter[str] = Counter()
    for e in planned:
        for t in e.times:
            if seen[(e.robot, t)]:
                rep.archived += 1
            else:
                missing[e.robot] += 1
    for robot, n in missing.items():
        silent = max(0, n - lost_by_robot[robot])
        rep.lost_silent += silent
        if silent:
            rep.problems.append(f"{robot}: {n} robot sample(s) missing, {lost_by_robot[robot]} reported lost")
    results = {(s["robot"], s["episode"], s.get("model_id"), s.get("worker"), s.get("scored_at"))
               for s in scores if s.get("fleet") == fleet and not s.get("provisional")
               and (model_id is None or s.get("model_id") == model_id)}
    counts = Counter((r, e) for r, e, *_ in results)  # distinct results: a re-published one counts once
    for robot, episode, _times, _lost in archived:
        n = counts.get((robot, episode), 0)
        rep.scored += n > 0
        rep.scored_twice += n > 1
        if n > 1:
            rep.problems.append(f"{robot}/{episode} scored {n} times")
        if not n:
            rep.unscored += 1
    return rep
