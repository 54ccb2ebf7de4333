"""The catalogue wired into the services (issue 13.5, issue 9.3), on real Zenoh (127.0.0.1) and real SQLite:
the aggregator indexes every closed episode at close, each (re-)announcement and every score; a catalogue
that cannot be reached never stops ingest (it is counted, and rebuilt from the files later); the worker's
catch-up reads the catalogue instead of walking the archive; `export fleet-log --catalogue` records scores."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from conftest import free_port
from ratekit import build_archive, write_episode

from socnav_stream.aggregator.service import AggregatorService
from socnav_stream.archive import Layout
from socnav_stream.bus import BusService
from socnav_stream.catalogue import Catalogue
from socnav_stream.catalogue.schema import scores
from socnav_stream.catalogue.sink import CatalogueSink, catalogue_target
from socnav_stream.context.table import demo_table
from socnav_stream.producer.simulate import make_fleet, run_fleet
from socnav_stream.sn26.scorer import Scorer
from socnav_stream.testing import CollectingSink, wait_until
from socnav_stream.wire import keys
from socnav_stream.wire.codec import encode
from socnav_stream.wire.messages import EpisodeClosed, ScoreResult
from socnav_stream.worker.core import ScoringCore
from socnav_stream.worker.service import WorkerService

FLEET = "catw"


def _simulate(session: Any, seconds: float) -> None:
    fleet = make_fleet(session, 2, seed=11, fleet=FLEET)
    run_fleet(fleet, seconds, rate=None)
    for r in fleet:
        r.producer.close()


def _score(fleet: str, robot: str, episode: str, model: str = "m-test", value: float = 0.5) -> ScoreResult:
    return ScoreResult(fleet=fleet, robot=robot, episode=episode, model_id=model, flavour="sn26-gru",
                       training_data="test", feature_mode="reference", score=value, scored_at=time.time(),
                       worker="test-worker")


def test_aggregator_indexes_closed_announced_and_scored_episodes(tmp_path: Path, bus_pair: Any) -> None:
    services, robots = bus_pair
    archive = tmp_path / "archive"
    closed = CollectingSink()
    sub = robots.declare_subscriber(f"socnav/{FLEET}/*/episodes/*/closed", closed.on_sample)
    agg = AggregatorService(services, archive, key_exprs=[f"socnav/{FLEET}/**"], ident="cw-agg",
                            catalogue=catalogue_target(None, archive)).start()
    try:
        _simulate(robots, 90.0)
        agg.close_open("test stopped").wait(30)

        def indexed_all() -> tuple[set[str], dict[str, Any]] | None:
            announced = {m.episode for m in closed.decoded(EpisodeClosed)}
            with Catalogue.open(archive) as cat:
                rows = {r.episode: r for r in cat.query(fleet=FLEET)}
            ok = len(announced) >= 2 and all(e in rows and rows[e].state == "announced" for e in announced)
            return (announced, rows) if ok else None

        # the catalogue is written off the processing thread: each announced episode shows up in it
        def what() -> str:
            with Catalogue.open(archive) as cat:
                states = {r.episode: r.state for r in cat.query(fleet=FLEET)}
            sent = sorted(m.episode for m in closed.decoded(EpisodeClosed))
            counts = {k: v for k, v in agg.counters.items() if v}
            return f"announced episodes in the catalogue (announced {sent}, catalogue {states}, counters {counts})"

        announced, rows = wait_until(indexed_all, timeout=60, message=what)
        assert all(rows[e].announce_count >= 1 and rows[e].frames > 0 and rows[e].mcap_size for e in announced)
        # a published score is recorded through the aggregator's record_score path
        first = sorted(announced)[0]
        row = rows[first]
        publisher = BusService(robots, role="worker", ident="cw-scorer", publish_status=False, token=False)
        assert publisher.publish(keys.score(row.fleet, row.robot, first), encode(_score(row.fleet, row.robot, first)))
        wait_until(lambda: agg.counters["scores_recorded"] >= 1, timeout=20, message="the score recorded")
        assert agg.catalogue.flush(30)

        def indexed() -> Any:
            with Catalogue.open(archive) as cat:
                r = cat.get(row.fleet, row.robot, first)
            return r if r is not None and r.state_for("m-test") == "scored" and r.mcap_sha256 else None

        got = wait_until(indexed, timeout=30, message="score and file hashes in the catalogue")
        assert got.scores["m-test"]["score"] == 0.5
        with Catalogue.open(archive) as cat:
            assert {r.episode for r in cat.unscored("m-test")} == {r.episode for r in cat.query()} - {first}
    finally:
        agg.stop()
        sub.undeclare()
    assert agg.counters["catalogue_errors"] == 0 and agg.counters["catalogue_written"] > 0


def test_aggregator_and_worker_share_a_postgresql_catalogue(tmp_path: Path, bus_pair: Any, pg_server: str) -> None:
    services, robots = bus_pair
    archive = tmp_path / "archive"
    kx = [f"socnav/{FLEET}/**"]
    scorer = Scorer(context_table=demo_table())
    agg = AggregatorService(services, archive, key_exprs=kx, ident="pg-agg", catalogue=pg_server).start()
    worker = WorkerService(services, scorer, key_exprs=kx, archive=archive, ident="pg-worker", catalogue=pg_server,
                           join_grace=0.0).start()
    try:
        _simulate(robots, 90.0)
        agg.close_open("test stopped").wait(30)

        def all_scored() -> dict[str, Any] | None:
            with Catalogue.open(pg_server, archive_root=archive) as cat:
                rows = {r.episode: r for r in cat.query(fleet=FLEET)}
            archived = {ref.episode for ref in Layout(archive).iter_closed()}
            ok = len(archived) >= 2 and set(rows) == archived and all(
                r.state_for(scorer.info.model_id) == "scored" for r in rows.values())
            return rows if ok else None

        rows = wait_until(all_scored, timeout=60, message="every archived episode scored in the PostgreSQL catalogue")
    finally:
        worker.stop()
        agg.stop()
    assert all(r.archive_root == str(archive.resolve()) and r.mcap_path and not r.mcap_path.startswith("/")
               for r in rows.values())
    assert agg.counters["catalogue_errors"] == 0 and worker.core.counters["catalogue_errors"] == 0


def test_an_unreachable_catalogue_never_stops_ingest(tmp_path: Path, bus_pair: Any) -> None:
    services, robots = bus_pair
    archive = tmp_path / "archive"
    dead = f"postgresql://nobody@127.0.0.1:{free_port()}/none"
    agg = AggregatorService(services, archive, key_exprs=[f"socnav/{FLEET}/**"], ident="cw-agg2",
                            catalogue=dead).start()
    try:
        _simulate(robots, 60.0)
        agg.close_open("test stopped").wait(30)
        wait_until(lambda: agg.counters["episodes_closed"] >= 1 and agg.counters["catalogue_errors"] >= 1,
                   timeout=60, message="episodes archived while the catalogue fails")
    finally:
        agg.stop()
    layout = Layout(archive)
    archived = {ref.episode for ref in layout.iter_closed()}
    assert len(archived) == agg.counters["episodes_closed"]
    with Catalogue.open(archive) as cat:  # the index is rebuilt from the files
        cat.rebuild(layout)
        assert {r.episode for r in cat.query()} == archived


def test_worker_catch_up_asks_the_catalogue_and_records_its_scores(tmp_path: Path) -> None:
    root = tmp_path / "archive"
    layout = build_archive(root, 4, scores={0: {"old-model": 0.3}})  # catalogued
    write_episode(layout, "fleetA", "r9", "e9", time.time() - 3600)  # archived, not catalogued
    scorer = Scorer(context_table=demo_table())
    from socnav_stream.archive import ScoreStore

    out = CollectingSink()
    walker = ScoringCore(scorer, out, ident="w-walk", scores=ScoreStore(layout), catch_up_min_age=0)
    assert walker.catch_up() == 5  # no catalogue: the whole archive is walked
    sink = CatalogueSink(root, archive_root=root).start()
    try:
        core = ScoringCore(scorer, out, ident="w-cat", scores=ScoreStore(layout), catch_up_min_age=0,
                           catalogue=sink)
        wait_until(lambda: sink.catalogue is not None, timeout=30, message="the catalogue open")
        assert core.catch_up() == 4  # the catalogue's unscored rows (e9 comes with the next sync)
        assert core.run(backlog_batches=10) == 4
        assert sink.flush(30)
        with Catalogue.open(root) as cat:
            rows = {r.episode: r for r in cat.query()}
        assert all(scorer.info.model_id in rows[e].scores for e in ("e0", "e1", "e2", "e3"))
        assert set(rows["e0"].scores) == {"old-model", scorer.info.model_id}  # beside the old score
        assert core.catch_up() == 0  # nothing twice
    finally:
        sink.stop()


def test_fleet_log_exporter_writes_scores_into_the_catalogue(tmp_path: Path, bus_pair: Any) -> None:
    from exporters.fleet_log import FleetLogExporter

    a, b = bus_pair
    db = tmp_path / "cat.sqlite"
    exp = FleetLogExporter(a, tmp_path / "log", catalogue=str(db), join_wait=0.0).start()
    try:
        publisher = BusService(b, role="worker", ident="cw-w", publish_status=False, token=False)
        wait_until(lambda: publisher.publish(keys.score("fa", "r1", "ep1"), encode(_score("fa", "r1", "ep1")))
                   and exp.counters["written"] >= 1, timeout=20, interval=0.2, message="the exporter wrote")
        assert exp.catalogue is not None and exp.catalogue.flush(30)
        with Catalogue.open(db) as cat, cat.engine.connect() as conn:
            got = conn.execute(sa.select(scores.c.episode, scores.c.model_id, scores.c.score)).all()
        assert [tuple(r) for r in got] == [("ep1", "m-test", 0.5)]
    finally:
        exp.stop()


def test_sink_failures_are_counted_never_raised(tmp_path: Path) -> None:
    counters: dict[str, int] = {}
    sink = CatalogueSink(f"postgresql://nobody@127.0.0.1:{free_port()}/none", counters=counters,
                         queue_size=3).start()
    try:
        for i in range(10):  # never raises, never blocks
            sink.score(_score("fa", "r1", f"e{i}"))
        assert counters["catalogue_dropped"] >= 7
        wait_until(lambda: counters["catalogue_errors"] >= 1, timeout=30, message="the failure counted")
        assert sink.unscored("m") is None
    finally:
        sink.stop(timeout=1)
    assert not any(t.name.endswith("-catalogue") for t in threading.enumerate())


@pytest.mark.parametrize("value", ["mysql://x@h/db", "ftp://x"])
def test_cli_refuses_an_unsupported_catalogue_url(value: str, capsys: pytest.CaptureFixture[str]) -> None:
    from socnav_stream.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["aggregator", "--archive", "/tmp", "--catalogue", value])
    assert exc.value.code == 2 and "unsupported catalogue URL" in capsys.readouterr().err
