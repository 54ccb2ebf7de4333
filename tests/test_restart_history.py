"""Issue 9: a restarted aggregator on real Zenoh (two peer sessions on 127.0.0.1). Zenoh's history for the
late joiner replays the producers' caches in full; what the archive has handled already is dropped on
arrival (`Aggregator.handled_points`, `BusService.routing_callback(handled=)`), and the rest continues the
resumed episodes without a loss."""

from __future__ import annotations

import time

from socnav_stream.aggregator.assembly import Rules
from socnav_stream.aggregator.service import AggregatorService
from socnav_stream.producer import Producer
from socnav_stream.producer.scripted import Runner, ScriptedRobot, check_archive
from socnav_stream.testing import wait_until

F = "fleetH"


def test_a_restart_drops_the_handled_history_unqueued_and_loses_nothing(bus_pair, tmp_path):
    services, robots_session = bus_pair
    archive = tmp_path / "archive"
    rules = Rules(idle_timeout=5.0, flush_interval=0.2)
    robots = [ScriptedRobot(Producer(robots_session, F, f"r{i}"), ticks=200) for i in range(3)]
    first = AggregatorService(services, archive, key_exprs=[f"socnav/{F}/**"], rules=rules, ident="h1").start()
    runner = Runner(robots).start()
    second = None
    try:
        wait_until(lambda: min(r.k for r in robots) >= 60 and first.core.counters["samples"] >= 300, 30,
                   message="robots streaming into the first aggregator")
        first.stop()  # a clean stop: the open episodes stay resumable
        time.sleep(0.5)  # sent while no aggregator runs: recovered from the caches
        second = AggregatorService(services, archive, key_exprs=[f"socnav/{F}/**"], rules=rules,
                                   ident="h2").start()
        mark = min(r.k for r in robots)
        wait_until(lambda: min(r.k for r in robots) >= mark + 60, 30, message="robots streaming after the restart")
    finally:
        runner.stop()
    want = {(r.name, e.episode) for r in robots for e in r.episodes if e.ended}
    closed = lambda: {(ref.robot, ref.episode) for ref in second.core.layout.iter_closed()}  # noqa: E731
    wait_until(lambda: want <= closed(), 60, interval=0.2,
               message=lambda: f"episodes closed: {sorted(closed())} of {sorted(want)}")
    status = second.status().counters
    second.stop()
    rep = check_archive(archive, F, robots, [])
    assert status["history_skipped"] > 0, status  # the replayed history of the resumed episodes
    assert status["episodes_resumed"] == 3
    assert rep.lost_silent == 0 and rep.lost_reported == 0 and rep.archived == rep.sent, rep.problems
    assert (rep.episodes_lost, rep.split, rep.merged) == (0, 0, 0), rep.problems
