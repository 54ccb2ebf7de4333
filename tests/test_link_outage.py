"""The aggregator's own link outages (issue 9): while it has no transport at all (its router is down), idle and
robot-lost timeouts wait (at most `Rules.outage_grace`), and restart when the link returns, so the samples the
producers' caches recover land in their episodes. The core with a settable clock, the service's batch logic,
and a real router kill -9 longer than the idle timeout."""

from __future__ import annotations

import json
import os
import signal

from conftest import free_port, listening, spawn_cli, stop_proc

from socnav_stream.aggregator.assembly import Rules
from socnav_stream.aggregator.core import Aggregator
from socnav_stream.aggregator.service import AggregatorService
from socnav_stream.bus import open_session
from socnav_stream.bus.service import Inbound
from socnav_stream.producer import Producer
from socnav_stream.producer.scripted import Runner, ScriptedRobot, check_archive
from socnav_stream.testing import Clock, CollectingSink, wait_until
from socnav_stream.wire import keys
from socnav_stream.wire.messages import EpisodeClosed

F = "fleetL"
NOW = 1.7e9


def make(tmp_path, **rules):
    sink, clock = CollectingSink(), Clock(start=0.0, wall=NOW)
    rules = {"flush_interval": 0.0, "idle_timeout": 5.0, "lost_grace": 5.0, "outage_grace": 30.0, **rules}
    return Aggregator(tmp_path, sink, rules=Rules(**rules), clock=clock), sink


def put(agg, robot, stream, body, rx):
    agg.handle_sample(keys.stream(F, robot, stream), json.dumps(body).encode(), rx=rx)


def robot_sample(t):
    return {"t": t, "x": 0.0, "y": 0.0, "angle": 0.0}


def open_with_samples(agg, robot, n, rx0=0.0):
    put(agg, robot, "task", {"t": NOW, "task_id": "a", "x": 1.0, "y": 0.0}, rx0)
    put(agg, robot, "episode", {"t": NOW, "action": "start", "episode": f"{robot}-e1"}, rx0)
    for k in range(n):
        put(agg, robot, "robot", robot_sample(NOW + 0.1 * k), rx0 + 0.1 * k)


def closed(sink):
    return {c.robot: c for c in sink.decoded(EpisodeClosed, keys.ALL_CLOSED)}


def test_no_idle_or_lost_close_while_the_link_is_down_then_the_outage_grace_ends_it(tmp_path):
    agg, sink = make(tmp_path)
    open_with_samples(agg, "r1", 5)
    open_with_samples(agg, "r2", 5)
    agg.link_down(1.0)
    agg.robot_lost(F, "r1", now=1.1)  # the router took the robot's token with it
    for now in (6.0, 11.0, 20.0, 30.7):  # well beyond idle_timeout and lost_grace
        agg.tick(now)
    assert closed(sink) == {} and len(agg.open_episodes()) == 2
    assert agg.counters["link_downs"] == 1
    agg.link_down(2.0)  # a second report of the same outage changes nothing
    agg.tick(31.0)  # outage_grace (30 s) after the link went down: the usual rules again
    got = closed(sink)
    assert {r: c.reason for r, c in got.items()} == {"r1": "robot-lost", "r2": "idle-timeout"}
    assert agg.counters["link_downs"] == 1


def test_link_up_restarts_the_idle_clocks_and_lost_timers_and_recovered_samples_land_in_place(tmp_path):
    agg, sink = make(tmp_path)
    open_with_samples(agg, "r1", 5)
    open_with_samples(agg, "r2", 5)
    agg.link_down(0.5)
    agg.robot_lost(F, "r1", now=0.6)
    agg.robot_lost(F, "r2", now=0.6)
    agg.tick(12.0)
    agg.link_up(12.0)  # a 11.5 s outage, longer than idle_timeout and lost_grace
    agg.robot_alive(F, "r2", now=12.2)  # r2's token is back, r1's is not
    agg.tick(16.8)
    assert closed(sink) == {}  # clocks restarted at 12.0: nothing is due before 17.0
    for k in range(5, 15):  # r2's samples of the outage, recovered from its producer's cache
        put(agg, "r2", "robot", robot_sample(NOW + 0.1 * k), 16.9)
    agg.tick(17.1)
    assert {r: c.reason for r, c in closed(sink).items()} == {"r1": "robot-lost"}  # lost_grace from link-up
    agg.tick(21.5)
    assert "r2" not in closed(sink)  # its recovered samples count for its idle clock
    put(agg, "r2", "episode", {"t": NOW + 1.5, "action": "end", "reason": "done"}, 21.6)
    ep = closed(sink)["r2"]
    assert ep.reason == "done" and ep.frames == 15 and ep.late_samples == 0
    assert agg.counters["outside_episode"] == 0


