"""Chaos with real processes on 127.0.0.1 (issue 9): aggregator SIGTERM / kill -9 at random moments, router
kill -9 outages, a kill after archive close, a worker kill. Robots stream known sequences
(`producer.scripted`) with `zenoh.ext` advanced publishers; `check_archive` compares what they sent with
the archive: nothing lost silently, no episode lost, split or merged, every closed episode scored once."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from typing import Any

import pytest
from conftest import free_port, listening, stop_proc

from socnav_stream.bus import open_session
from socnav_stream.bus.advanced import CachePolicy
from socnav_stream.producer import Producer
from socnav_stream.producer.scripted import Runner, ScriptedRobot, check_archive
from socnav_stream.testing import wait_until
from socnav_stream.wire import keys
from socnav_stream.worker.assign import rendezvous_owner

AGG = "agg-chaos"


class Cluster:
    """A router, an aggregator and workers as separate processes, plus a watching client session."""

    def __init__(self, tmp_path: Any, model: str) -> None:
        self.port = free_port()
        self.ep = f"tcp/127.0.0.1:{self.port}"
        self.archive = tmp_path / "archive"
        self.model = model
        self.logdir = tmp_path / "logs"  # stderr of every process (a pipe nobody reads could fill and block it)
        self.logdir.mkdir()
        self._spawned = 0
        self.router = self._router()
        self.aggregator: Any = None
        self.workers: dict[str, Any] = {}
        self.logs: list[str] = []
        self.watch = open_session(mode="client", connect=[self.ep])
        self.closed: list[dict[str, Any]] = []
        self.scores: list[dict[str, Any]] = []
        self.score_seen: dict[tuple[str, str, str], float] = {}
        self.closed_seen: dict[tuple[str, str, str], float] = {}
        self.watch.declare_subscriber(keys.ALL_CLOSED, self._on_closed)
        self.watch.declare_subscriber(keys.ALL_SCORES, self._on_score)

    def _on_closed(self, sample: Any) -> None:
        c = json.loads(sample.payload.to_bytes())
        self.closed.append(c)
        self.closed_seen.setdefault((c["fleet"], c["robot"], c["episode"]), time.monotonic())

    def _on_score(self, sample: Any) -> None:
        s = json.loads(sample.payload.to_bytes())
        self.scores.append(s)
        self.score_seen.setdefault((s["fleet"], s["robot"], s["episode"]), time.monotonic())

    def spawn(self, *args: str) -> Any:
        """`socnav ARGS...` in its own process group, stderr into a log file of `logdir`."""
        self._spawned += 1
        path = self.logdir / f"{self._spawned:03d}-{args[0]}.log"
        with open(path, "wb") as err:
            proc = subprocess.Popen([sys.executable, "-m", "socnav_stream.cli", *args], stdout=subprocess.DEVNULL,
                                    stderr=err, start_new_session=True)
        proc.log_path = path
        return proc

    def read_logs(self) -> str:
        """Everything the processes wrote to stderr so far."""
        return "".join(p.read_text(errors="replace") for p in sorted(self.logdir.glob("*.log")))

    def _router(self) -> Any:
        proc = self.spawn("router", "--listen", self.ep)
        wait_until(lambda: listening(self.port), 30, message=f"the router listening on {self.ep}")
        return proc

    def alive(self, role: str, ident: str) -> bool:
        return any(r.ok is not None for r in self.watch.liveliness().get(keys.alive(role, ident), timeout=1.0))

    def start_aggregator(self) -> None:
        self.aggregator = self.spawn("aggregator", "--archive", str(self.archive), "--connect", self.ep, "--id", AGG,
                                    "--idle-timeout", "60", "--flush-interval", "0.5", "--announce-retry", "2",
                                    "--announce-retry-max", "4")
        wait_until(lambda: self.alive("aggregator", AGG), 40, message="the aggregator's liveliness token")

    def kill_aggregator(self, sig: int) -> None:
        os.killpg(self.aggregator.pid, sig)
        self.aggregator.wait(60)

    def start_worker(self, ident: str) -> None:
        self.workers[ident] = self.spawn("worker", "--model", self.model, "--connect", self.ep, "--id", ident)
        wait_until(lambda: self.alive("worker", ident), 40, message=f"worker {ident}'s liveliness token")

    def kill_router(self) -> None:
        os.killpg(self.router.pid, signal.SIGKILL)
        self.router.wait(30)

    def restart_router(self) -> None:
        self.router = self._router()

    def close(self) -> None:
        for p in [self.aggregator, *self.workers.values()]:
            if p is not None:
                stop_proc(p)
        self.watch.close()
        stop_proc(self.router)
        self.logs.append(self.read_logs())


@pytest.fixture
def cluster(tmp_path, small_model):
    c = Cluster(tmp_path, str(small_model[0]))
    try:
        yield c
    finally:
        c.close()
    assert "Traceback" not in "".join(c.logs), c.logs


def _robots(session: Any, fleet: str, n: int, cache: CachePolicy | None = None, ticks: int = 40) -> list[ScriptedRobot]:
    return [ScriptedRobot(Producer(session, fleet, f"r{i}", cache=cache), ticks=ticks) for i in range(n)]


def _ticks(robots: list[ScriptedRobot]) -> int:
    return min(r.k for r in robots)


def _settle(c: Cluster, robots: list[ScriptedRobot], fleet: str, timeout: float = 90.0) -> None:
    """Wait until every ended episode of `robots` is archived and scored."""
    want = {(fleet, e.robot, e.episode) for r in robots for e in r.episodes if e.ended}

    def done() -> bool:
        scored = {k for k in c.score_seen if k[0] == fleet}
        return want <= scored

    def why() -> str:
        rep = check_archive(c.archive, fleet, [r for r in robots], c.scores)
        missing = sorted(want - set(c.score_seen))
        return (f"every ended episode of {fleet} archived and scored ({len(want)}); not scored: {missing[:8]}; "
                f"archive: {rep.row()} {rep.problems[:8]}")

    wait_until(done, timeout, interval=0.2, message=why)


def _assert_clean(rep: Any, lossless: bool) -> None:
    assert rep.lost_silent == 0, rep.problems
    # with losses allowed (a cache shorter than the outage), a whole episode sent while the aggregator was
    # down may be gone: then every one of its samples is among those reported lost (lost_silent above)
    assert (rep.episodes_lost if lossless else 0, rep.split, rep.merged, rep.renamed) == (0, 0, 0, 0), rep.problems
    assert rep.scored_twice == 0 and rep.unscored == 0, rep.problems
    if lossless:
        assert rep.archived == rep.sent and rep.lost_reported == 0, rep.row()


def _kill_and_restart_at_random_moments(c: Cluster, robots: list[ScriptedRobot], seed: int = 9) -> None:
    """10 aggregator stops (SIGTERM and kill -9 in random order, each 0.2 .. 1.5 s of streaming after the
    restarted aggregator's token is up), then 1 s more of streaming, then the robots end their episodes."""
    rng = random.Random(seed)
    runner = Runner(robots).start()
    sigs = [signal.SIGTERM, signal.SIGKILL] * 5
    rng.shuffle(sigs)
    try:
        for sig in sigs:
            due = _ticks(robots) + rng.randint(4, 30)
            wait_until(lambda d=due: _ticks(robots) >= d, 30, message="robots streaming")
            c.kill_aggregator(sig)
            c.start_aggregator()
        mark = _ticks(robots)
        wait_until(lambda: _ticks(robots) >= mark + 20, 30, message="robots streaming after the last restart")
    finally:
        runner.stop()


def test_aggregator_sigterm_and_kill9_at_random_moments(cluster):
    """10 aggregator stops (SIGTERM and kill -9 in random order, at random moments) with 3 robots streaming
    with the default 30 s cache: nothing is lost, no episode is lost, split or merged, each scored once."""
    c = cluster
    c.start_worker("w-chaos")
    c.start_aggregator()
    session = open_session(mode="client", connect=[c.ep])
    robots = _robots(session, "chaosA", 3)
    _kill_and_restart_at_random_moments(c, robots)
    _settle(c, robots, "chaosA")
    rep = check_archive(c.archive, "chaosA", robots, c.scores)
    session.close()
    print("aggregator kills, 30 s cache:", rep.row())
    _assert_clean(rep, lossless=True)


def test_a_short_cache_robot_s_losses_across_aggregator_kills_are_reported(cluster):
    """The same kills with a robot whose cache holds 0.25 s: what its cache no longer held while no
    aggregator processed it is lost, and every such sample is reported (error record, `lost_samples` of an
    archived episode or of a not-archived episode's record), also when no run ever archived anything of it
    (each restarted run killed while it still held the robot's first items for ordering): its first
    message (order counter 0) tells that its streams count from 0."""
    c = cluster
    c.start_worker("w-chaos")
    c.start_aggregator()
    session = open_session(mode="client", connect=[c.ep])
    robots = _robots(session, "chaosB", 1, CachePolicy(seconds=0.25, rate=20.0))
    _kill_and_restart_at_random_moments(c, robots)
    last = robots[0].episodes[-1].episode  # sent after the last restart: within the cache, so archived
    wait_until(lambda: any(x["fleet"] == "chaosB" and x["episode"] == last for x in c.closed), 60,
               message=f"the last episode {last} archived")
    wait_until(lambda: not list(c.archive.glob("chaosB/*/*/*.active")), 60, message="every episode closed")

    def scored() -> bool:  # every archived episode of the robot scored
        archived = {p.name[:-len(".mcap")] for p in c.archive.glob("chaosB/*/*/*.mcap")}
        return archived <= {k[2] for k in c.score_seen if k[0] == "chaosB"}

    wait_until(scored, 90, interval=0.2, message="every archived episode of chaosB scored")
    rep = check_archive(c.archive, "chaosB", robots, c.scores)
    session.close()
    print("aggregator kills, 0.25 s cache:", rep.row())
    _assert_clean(rep, lossless=False)


def test_router_kill9_outages_of_1_3_and_7_s_lose_nothing(cluster):
    """Router kill -9 with outages of 1, 3 and 7 s (20 Hz robots): every sample recovered from the producers'
    caches, every episode archived once and scored once. The aggregator has no transport during an outage
    (`link_downs`): its idle and robot-lost timeouts wait, so the recovered samples land in their episodes."""
    c = cluster
    c.start_worker("w-chaos")
    c.start_aggregator()
    session = open_session(mode="client", connect=[c.ep])
    robots = _robots(session, "chaosR", 3)
    runner = Runner(robots).start()
    try:
        for outage in (1, 3, 7):
            mark = _ticks(robots)
            wait_until(lambda m=mark: _ticks(robots) >= m + 25, 30, message="robots streaming")
            c.kill_router()
            mark = _ticks(robots)  # the outage lasts while the robots send `outage` s of samples
            wait_until(lambda m=mark, o=outage: _ticks(robots) >= m + 20 * o, 30, message=f"a {outage} s outage")
            c.restart_router()
            wait_until(lambda: c.alive("aggregator", AGG) and c.alive("robot", "**"), 40,
                       message="aggregator and robots reconnected")
        mark = _ticks(robots)
        wait_until(lambda: _ticks(robots) >= mark + 20, 30, message="robots streaming after the last outage")
    finally:
        runner.stop()
    _settle(c, robots, "chaosR")
    rep = check_archive(c.archive, "chaosR", robots, c.scores)
    session.close()
    print("router outages 1/3/7 s:", rep.row())
    _assert_clean(rep, lossless=True)


def test_kill_between_archive_close_and_announce_is_scored_after_restart(cluster):
    """An episode archived while no worker listened (its announcement reached nobody), then kill -9 of the
    aggregator: with a worker running, the restarted aggregator re-announces it and it is scored once."""
    c = cluster
    c.start_aggregator()
    session = open_session(mode="client", connect=[c.ep])
    robots = _robots(session, "chaosC", 1, ticks=20)
    for _ in range(20):
        robots[0].tick()
    wait_until(lambda: any(x["episode"] == "r0-e000" for x in c.closed), 30, message="the episode closed")
    c.kill_aggregator(signal.SIGKILL)
    c.start_worker("w-chaos")
    t0 = time.monotonic()
    c.start_aggregator()
    wait_until(lambda: ("chaosC", "r0", "r0-e000") in c.score_seen, 30, message="the episode scored")
    took = c.score_seen[("chaosC", "r0", "r0-e000")] - t0
    print(f"scored {took:.2f} s after the aggregator restart")
    rep = check_archive(c.archive, "chaosC", robots, c.scores)
    session.close()
    _assert_clean(rep, lossless=True)


def test_worker_kill9_its_episodes_are_taken_by_another_worker(cluster):
    """Two workers; kill -9 of one: the episodes it would have scored are scored by the other, once each."""
    c = cluster
    c.start_worker("w1")
    c.start_worker("w2")
    c.start_aggregator()
    session = open_session(mode="client", connect=[c.ep])
    robots = _robots(session, "chaosW", 3, ticks=20)
    runner = Runner(robots).start()
    try:
        wait_until(lambda: len({k for k in c.score_seen if k[0] == "chaosW"}) >= 3, 40, message="first scores")
        os.killpg(c.workers["w1"].pid, signal.SIGKILL)
        c.workers.pop("w1").wait(30)
        killed = time.monotonic()
        mark = _ticks(robots)
        wait_until(lambda: _ticks(robots) >= mark + 80, 30, message="robots streaming after the worker kill")
    finally:
        runner.stop()
    _settle(c, robots, "chaosW")
    rep = check_archive(c.archive, "chaosW", robots, c.scores)
    session.close()
    _assert_clean(rep, lossless=True)
    taken = [k for k, t in c.closed_seen.items() if k[0] == "chaosW" and t > killed
             and rendezvous_owner(["w1", "w2"], *k) == "w1"]
    assert taken, "no episode closed after the kill hashed to the dead worker"
    by = {(s["fleet"], s["robot"], s["episode"]): s["worker"] for s in c.scores}
    assert {by[k] for k in taken} == {"w2"}
    delays = [c.score_seen[k] - c.closed_seen[k] for k in taken]
    print(f"dead worker's episodes scored by w2 {min(delays):.2f}..{max(delays):.2f} s after their announcement")
