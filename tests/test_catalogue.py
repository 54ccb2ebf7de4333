"""The episode catalogue (SQLite and a real PostgreSQL server), `socnav ls/info`, `catalogue rebuild`,
`archive prune`, and `.mcap` input to the file commands.

Archives are built with the real archive writer from samples the real producer SDK emits
(`testing.samples_from_trajectory`) and trajectories assembled by the aggregator's own `EpisodeBuilder`.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa

from socnav_stream.aggregator.assembly import EpisodeBuilder, Rules
from socnav_stream.archive import EpisodeWriter, Layout, ScoreStore
from socnav_stream.catalogue import SCHEMA_VERSION, SQLITE_NAME, Catalogue, parse_size
from socnav_stream.cli import main
from socnav_stream.errors import CatalogueError
from socnav_stream.sim import example_trajectory
from socnav_stream.testing import samples_from_trajectory
from socnav_stream.wire import keys
from socnav_stream.wire.codec import decode
from socnav_stream.wire.messages import STREAM_MODELS

DAY = 86400.0
NOW = time.time()
MODEL_A, MODEL_B = "sn26-demo-a", "sn26-demo-b"


# ---------------------------------------------------------------- fixtures

_db_counter = [0]


@pytest.fixture
def pg_url(pg_server: str) -> str:
    """A fresh, empty database on the session's PostgreSQL server."""
    import psycopg

    _db_counter[0] += 1
    name = f"cat_{os.getpid()}_{_db_counter[0]}"
    with psycopg.connect(pg_server, autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return pg_server.rsplit("/", 1)[0] + "/" + name


@pytest.fixture(params=["sqlite", "postgresql"])
def backend(request: pytest.FixtureRequest, tmp_path: Path) -> tuple[str, str | None]:
    """(archive root, catalogue URL or None for the embedded SQLite file)."""
    root = tmp_path / "archive"
    root.mkdir()
    if request.param == "sqlite":
        return str(root), None
    return str(root), request.getfixturevalue("pg_url")


def open_cat(archive: str, url: str | None) -> Catalogue:
    return Catalogue.open(url, archive_root=archive) if url else Catalogue.open(archive)


def cat_args(url: str | None) -> list[str]:
    return ["--catalogue", url] if url else []


# ---------------------------------------------------------------- building archives

@dataclass
class Spec:
    fleet: str
    robot: str
    episode: str
    opened_at: float
    reason: str = "end"
    scores: dict[str, float | None] = field(default_factory=dict)
    duration: float = 2.0
    context: str = "A delivery robot is navigating in a museum."
    active: bool = False  # leave it open (a .active journal)
    attach: bool = True  # attach the trajectory (False: an MCAP to rebuild from raw channels)
    lost: int = 0
    tags: tuple[str, ...] = ()


def write_episode(layout: Layout, spec: Spec) -> dict[str, Any]:
    """Write one episode as the aggregator does; return the `EpisodeClosed`-style info it announces."""
    traj = example_trajectory(duration=spec.duration)
    traj["context_description"] = spec.context
    samples = samples_from_trajectory(traj, spec.fleet, spec.robot, episode=spec.episode, task_id=spec.episode)
    ref = layout.claim(spec.fleet, spec.robot, spec.episode, spec.opened_at)
    writer = EpisodeWriter(layout, ref, {"aggregator": "test-agg"}, opened_at=spec.opened_at, flush_interval=0)
    builder = EpisodeBuilder(spec.fleet, spec.robot, ref.episode, Rules())
    base_ns = int(spec.opened_at * 1e9)
    task = None
    for i, (key, payload, t) in enumerate(samples):
        stream = keys.parse(key).kind
        writer.add(stream, payload, base_ns + i * 1000, int(t * 1e9))
        if stream != "episode":
            msg = decode(STREAM_MODELS[stream], payload)
            builder.add(stream, msg)
            task = msg if stream == "task" else task
    if spec.active:
        writer.abandon()
        return {}
    out = builder.trajectory(spec.reason, "test-agg")
    closed_at = spec.opened_at + spec.duration + 1.0
    meta = {"reason": spec.reason, "frames": str(len(out["sequence"])), "late_samples": "0",
            "lost_samples": str(spec.lost), "rejected_samples": "0", "closed_at": repr(closed_at),
            "task": task.model_dump_json() if task else "", "context": spec.context, "tags": ",".join(spec.tags)}
    mcap, js = writer.close(json.dumps(out).encode() if spec.attach else None, meta)
    store = ScoreStore(layout)
    for model, value in spec.scores.items():
        store.record(ref, {"fleet": spec.fleet, "robot": spec.robot, "episode": ref.episode, "model_id": model,
                           "flavour": "gru", "training_data": "test", "feature_mode": "reference", "score": value,
                           "error": None if value is not None else "too few steps", "steps": 5,
                           "scored_at": closed_at + 1.0, "worker": "w1"})
    times = builder.robot_samples.times
    return {"fleet": spec.fleet, "robot": spec.robot, "episode": ref.episode, "reason": spec.reason,
            "t_start": times[0], "t_end": times[-1], "frames": len(out["sequence"]), "samples": dict(builder.counts),
            "late_samples": 0, "rejected_samples": 0, "lost_samples": spec.lost,
            "task": task.model_dump(exclude_none=True) if task else None, "context": spec.context,
            "archive": {"mcap": str(mcap), "trajectory": str(js) if js else None}, "aggregator": "test-agg",
            "closed_at": closed_at, "tags": list(spec.tags)}  # the start time is read from the MCAP


SPECS = [
    Spec("fleetA", "r1", "e1", NOW - 10 * DAY, "end", {MODEL_A: 0.82}),
    Spec("fleetA", "r1", "e2", NOW - 9 * DAY, "idle-timeout", {MODEL_A: 0.31, MODEL_B: 0.65}),
    Spec("fleetA", "r2", "e1", NOW - 5 * DAY, "end", {MODEL_B: 0.44}),
    Spec("fleetA", "r2", "e2", NOW - 3 * DAY, "robot-lost", {}, lost=4),
    Spec("fleetB", "r1", "e1", NOW - 8 * DAY, "end", {MODEL_A: 0.55}, tags=("rated",)),
    Spec("fleetB", "r1", "e2", NOW - 2 * DAY, "aborted", {MODEL_A: None}),
    Spec("fleetB", "r3", "x9", NOW - 1 * DAY, "idle-timeout", {MODEL_A: 0.12}),
    Spec("fleetB", "r3", "x10", NOW - 0.5 * DAY, "end", {}, active=True),
]


def build_archive(root: str, specs: list[Spec] = SPECS) -> tuple[Layout, list[dict[str, Any]]]:
    layout = Layout(root)
    infos = [write_episode(layout, s) for s in specs]
    return layout, [i for i in infos if i]


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    capsys.readouterr()
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def ls_names(capsys: pytest.CaptureFixture[str], archive: str, url: str | None, *filters: str) -> set[str]:
    code, out, err = run_cli(capsys, "ls", archive, "--json", *cat_args(url), *filters)
    assert code == 0, err
    return {f"{d['fleet']}/{d['robot']}/{d['episode']}" for d in map(json.loads, out.splitlines())}


# ---------------------------------------------------------------- schema and state

def test_open_creates_versioned_schema_and_migrates_forward(backend: tuple[str, str | None],
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    archive, url = backend
    with open_cat(archive, url) as cat:
        assert cat.schema_version() == SCHEMA_VERSION
    if url is None:
        assert (Path(archive) / SQLITE_NAME).is_file()
        with sa.create_engine(f"sqlite:///{Path(archive) / SQLITE_NAME}").connect() as conn:
            assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
    # a later version (e.g. the ratings tables) is applied once, on the next open, by a migration function
    from socnav_stream.catalogue import core, schema

    ratings = sa.Table("ratings", sa.MetaData(), sa.Column("fleet", sa.String(64)), sa.Column("robot", sa.String(64)),
                       sa.Column("episode", sa.String(64)), sa.Column("rater", sa.String(64)))
    calls = []

    def v2(conn: sa.Connection) -> None:
        calls.append(1)
        ratings.create(conn, checkfirst=True)  # v2 already made the real ratings table

    monkeypatch.setattr(core, "MIGRATIONS", [*schema.MIGRATIONS, (SCHEMA_VERSION + 1, "ratings", v2)])
    monkeypatch.setattr(core, "SCHEMA_VERSION", SCHEMA_VERSION + 1)
    for _ in range(2):
        with open_cat(archive, url) as cat:
            assert cat.schema_version() == SCHEMA_VERSION + 1
    assert calls == [1]
    monkeypatch.undo()
    with pytest.raises(CatalogueError, match="newer than this socnav"):
        open_cat(archive, url)


def test_states_closed_announced_scored_and_idempotent_upserts(backend: tuple[str, str | None]) -> None:
    from socnav_stream.wire.messages import EpisodeClosed

    archive, url = backend
    _layout, infos = build_archive(archive, SPECS[:2])
    with open_cat(archive, url) as cat:
        msg = EpisodeClosed(**infos[0])  # the announcement model is accepted as is
        assert cat.record_closed(msg) is True
        assert cat.record_closed(msg) is False  # repeat: same one row
        assert cat.record_closed(infos[1]) is True
        assert cat.count() == 2
        row = cat.get("fleetA", "r1", "e1")
        assert row is not None and row.state == "closed" and row.frames == infos[0]["frames"]
        assert row.mcap_size == Path(infos[0]["archive"]["mcap"]).stat().st_size
        assert row.mcap_sha256 is not None and len(row.mcap_sha256) == 64
        assert row.mcap_file == Path(infos[0]["archive"]["mcap"]).resolve()
        assert row.mcap_path is not None and not Path(row.mcap_path).is_absolute()  # relative to the root
        assert {r.episode for r in cat.unscored(MODEL_A)} == {"e1", "e2"}
        assert cat.unscored(MODEL_A, older_than=DAY * 100) == []

        assert cat.mark_announced("fleetA", "r1", "e1") and cat.mark_announced("fleetA", "r1", "e1", at=NOW + 5)
        assert not cat.mark_announced("fleetA", "r1", "nope")
        row = cat.get("fleetA", "r1", "e1")
        assert row.state == "announced" and row.announce_count == 2 and row.last_announced_at == NOW + 5
        cat.record_closed(msg)  # a re-recorded close never lowers the state
        assert cat.state("fleetA", "r1", "e1") == "announced"

        res = {"fleet": "fleetA", "robot": "r1", "episode": "e1", "model_id": MODEL_A, "score": None,
               "error": "too few steps", "flavour": "gru", "training_data": "t", "feature_mode": "reference"}
        assert cat.record_score(res) is True
        assert cat.state("fleetA", "r1", "e1", MODEL_A) == "scored"
        assert [r.episode for r in cat.unscored(MODEL_A, retry_failed=True)] == ["e1", "e2"]
        assert cat.record_score({**res, "score": 0.5, "error": None}) is True  # replaces the failed one
        assert cat.record_score({**res, "score": 0.9, "error": None}) is False  # a success is kept
        assert cat.get("fleetA", "r1", "e1").scores[MODEL_A]["score"] == 0.5
        assert cat.state("fleetA", "r1", "e1", MODEL_B) == "announced"
        assert [r.episode for r in cat.unscored(MODEL_A)] == ["e2"]
        assert {r.episode for r in cat.unscored(MODEL_B)} == {"e1", "e2"}
        assert [r.episode for r in cat.unscored()] == ["e2"]
        assert cat.state("fleetA", "r1", "zzz") is None


def _writer(url: str, archive: str, who: int, infos: list[dict[str, Any]], q: Any) -> None:
    """One 'aggregator': its own engine, upserting every episode, announcing and recording scores."""
    new = 0
    with Catalogue.open(url, archive_root=archive) as cat:
        for rnd in range(3):
            for info in infos:
                new += cat.record_closed(info, hash_files=False)
                cat.mark_announced(info["fleet"], info["robot"], info["episode"])
                cat.record_score({"fleet": info["fleet"], "robot": info["robot"], "episode": info["episode"],
                                  "model_id": MODEL_A, "score": 0.5, "worker": f"w{who}", "steps": rnd})
                cat.tag(info["fleet"], info["robot"], info["episode"], "shared")
    q.put(new)


@pytest.mark.parametrize("kind", ["postgresql", "sqlite"])
def test_two_aggregators_write_one_catalogue_concurrently(kind: str, request: pytest.FixtureRequest,
                                                          tmp_path: Path) -> None:
    archive = tmp_path / "archive"
    archive.mkdir()
    url = request.getfixturevalue("pg_url") if kind == "postgresql" else f"sqlite:///{archive / SQLITE_NAME}"
    infos = [{"fleet": "fleetA", "robot": f"r{i % 4}", "episode": f"e{i}", "reason": "end", "frames": i,
              "closed_at": NOW - i, "t_start": 0.0, "t_end": 1.0} for i in range(40)]
    Catalogue.open(url, archive_root=archive).close()  # nothing special needed: both could also migrate
    ctx = multiprocessing.get_context("spawn")  # fresh interpreters: no inherited threads
    q = ctx.Queue()
    procs = [ctx.Process(target=_writer, args=(url, str(archive), w, infos, q)) for w in range(2)]
    for p in procs:
        p.start()
    news = [q.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    assert sum(news) == len(infos)  # each episode was new to exactly one writer
    with Catalogue.open(url, archive_root=archive) as cat:
        rows = cat.query()
        assert len(rows) == len(infos)
        assert all(r.announce_count == 6 and r.state == "announced" for r in rows)
        assert all(set(r.scores) == {MODEL_A} and r.tags == ["shared"] for r in rows)
        assert cat.unscored(MODEL_A) == []


def test_two_aggregators_migrate_a_fresh_postgres_concurrently(pg_url: str, tmp_path: Path) -> None:
    ctx = multiprocessing.get_context("spawn")  # fresh interpreters: no inherited threads
    q = ctx.Queue()
    infos = [{"fleet": "f", "robot": "r", "episode": f"e{i}", "closed_at": NOW} for i in range(5)]
    procs = [ctx.Process(target=_writer, args=(pg_url, str(tmp_path), w, infos, q)) for w in range(2)]
    for p in procs:
        p.start()
    assert sum(q.get(timeout=120) for _ in procs) == 5
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    with Catalogue.open(pg_url) as cat:
        assert cat.schema_version() == SCHEMA_VERSION and cat.count() == 5


# ---------------------------------------------------------------- ls, rebuild, info

def test_ls_filters_return_exactly_the_expected_episodes(backend: tuple[str, str | None],
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    archive, url = backend
    build_archive(archive)
    closed = {f"{s.fleet}/{s.robot}/{s.episode}" for s in SPECS if not s.active}

    def expect(pred: Any) -> set[str]:
        return {f"{s.fleet}/{s.robot}/{s.episode}" for s in SPECS if not s.active and pred(s)}

    def any_score(s: Spec, cond: Any, model: str | None = None) -> bool:
        return any(v is not None and cond(v) for m, v in s.scores.items() if model in (None, m))

    assert ls_names(capsys, archive, url) == closed
    assert ls_names(capsys, archive, url, "--fleet", "fleetA") == expect(lambda s: s.fleet == "fleetA")
    assert ls_names(capsys, archive, url, "--fleet", "fleetB", "--robot", "r1") == \
        expect(lambda s: s.fleet == "fleetB" and s.robot == "r1")
    assert ls_names(capsys, archive, url, "--robot", "r1", "--robot", "r3") == expect(lambda s: s.robot in ("r1", "r3"))
    assert ls_names(capsys, archive, url, "--since", "6d") == expect(lambda s: s.opened_at >= NOW - 6 * DAY)
    assert ls_names(capsys, archive, url, "--until", str(NOW - 8.5 * DAY)) == \
        expect(lambda s: s.opened_at < NOW - 8.5 * DAY)
    assert ls_names(capsys, archive, url, "--since", "9.5d", "--until", "4d") == \
        expect(lambda s: NOW - 9.5 * DAY <= s.opened_at < NOW - 4 * DAY)
    assert ls_names(capsys, archive, url, "--score-below", "0.5") == expect(lambda s: any_score(s, lambda v: v < 0.5))
    assert ls_names(capsys, archive, url, "--score-above", "0.5") == expect(lambda s: any_score(s, lambda v: v > 0.5))
    assert ls_names(capsys, archive, url, "--score-above", "0.3", "--score-below", "0.6") == \
        expect(lambda s: any_score(s, lambda v: 0.3 < v < 0.6))
    assert ls_names(capsys, archive, url, "--score-below", "0.5", "--model", MODEL_A) == \
        expect(lambda s: any_score(s, lambda v: v < 0.5, MODEL_A))
    assert ls_names(capsys, archive, url, "--model", MODEL_B) == expect(lambda s: MODEL_B in s.scores)
    assert ls_names(capsys, archive, url, "--reason", "idle-timeout") == expect(lambda s: s.reason == "idle-timeout")
    assert ls_names(capsys, archive, url, "--reason", "*o*") == expect(lambda s: "o" in s.reason)
    assert ls_names(capsys, archive, url, "--state", "unscored") == expect(lambda s: not s.scores)
    assert ls_names(capsys, archive, url, "--tag", "rated") == expect(lambda s: "rated" in s.tags) != set()
    assert ls_names(capsys, archive, url, "--fleet", "nope") == set()
    code, out, _err = run_cli(capsys, "ls", archive, *cat_args(url), "--fleet", "fleetA")  # the table
    assert code == 0 and "fleetA/r1/e2" in out and "idle-timeout" in out and "0.310" in out


def _dump(cat: Catalogue) -> list[dict[str, Any]]:
    skip = {"recorded_at", "extra", "archive_root", "aggregator"}
    out = []
    for r in cat.query():
        d = {k: v for k, v in r.as_dict().items() if k not in skip}
        d["scores"] = {m: {k: v for k, v in s.items() if k != "recorded_at"} for m, s in r.scores.items()}
        out.append(d)
    return out


def test_rebuild_reproduces_the_index_written_at_close(backend: tuple[str, str | None],
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    archive, url = backend
    layout, infos = build_archive(archive)
    with open_cat(archive, url) as cat:  # what the aggregator and the score recorder write live
        for info in infos:
            cat.record_closed(info)
            cat.mark_announced(info["fleet"], info["robot"], info["episode"])
            ref = layout.find(info["fleet"], info["robot"], info["episode"])
            for res in ScoreStore(layout).get(ref).values():
                cat.record_score(res)
        live = _dump(cat)
        assert len(live) == len(infos)
        assert cat.get("fleetA", "r2", "e2").lost_samples == 4
        # lose the index entirely, then rebuild it from the files
        cat.forget(r.key for r in cat.query())
        assert cat.count() == 0
    code, out, err = run_cli(capsys, "catalogue", "rebuild", archive, *cat_args(url))
    assert code == 0, err
    assert f"{len(infos)} episode(s) ({len(infos)} added" in out
    with open_cat(archive, url) as cat:
        rebuilt = _dump(cat)
    for d in live:  # state is the one thing the files cannot know (an unannounced one is re-announced)
        for k in ("state", "announced_at", "last_announced_at", "announce_count"):
            d.pop(k)
    for d in rebuilt:
        for k in ("state", "announced_at", "last_announced_at", "announce_count"):
            d.pop(k)
    for a, b in zip(live, rebuilt, strict=True):
        assert a.pop("samples") == {k: v for k, v in b.pop("samples").items() if k != "episode"}
        assert a == b
    # rebuilding again (with state present) changes nothing and keeps the announced state
    with open_cat(archive, url) as cat:
        cat.mark_announced("fleetA", "r1", "e1")
        rep = cat.rebuild(layout)
        assert (rep.added, rep.updated, rep.removed) == (0, len(infos), 0)
        assert cat.state("fleetA", "r1", "e1", MODEL_B) == "announced"
        # a deleted episode disappears from the index on the next sync
        ref = layout.find("fleetB", "r3", "x9")
        layout.mcap_path(ref).unlink()
        assert cat.sync(layout).removed == 1 and cat.get("fleetB", "r3", "x9") is None


def test_info_shows_an_episode_like_mcap_info(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    archive = str(tmp_path / "a")
    _layout, infos = build_archive(archive, SPECS[:3])
    info = infos[1]
    mcap = info["archive"]["mcap"]
    code, out, err = run_cli(capsys, "info", mcap, "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["reason"] == "idle-timeout" and d["frames"] == info["frames"] and d["context"] == info["context"]
    assert d["size"] == Path(mcap).stat().st_size and d["complete"] and d["trajectory_attached"]
    assert d["duration"] == pytest.approx(info["t_end"] - info["t_start"])
    assert d["topics"]["/robot"] == info["samples"]["robot"] and d["topics"]["/task"] == info["samples"]["task"]
    assert {m: s["score"] for m, s in d["scores"].items()} == {MODEL_A: 0.31, MODEL_B: 0.65}
    assert d["task"]["task_id"] == "e2" and d["lost_samples"] == 0
    assert d["trajectory_file"]["size"] == Path(info["archive"]["trajectory"]).stat().st_size
    for ident in ("e2", "fleetA/r1/e2"):
        code, out2, err = run_cli(capsys, "info", ident, "--archive", archive, "--json")
        assert code == 0, err
        assert json.loads(out2) == d
    code, text, err = run_cli(capsys, "info", mcap)
    assert code == 0 and "idle-timeout" in text and "/robot" in text and MODEL_B in text and "lost/late" in text
    code, _, err = run_cli(capsys, "info", "e1", "--archive", archive)
    assert code == 1 and "ambiguous" in err and "fleetA/r1/e1" in err and len(err.strip().splitlines()) == 1
    code, _, err = run_cli(capsys, "info", "nope", "--archive", archive)
    assert code == 1 and "no episode with this id" in err
    code, _, err = run_cli(capsys, "info", "nope")
    assert code == 1 and "--archive" in err


# ---------------------------------------------------------------- prune

def _files(archive: str) -> set[Path]:
    """The archive's files, without the embedded catalogue."""
    return {p for p in Path(archive).rglob("*") if p.is_file() and not p.name.startswith(SQLITE_NAME)}


def _no_day(name: str) -> str:
    fleet, robot, _day, episode = name.split("/")
    return f"{fleet}/{robot}/{episode}"


def _prune(capsys: pytest.CaptureFixture[str], archive: str, url: str | None, *flags: str) -> tuple[list[str], str]:
    code, out, err = run_cli(capsys, "archive", "prune", archive, "--json", *cat_args(url), *flags)
    assert code == 0, err
    return [json.loads(line)["episode"] for line in out.splitlines()], err


def test_prune_dry_run_lists_exactly_what_prune_deletes(backend: tuple[str, str | None],
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    archive, url = backend
    layout, _infos = build_archive(archive)
    before = _files(archive)
    active = [p for p in before if p.name.endswith(".mcap.active")]
    assert len(active) == 1
    with open_cat(archive, url) as cat:  # a human rating (the ratings issue adds tables; a tag works today)
        cat.sync(layout)
        cat.tag("fleetB", "r1", "e1", "rated")

    flags = ("--older-than", "4")
    dry, err = _prune(capsys, archive, url, *flags, "--dry-run", "--keep-rated")
    # older than 4 days and scored by some model: fleetA/r1/e1, fleetA/r1/e2, fleetA/r2/e1 (fleetB/r1/e1 is rated)
    assert sorted(map(_no_day, dry)) == ["fleetA/r1/e1", "fleetA/r1/e2", "fleetA/r2/e1"]
    assert "protected: 1 open, 1 rated, 1 unscored" in err  # fleetB/r1/e2's failed result counts as scored
    assert _files(archive) == before  # a dry run deletes nothing
    real, _ = _prune(capsys, archive, url, *flags, "--keep-rated")
    assert real == dry
    after = _files(archive)
    gone = before - after
    for name in real:
        fleet, robot, day, ep = name.split("/")
        assert Path(archive, fleet, robot, day, f"{ep}.mcap") in gone
        assert Path(archive, fleet, robot, day, f"{ep}.json") in gone
        assert not Path(archive, fleet, robot, day, ".scores", ep).exists()
    assert all(p in after for p in active)
    kept = {"fleetA/r2/e2", "fleetB/r1/e1", "fleetB/r1/e2", "fleetB/r3/x9"}
    assert ls_names(capsys, archive, url) == kept
    # by size: oldest scored first until the archive fits; unscored (fleetA/r2/e2) and open ones stay
    sizes = {}
    with open_cat(archive, url) as cat:
        for r in cat.query():
            sizes[r.name] = sum(p.stat().st_size for p in
                                Path(archive, r.fleet, r.robot, r.day).rglob(f"*{r.episode}*") if p.is_file())
    total = sum(p.stat().st_size for p in _files(archive))
    limit = total - sizes["fleetB/r1/e1"] // 2  # one episode's worth must go: the oldest scored one
    dry, _ = _prune(capsys, archive, url, "--max-size", str(limit), "--dry-run")
    assert list(map(_no_day, dry)) == ["fleetB/r1/e1"]
    dry_kept, _ = _prune(capsys, archive, url, "--max-size", str(limit), "--dry-run", "--keep-rated")
    assert list(map(_no_day, dry_kept)) == ["fleetB/r1/e2"]
    real, _ = _prune(capsys, archive, url, "--max-size", str(limit))
    assert real == dry
    dry, err = _prune(capsys, archive, url, "--max-size", "1", "--dry-run")
    assert "fleetA/r2/e2" not in " ".join(dry) and "stays above --max-size" in err
    dry, _ = _prune(capsys, archive, url, "--max-size", "1", "--dry-run", "--include-unscored")
    assert any("fleetA/r2" in n and n.endswith("/e2") for n in dry)
    assert all(p.exists() for p in active)


# ---------------------------------------------------------------- .mcap input for the file commands

def test_file_commands_accept_mcap(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    archive = str(tmp_path / "a")
    specs = [Spec("f", "r", "with", NOW - DAY, duration=4.0), Spec("f", "r", "raw", NOW - DAY, duration=4.0,
                                                                   attach=False),
             Spec("f", "r", "open", NOW - DAY, duration=4.0, active=True)]
    layout, infos = build_archive(archive, specs)
    (journal,) = layout.iter_active()
    with_att, raw = (Path(i["archive"]["mcap"]) for i in infos)
    js = Path(infos[0]["archive"]["trajectory"])
    assert infos[1]["archive"]["trajectory"] is None

    code, out, err = run_cli(capsys, "validate", str(with_att), str(raw))
    assert code == 0, err
    assert f"{with_att}: valid, {infos[0]['frames']} frames" in out and f"{raw}: valid" in out

    metrics = {}
    for f in (js, with_att, raw):
        code, out, err = run_cli(capsys, "metrics", str(f), "--json")
        assert code == 0, err
        metrics[f] = {k: v for k, v in json.loads(out).items() if k != "file"}
    assert metrics[js] == metrics[with_att] == metrics[raw]  # rebuilt from the raw channels: the same episode

    code, out, err = run_cli(capsys, "metrics", str(journal), "--json")  # an open episode's journal
    assert code == 0, err
    assert {k: v for k, v in json.loads(out).items() if k != "file"} == metrics[js]
    code, out, err = run_cli(capsys, "info", str(journal), "--json")
    assert code == 0 and json.loads(out)["closed_at"] is None and json.loads(out)["topics"]["/robot"] > 10, err

    code, out, err = run_cli(capsys, "features", str(raw), "--json", "--context-values", *["50"] * 10)
    assert code == 0 and out.count("\n") > 3, err
    code, out, err = run_cli(capsys, "score", str(with_att), str(js), "--json")
    assert code == 0, err
    a, b = (json.loads(line) for line in out.splitlines())
    assert a["score"] == pytest.approx(b["score"])

    # a cut file (no summary, no attachment: like a crash-left journal) is rebuilt from what reached the disk
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(raw.read_bytes()[: raw.stat().st_size * 2 // 3])
    code, out, err = run_cli(capsys, "validate", str(cut))
    assert code == 0, err
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n")
    code, out, err = run_cli(capsys, "validate", str(bad))
    assert code == 2 and "unreadable" in out
    code, _, err = run_cli(capsys, "metrics", str(bad))
    assert code == 1 and str(bad) in err and "Traceback" not in err


# ---------------------------------------------------------------- user errors

def test_user_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cases = [
        (["ls", str(tmp_path / "missing")], "no such archive directory"),
        (["ls", str(tmp_path), "--catalogue", "mysql://x/y"], "unsupported catalogue URL"),
        (["ls", str(tmp_path), "--since", "yesterday-ish"], "bad time"),
        (["archive", "prune", str(tmp_path), "--max-size", "12 parsecs"], "bad size"),
        (["archive", "prune", str(tmp_path)], "--older-than DAYS and/or --max-size"),
        (["ls", str(tmp_path), "--catalogue", "postgresql://nobody@127.0.0.1:1/none"], "cannot open catalogue"),
    ]
    for argv, msg in cases:
        code, _, err = run_cli(capsys, *argv)
        assert code == 1, (argv, err)
        assert msg in err and len(err.strip().splitlines()) == 1, (argv, err)
    assert parse_size("1.5G") == int(1.5 * (1 << 30)) and parse_size("20MB") == 20_000_000 and parse_size("7") == 7