def test_a_robot_not_heard_from_since_the_link_came_back_gets_the_outage_grace_not_the_idle_timeout(tmp_path):
    """With many robots the routes to some producers come back seconds after the aggregator's own link: a
    robot heard from since the reconnection is back on `idle_timeout`; one not heard from waits up to
    `outage_grace` from the reconnection, then closes as idle."""
    agg, sink = make(tmp_path)
    open_with_samples(agg, "r1", 5)
    open_with_samples(agg, "r2", 5)
    agg.link_down(0.5)
    agg.link_up(3.0)
    put(agg, "r2", "robot", robot_sample(NOW + 0.5), 3.5)  # r2 is heard from again, r1 is not
    agg.tick(8.6)
    assert {r: c.reason for r, c in closed(sink).items()} == {"r2": "idle-timeout"}  # 5 s after its sample
    agg.tick(32.9)
    assert "r1" not in closed(sink)  # unheard: `outage_grace` (30 s) from the reconnection
    for k in range(5, 25):  # its samples of the outage, recovered late
        put(agg, "r1", "robot", robot_sample(NOW + 0.1 * k), 32.95)
    agg.tick(37.0)
    assert "r1" not in closed(sink)  # heard from: the usual idle clock from its samples
    agg.tick(38.0)
    ep = closed(sink)["r1"]
    assert ep.reason == "idle-timeout" and ep.frames == 25 and agg.counters["outside_episode"] == 0


def test_a_token_back_after_a_loss_restarts_the_idle_clock(tmp_path):
    """The robot's own link flapped (the aggregator's did not): its cache needs time to deliver the gap."""
    agg, sink = make(tmp_path)
    open_with_samples(agg, "r1", 5)
    agg.robot_lost(F, "r1", now=1.0)
    agg.robot_alive(F, "r1", now=4.0)
    agg.tick(8.8)
    assert closed(sink) == {}
    agg.tick(9.1)
    assert {r: c.reason for r, c in closed(sink).items()} == {"r1": "idle-timeout"}


def test_link_up_without_link_down_changes_nothing(tmp_path):
    agg, sink = make(tmp_path)
    open_with_samples(agg, "r1", 5)
    agg.link_up(3.0)  # the first transport event of a session (history): not a reconnection
    agg.tick(5.5)
    assert {r: c.reason for r, c in closed(sink).items()} == {"r1": "idle-timeout"}
    assert agg.counters.get("link_downs", 0) == 0


def test_the_service_routes_link_items_to_the_core_and_reports_the_link_state(tmp_path):
    svc = AggregatorService(None, tmp_path, rules=Rules(flush_interval=0.0), ident="agg-link")
    svc.core.publish = CollectingSink()

    def link(n, rx):
        return Inbound("link", "zid", b"", rx, int((NOW + rx) * 1e9), n)

    svc.handle_batch([link(1, 0.0)])
    assert svc.status().counters["link_down"] == 0 and svc.status().counters["link_transports"] == 1
    svc.handle_batch([link(0, 1.0)])
    st = svc.status().counters
    assert (st["link_down"], st["link_transports"], st["link_downs"]) == (1, 0, 1)
    assert svc.core.machine.link_down_at == 1.0
    assert svc._order.hold == 30.0  # the reorder buffer waits for the caches' recovery burst
    svc.handle_batch([link(1, 4.0)])
    st = svc.status().counters
    assert (st["link_down"], st["link_transports"], st["link_downs"]) == (0, 1, 1)
    svc.tick(33.9)
    assert svc._order.hold == 30.0  # still recovering: outage_grace after the link returned
    svc.tick(34.0)
    assert svc._order.hold == svc._base_hold


def test_a_robot_whose_samples_wait_in_the_reorder_buffer_is_neither_idle_nor_lost(tmp_path):
    agg, sink = make(tmp_path)
    open_with_samples(agg, "r1", 5)
    open_with_samples(agg, "r2", 5)
    agg.robot_lost(F, "r2", now=1.0)
    for now in (3.0, 20.0, 40.0):  # its messages still wait for a gap to be recovered (however long)
        agg.robot_waiting(F, "r1", now)
        agg.robot_waiting(F, "r2", now)
        agg.tick(now + 4.9)
    assert closed(sink) == {}
    agg.tick(45.1)  # nothing waits any more: the usual clocks from the last wait
    assert {r: c.reason for r, c in closed(sink).items()} == {"r1": "idle-timeout", "r2": "robot-lost"}


def test_router_kill9_longer_than_idle_timeout_and_lost_grace_loses_nothing(tmp_path):
    """A real router kill -9 while robots stream, the outage longer than the aggregator's idle timeout and
    lost grace: the aggregator sees its link go down and up, no episode closes early, and every sample the
    robots sent during the outage is recovered from their caches into its own episode."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = spawn_cli("router", "--listen", ep)
    svc = session = agg_session = None
    got: list[EpisodeClosed] = []
    try:
        wait_until(lambda: listening(port), 30, message="the router listening")
        agg_session = open_session(mode="client", connect=[ep])
        rules = Rules(idle_timeout=2.0, lost_grace=1.0, flush_interval=0.5)
        svc = AggregatorService(agg_session, tmp_path / "archive", rules=rules, ident="agg-link",
                                on_closed=got.append).start()
        down = lambda: svc.core.machine.link_down_at is not None  # noqa: E731
        wait_until(lambda: svc._transports == 1, 30, message="the aggregator's link")
        session = open_session(mode="client", connect=[ep])
        robots = [ScriptedRobot(Producer(session, F, f"r{i}"), ticks=120) for i in range(2)]
        runner = Runner(robots).start()
        try:
            ticks = lambda: min(r.k for r in robots)  # noqa: E731
            wait_until(lambda: ticks() >= 30, 30, message="robots streaming")
            os.killpg(router.pid, signal.SIGKILL)
            router.wait(30)
            stop_proc(router)
            wait_until(down, 30, message="the link seen down")
            mark = ticks()  # 4 s of samples sent while the router is down: longer than idle + lost grace
            wait_until(lambda: ticks() >= mark + 80, 30, message="a 4 s outage")
            router = spawn_cli("router", "--listen", ep)
            wait_until(lambda: not down(), 40, message="the link seen up again")
            mark = ticks()
            wait_until(lambda: ticks() >= mark + 20, 30, message="robots streaming after the outage")
        finally:
            runner.stop()
        want = {(r.name, e.episode) for r in robots for e in r.episodes if e.ended}
        wait_until(lambda: want <= {(c.robot, c.episode) for c in list(got)}, 60, interval=0.2,
                   message=lambda: f"episodes closed: {sorted((c.robot, c.episode) for c in got)} of {sorted(want)}")
        counters = dict(svc.counters)
    finally:
        if svc is not None:
            svc.stop()  # every close finished (final MCAP files) before the archive is checked
        for s in (session, agg_session):
            if s is not None:
                s.close()
        stop_proc(router)
    rep = check_archive(tmp_path / "archive", F, robots, [])
    assert counters["link_downs"] == 1
    assert counters["outside_episode"] == 0 and counters["late"] == 0, counters
    assert {c.reason for c in got} == {"goal reached"}, [(c.episode, c.reason) for c in got]
    assert rep.lost_silent == 0 and rep.lost_reported == 0 and rep.archived == rep.sent, rep.problems
    assert (rep.episodes_lost, rep.split, rep.merged, rep.renamed) == (0, 0, 0, 0), rep.problems


def test_no_timeout_fires_while_a_stopping_service_drains_its_queues(tmp_path):
    """On stop the subscriptions go first and the queues drain: nothing new can arrive, so every robot
    would look idle. A drain that takes longer than the idle timeout (a SIGTERM under load took 35 s)
    closed episodes early and dropped the rest of their samples; timeouts now wait for the next run."""
    svc = AggregatorService(None, tmp_path, rules=Rules(flush_interval=0.0, idle_timeout=5.0), ident="agg-stop")
    svc.core.publish = sink = CollectingSink()
    svc.core.clock = Clock(start=0.0, wall=NOW)
    open_with_samples(svc.core, "r1", 5)
    svc._stopping.set()  # what `stop()` sets once the subscriptions are undeclared
    svc.tick(60.0)
    assert closed(sink) == {} and svc.core.robots[(F, "r1")].episode is not None
    svc._stopping.clear()
    svc.tick(61.0)
    assert {r: c.reason for r, c in closed(sink).items()} == {"r1": "idle-timeout"}
