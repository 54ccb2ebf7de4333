"""The episode catalogue: an index of closed episodes in SQLite (default, in the archive root) or PostgreSQL.

Every write is an upsert, so repeating it (an aggregator re-announcing, a score arriving twice, two
aggregators sharing one PostgreSQL catalogue) leaves one row with the latest facts. The files stay the
source of truth: `rebuild(layout)` recreates the index from them at any time.

Episode state: `closed` (recorded at close) → `announced` (`mark_announced`) → scored per model id (a row
in `scores`; an error result counts as scored, it will not get better by re-announcing).
"""

from __future__ import annotations

import contextlib
import fnmatch
import functools
import hashlib
import json
import os
import re
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import sqlalchemy as sa

from socnav_stream.catalogue.schema import MIGRATIONS, SCHEMA_VERSION, episodes, metadata, schema_version, scores, tags
from socnav_stream.errors import CatalogueError

SQLITE_NAME = "catalogue.sqlite"
"""The embedded catalogue's file name in the archive root (with its -wal and -shm companions)."""
_PG_LOCK = 0x736F636E  # advisory lock id serialising migrations ("socn")
_EP_KEY = ("fleet", "robot", "episode")
_INFO_COLS = [c.name for c in episodes.columns
              if c.name not in (*_EP_KEY, "state", "announced_at", "last_announced_at", "announce_count")]


def _json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=str)


def _loads(text: str | None, default: Any) -> Any:
    if not text:
        return default
    try:
        return json.loads(text)
    except ValueError:
        return default


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@dataclass
class EpisodeRow:
    """One catalogued episode, with its scores by model id and its tags."""

    fleet: str
    robot: str
    episode: str
    day: str | None = None
    state: str = "closed"
    reason: str = ""
    started_at: float | None = None
    closed_at: float | None = None
    t_start: float | None = None
    t_end: float | None = None
    duration: float | None = None
    frames: int = 0
    samples: dict[str, int] = field(default_factory=dict)
    lost_samples: int = 0
    late_samples: int = 0
    rejected_samples: int = 0
    task_id: str | None = None
    task: dict[str, Any] | None = None
    context: str | None = None
    context_values: list[float] | None = None
    aggregator: str = ""
    archive_root: str | None = None
    mcap_path: str | None = None
    mcap_size: int | None = None
    mcap_sha256: str | None = None
    mcap_mtime_ns: int | None = None
    trajectory_path: str | None = None
    trajectory_size: int | None = None
    trajectory_sha256: str | None = None
    announced_at: float | None = None
    last_announced_at: float | None = None
    announce_count: int = 0
    recorded_at: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)
    scores: dict[str, dict[str, Any]] = field(default_factory=dict)
    tags: list[str] = field(default_factory=list)

    @property
    def key(self) -> tuple[str, str, str]:
        return (self.fleet, self.robot, self.episode)

    @property
    def name(self) -> str:
        return f"{self.fleet}/{self.robot}/{self.episode}"

    def _resolve(self, p: str | None) -> Path | None:
        if not p:
            return None
        path = Path(p)
        if not path.is_absolute() and self.archive_root:
            path = Path(self.archive_root) / path
        return path

    @property
    def mcap_file(self) -> Path | None:
        return self._resolve(self.mcap_path)

    @property
    def trajectory_file(self) -> Path | None:
        return self._resolve(self.trajectory_path)

    def score(self, model_id: str | None = None) -> float | None:
        """The score by `model_id` (None: the most recently scored model's), or None."""
        if model_id is not None:
            return (self.scores.get(model_id) or {}).get("score")
        best = max(self.scores.values(), key=lambda s: s.get("scored_at") or 0.0, default=None)
        return best.get("score") if best else None

    def state_for(self, model_id: str | None = None) -> str:
        """`scored` if a result for `model_id` (None: any model) is recorded, else the episode state."""
        if (model_id is None and self.scores) or (model_id is not None and model_id in self.scores):
            return "scored"
        return self.state

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["mcap_file"] = str(self.mcap_file) if self.mcap_file else None
        d["trajectory_file"] = str(self.trajectory_file) if self.trajectory_file else None
        return d


@dataclass
class RebuildReport:
    """What `rebuild`/`sync` changed."""

    episodes: int = 0
    added: int = 0
    updated: int = 0
    removed: int = 0
    scores: int = 0
    unreadable: list[str] = field(default_factory=list)


def _url_of(target: str | os.PathLike[str]) -> tuple[str, Path | None, Path | None]:
    """(SQLAlchemy URL, SQLite file or None, archive root or None) for a URL, archive root or .sqlite path."""
    text = os.fspath(target)
    m = re.match(r"^([A-Za-z][A-Za-z0-9+.-]*)://", text)
    if m:
        scheme = m.group(1).lower()
        if scheme in ("postgresql", "postgres", "postgresql+psycopg"):
            return "postgresql+psycopg://" + text[m.end():], None, None
        if scheme == "sqlite":
            file = text[len("sqlite:///"):] if text.startswith("sqlite:///") else ""
            return text, Path(file) if file else None, None
        raise CatalogueError(f"unsupported catalogue URL {text!r}: use postgresql://USER@HOST/DB, sqlite:///FILE, "
                             "or an archive directory")
    path = Path(text)
    if path.suffix in (".sqlite", ".sqlite3", ".db"):
        return f"sqlite:///{path}", path, None
    if not path.is_dir():
        raise CatalogueError(f"{path}: no such archive directory")
    file = path / SQLITE_NAME
    return f"sqlite:///{file}", file, path


def _sqlite_engine(url: str) -> sa.Engine:
    engine = sa.create_engine(url, connect_args={"timeout": 60, "check_same_thread": False})

    @sa.event.listens_for(engine, "connect")
    def _connect(dbapi_conn: Any, _record: Any) -> None:
        dbapi_conn.isolation_level = None  # SQLAlchemy emits BEGIN itself (below)
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.execute("PRAGMA busy_timeout=60000")
        cur.close()

    @sa.event.listens_for(engine, "begin")
    def _begin(conn: sa.Connection) -> None:
        # writers take the write lock up front: a deferred transaction that reads then writes can fail
        # with SQLITE_BUSY at once instead of waiting when another process writes concurrently; readers
        # (WAL mode) never wait for writers
        conn.exec_driver_sql("BEGIN" if conn.get_execution_options().get("socnav_read") else "BEGIN IMMEDIATE")

    return engine


F = TypeVar("F", bound=Callable[..., Any])


def _db_errors(fn: F) -> F:
    """Database failures (server gone, disk full, locked for too long) as one-line `CatalogueError`s."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except sa.exc.SQLAlchemyError as exc:
            orig = getattr(exc, "orig", None)
            first = (str(orig) if orig is not None else str(exc)).strip().splitlines()
            raise CatalogueError(f"catalogue: {type(orig or exc).__name__}: {first[0] if first else ''}") from exc

    return wrapper  # type: ignore[return-value]


class Catalogue:
    """An open catalogue. Use `Catalogue.open(...)`; close it (or use `with`) when done."""

    def __init__(self, engine: sa.Engine, *, archive_root: Path | None = None, sqlite_file: Path | None = None) -> None:
        self.engine = engine
        self.archive_root = archive_root.resolve() if archive_root is not None else None
        self.sqlite_file = sqlite_file
        self.dialect = engine.dialect.name
        self._stmts: dict[tuple[Any, ...], Any] = {}
        self._migrate()

    @classmethod
    def open(cls, target: str | os.PathLike[str], *, archive_root: str | os.PathLike[str] | None = None) -> Catalogue:
        """Open (creating and migrating as needed) the catalogue at `target`.

        target: an archive directory (its embedded SQLite file `catalogue.sqlite`), a `.sqlite` file, a
            `sqlite:///FILE` URL or a `postgresql://USER[:PASSWORD]@HOST[:PORT]/DB` URL (psycopg 3).
        archive_root: the archive whose files the rows describe (default: `target` when it is a directory);
            paths inside it are stored relative to it."""
        url, file, root = _url_of(target)
        if archive_root is not None:
            root = Path(archive_root)
        if url.startswith("postgresql"):
            try:
                import psycopg  # noqa: F401
            except ImportError:
                raise CatalogueError("a PostgreSQL catalogue needs psycopg 3: pip install 'socnav-stream[postgres]'") \
                    from None
            engine = sa.create_engine(url, pool_pre_ping=True)
        else:
            if file is not None and not file.parent.is_dir():
                raise CatalogueError(f"{file.parent}: no such directory for the catalogue file")
            engine = _sqlite_engine(url)
        try:
            return cls(engine, archive_root=root, sqlite_file=file)
        except sa.exc.OperationalError as exc:
            engine.dispose()
            first = str(exc.orig).strip().splitlines()[0] if exc.orig else str(exc)
            raise CatalogueError(f"cannot open catalogue {_redact(url)}: {first}") from None

    def close(self) -> None:
        self.engine.dispose()

    def _reader(self) -> sa.Connection:
        """A connection for reads only (on SQLite: a deferred transaction that does not block writers)."""
        return self.engine.connect().execution_options(socnav_read=True)

    def __enter__(self) -> Catalogue:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def url(self) -> str:
        return _redact(self.engine.url.render_as_string(hide_password=True))

    # ------------------------------------------------------------------ schema

    def _migrate(self) -> None:
        with self.engine.begin() as conn:
            if self.dialect == "postgresql":
                conn.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_LOCK})
            schema_version.create(conn, checkfirst=True)
            done = {int(v) for v in conn.execute(sa.select(schema_version.c.version)).scalars()}
            newest = max(done, default=0)
            if newest > SCHEMA_VERSION:
                raise CatalogueError(f"catalogue schema version {newest} is newer than this socnav-stream's "
                                     f"({SCHEMA_VERSION}); upgrade socnav-stream")
            for version, description, apply in MIGRATIONS:
                if version not in done:
                    apply(conn)
                    conn.execute(schema_version.insert().values(version=version, description=description,
                                                                applied_at=time.time()))

    @_db_errors
    def schema_version(self) -> int:
        with self._reader() as conn:
            return int(conn.execute(sa.select(sa.func.max(schema_version.c.version))).scalar_one() or 0)

    # ------------------------------------------------------------------ writes

    def _insert(self, table: sa.Table) -> Any:
        if self.dialect == "postgresql":
            from sqlalchemy.dialects.postgresql import insert
        else:
            from sqlalchemy.dialects.sqlite import insert
        return insert(table)

    def _insert_new(self, conn: sa.Connection, table: sa.Table, key: Sequence[str], values: Mapping[str, Any]) -> bool:
        """INSERT ... ON CONFLICT DO NOTHING; True if the row was inserted. Statements are built once and
        executed with parameters (SQLAlchemy caches their compiled form)."""
        stmt = self._stmts.get(("insert", table.name))
        if stmt is None:
            stmt = self._insert(table).on_conflict_do_nothing(index_elements=list(key)).execution_options(
                preserve_rowcount=True)
            self._stmts[("insert", table.name)] = stmt
        return conn.execute(stmt, dict(values)).rowcount == 1

    def _update_row(self, conn: sa.Connection, table: sa.Table, key: Sequence[str], values: Mapping[str, Any],
                    changes: Mapping[str, Any], only_failed: bool = False) -> int:
        """UPDATE the row with `key` (and, with `only_failed`, a NULL score) to `changes`; rows changed."""
        name = ("update", table.name, only_failed)
        stmt = self._stmts.get(name)
        if stmt is None:
            cond = [table.c[k] == sa.bindparam(f"key_{k}") for k in key]
            if only_failed:
                cond.append(table.c.score.is_(None))
            stmt = table.update().where(*cond).execution_options(preserve_rowcount=True)
            self._stmts[name] = stmt
        return int(conn.execute(stmt, {**{f"key_{k}": values[k] for k in key}, **changes}).rowcount)

    def _upsert(self, conn: sa.Connection, table: sa.Table, key: Sequence[str], values: Mapping[str, Any],
                update: Iterable[str]) -> bool:
        """Insert, or update `update` columns of the existing row; True if the row was new."""
        if self._insert_new(conn, table, key, values):
            return True
        changes = {c: values[c] for c in update if c in values}
        if changes:
            self._update_row(conn, table, key, values, changes)
        return False

    def _rel(self, p: str | os.PathLike[str] | None) -> str | None:
        if p is None or p == "":
            return None
        path = Path(p)
        if self.archive_root is not None:
            with contextlib.suppress(ValueError, OSError):
                return str(path.resolve().relative_to(self.archive_root))
        return str(path)

    def _file_facts(self, prefix: str, path: str | os.PathLike[str] | None, given: Mapping[str, Any],
                    hash_files: bool) -> dict[str, Any]:
        out: dict[str, Any] = {f"{prefix}_path": self._rel(path)}
        size, digest = given.get(f"{prefix}_size"), given.get(f"{prefix}_sha256")
        mtime = given.get(f"{prefix}_mtime_ns")
        if path is not None and (size is None or (digest is None and hash_files)):
            try:
                st = Path(path).stat()
                size, mtime = st.st_size, st.st_mtime_ns
                if hash_files and digest is None:
                    digest = sha256_file(path)
            except OSError:
                pass
        out[f"{prefix}_size"] = size
        out[f"{prefix}_sha256"] = digest
        if prefix == "mcap":
            out["mcap_mtime_ns"] = mtime
        return out

    def _episode_values(self, info: Mapping[str, Any], hash_files: bool) -> dict[str, Any]:
        task = info.get("task") or None
        if isinstance(task, str):
            task = _loads(task, None)
        if isinstance(task, dict):  # one form whether it came from the announcement or the MCAP metadata
            task = {k: v for k, v in task.items() if v is not None}
        archive = info.get("archive") or {}
        if hasattr(archive, "model_dump"):
            archive = archive.model_dump()
        t_start, t_end = info.get("t_start"), info.get("t_end")
        duration = info.get("duration")
        if duration is None and t_start is not None and t_end is not None:
            duration = float(t_end) - float(t_start)
        closed_at = info.get("closed_at") or None
        started_at = info.get("started_at", info.get("opened_at"))
        mcap_given = archive.get("mcap") or info.get("mcap_path")
        if started_at in (None, "", 0) and mcap_given:
            started_at = _opened_at(mcap_given)
        if started_at in (None, "", 0) and closed_at is not None and duration is not None:
            started_at = float(closed_at) - float(duration)
        known = {"fleet", "robot", "episode", "day", "reason", "started_at", "opened_at", "closed_at", "t_start",
                 "t_end", "duration", "frames", "samples", "lost_samples", "late_samples", "rejected_samples",
                 "task", "context", "context_values", "aggregator", "archive", "trajectory", "tags", "files",
                 "task_id", "archive_root", "v"}
        extra = {k: v for k, v in info.items() if k not in known and not k.startswith(("mcap_", "trajectory_"))}
        root = info.get("archive_root") or (str(self.archive_root) if self.archive_root else None)
        cv = info.get("context_values")
        values: dict[str, Any] = {
            "fleet": str(info["fleet"]), "robot": str(info["robot"]), "episode": str(info["episode"]),
            "day": info.get("day"), "reason": str(info.get("reason") or ""),
            "started_at": float(started_at) if started_at not in (None, "") else None,
            "closed_at": float(closed_at) if closed_at is not None else None,
            "t_start": t_start, "t_end": t_end, "duration": duration,
            "frames": int(info.get("frames") or 0), "samples": _json(dict(info.get("samples") or {})),
            "lost_samples": int(info.get("lost_samples") or 0), "late_samples": int(info.get("late_samples") or 0),
            "rejected_samples": int(info.get("rejected_samples") or 0),
            "task_id": info.get("task_id") or ((task or {}).get("task_id") if isinstance(task, dict) else None),
            "task": _json(task) if task is not None else None,
            "context": info.get("context") or ((task or {}).get("context") if isinstance(task, dict) else None),
            "context_values": _json(list(cv)) if cv else None,
            "aggregator": str(info.get("aggregator") or ""), "archive_root": root,
            "recorded_at": time.time(), "extra": _json(extra),
        }
        files = dict(info.get("files") or {})
        values.update(self._file_facts("mcap", archive.get("mcap") or info.get("mcap_path"), files, hash_files))
        values.update(self._file_facts("trajectory", archive.get("trajectory") or info.get("trajectory_path"),
                                       files, hash_files))
        if values["day"] is None and values["mcap_path"]:
            parent = Path(values["mcap_path"]).parent.name
            values["day"] = parent if re.fullmatch(r"\d{4}-\d{2}-\d{2}", parent) else None
        return values

    @_db_errors
    def record_closed(self, info: Mapping[str, Any] | Any, *, hash_files: bool = True) -> bool:
        """Record (or refresh) a closed episode; True if it was not catalogued yet. Never lowers its state.

        info: the `EpisodeClosed` announcement (a dict or the model; its `trajectory` is ignored) or a dict
            with the same keys, optionally `started_at`/`opened_at` (wall clock), `day`, `tags` (list) and
            `files` ({"mcap_size", "mcap_sha256", "trajectory_size", "trajectory_sha256"}, computed from the
            files in `archive` when missing)."""
        if hasattr(info, "model_dump"):
            info = info.model_dump(exclude={"trajectory"})
        values = self._episode_values(info, hash_files)
        with self.engine.begin() as conn:
            new = self._upsert(conn, episodes, _EP_KEY, values, _INFO_COLS)
            for tag in info.get("tags") or ():
                self._upsert(conn, tags, (*_EP_KEY, "tag"), {**{k: values[k] for k in _EP_KEY}, "tag": str(tag)}, ())
        return new

    @_db_errors
    def mark_announced(self, fleet: str, robot: str, episode: str, *, at: float | None = None) -> bool:
        """Note one (re-)announcement: state closed → announced, count and time kept for backoff.
        False if the episode is not catalogued."""
        at = time.time() if at is None else at
        e = episodes.c
        stmt = (episodes.update().where(e.fleet == fleet, e.robot == robot, e.episode == episode)
                .values(state="announced", announced_at=sa.func.coalesce(e.announced_at, at),
                        last_announced_at=at, announce_count=e.announce_count + 1))
        with self.engine.begin() as conn:
            return bool(conn.execute(stmt).rowcount)

    @_db_errors
    def record_score(self, result: Mapping[str, Any] | Any) -> bool:
        """Record a score result (a `ScoreResult` or its dict: fleet, robot, episode, model_id, score, error,
        ...). As `archive.ScoreStore`: a successful score for a model is kept (scores are deterministic), a
        failed one (score None) is replaced by a later result. True if the row is new or replaced a failed one."""
        if hasattr(result, "model_dump"):
            result = result.model_dump(mode="json")
        values = self._score_values(result)
        key = (*_EP_KEY, "model_id")
        with self.engine.begin() as conn:
            if self._insert_new(conn, scores, key, values):
                return True
            changes = {k: v for k, v in values.items() if k not in key}
            return bool(self._update_row(conn, scores, key, values, changes, only_failed=True))

    @staticmethod
    def _score_values(result: Mapping[str, Any]) -> dict[str, Any]:
        score = result.get("score")
        return {
            "fleet": str(result["fleet"]), "robot": str(result["robot"]), "episode": str(result["episode"]),
            "model_id": str(result["model_id"]), "score": float(score) if score is not None else None,
            "error": result.get("error"), "steps": int(result.get("steps") or 0),
            "flavour": str(result.get("flavour") or ""), "training_data": str(result.get("training_data") or ""),
            "feature_mode": str(result.get("feature_mode") or ""), "worker": str(result.get("worker") or ""),
            "scored_at": result.get("scored_at") or None, "recorded_at": time.time(), "result": _json(dict(result)),
        }

    @_db_errors
    def tag(self, fleet: str, robot: str, episode: str, *names: str) -> None:
        with self.engine.begin() as conn:
            for name in names:
                self._upsert(conn, tags, (*_EP_KEY, "tag"),
                             {"fleet": fleet, "robot": robot, "episode": episode, "tag": name}, ())

    @_db_errors
    def untag(self, fleet: str, robot: str, episode: str, *names: str) -> None:
        t = tags.c
        with self.engine.begin() as conn:
            conn.execute(tags.delete().where(t.fleet == fleet, t.robot == robot, t.episode == episode,
                                             t.tag.in_(names)))

    @_db_errors
    def forget(self, keys: Iterable[tuple[str, str, str]]) -> int:
        """Remove episodes (with their scores and tags) from the index; the files are not touched."""
        n = 0
        with self.engine.begin() as conn:
            for fleet, robot, episode in keys:
                for table in (scores, tags, episodes):
                    c = table.c
                    r = conn.execute(table.delete().where(c.fleet == fleet, c.robot == robot, c.episode == episode))
                    if table is episodes:
                        n += r.rowcount
        return n

    # ------------------------------------------------------------------ reads

    def _rows(self, conn: sa.Connection, stmt: sa.Select[Any]) -> list[EpisodeRow]:
        rows = [self._row(r._mapping) for r in conn.execute(stmt)]
        if not rows:
            return rows
        by_key = {r.key: r for r in rows}
        fleets = sorted({r.fleet for r in rows})
        for table in (scores, tags):
            c = table.c
            q = sa.select(table).where(c.fleet.in_(fleets))
            if len(rows) <= 200:
                q = q.where(c.episode.in_(sorted({r.episode for r in rows})))
            for m in conn.execute(q).mappings():
                row = by_key.get((m["fleet"], m["robot"], m["episode"]))
                if row is None:
                    continue
                if table is tags:
                    row.tags.append(m["tag"])
                else:
                    row.scores[m["model_id"]] = _loads(m["result"], {}) | {
                        "score": m["score"], "error": m["error"], "scored_at": m["scored_at"]}
        for r in rows:
            r.tags.sort()
        return rows

    @staticmethod
    def _row(m: Mapping[str, Any]) -> EpisodeRow:
        d = dict(m)
        d["samples"] = _loads(d.get("samples"), {})
        d["task"] = _loads(d.get("task"), None)
        d["context_values"] = _loads(d.get("context_values"), None)
        d["extra"] = _loads(d.get("extra"), {})
        return EpisodeRow(**d)

    @_db_errors
    def get(self, fleet: str, robot: str, episode: str) -> EpisodeRow | None:
        e = episodes.c
        with self._reader() as conn:
            rows = self._rows(conn, sa.select(episodes).where(e.fleet == fleet, e.robot == robot, e.episode == episode))
        return rows[0] if rows else None

    @_db_errors
    def find(self, episode: str, *, fleet: str | None = None, robot: str | None = None) -> list[EpisodeRow]:
        """Episodes with this id (any fleet/robot unless given)."""
        e = episodes.c
        stmt = sa.select(episodes).where(e.episode == episode)
        if fleet:
            stmt = stmt.where(e.fleet == fleet)
        if robot:
            stmt = stmt.where(e.robot == robot)
        with self._reader() as conn:
            return self._rows(conn, stmt.order_by(e.fleet, e.robot))

    @_db_errors
    def state(self, fleet: str, robot: str, episode: str, model_id: str | None = None) -> str | None:
        """`closed`, `announced` or `scored` (for `model_id`; None: any model); None if not catalogued."""
        row = self.get(fleet, robot, episode)
        return row.state_for(model_id) if row else None

    @_db_errors
    def unscored(self, model_id: str | None = None, older_than: float = 0.0, *, now: float | None = None,
                 retry_failed: bool = False, limit: int | None = None) -> list[EpisodeRow]:
        """Closed episodes without a result for `model_id` (None: for any model), closed at least
        `older_than` seconds ago, oldest first: what the aggregator re-announces (use `announce_count` and
        `last_announced_at` for backoff). A failed result (score None) counts as a result unless
        `retry_failed`."""
        now = time.time() if now is None else now
        e, s = episodes.c, scores.c
        has = sa.select(sa.literal(1)).where(s.fleet == e.fleet, s.robot == e.robot, s.episode == e.episode)
        if model_id is not None:
            has = has.where(s.model_id == model_id)
        if retry_failed:
            has = has.where(s.score.is_not(None))
        stmt = (sa.select(episodes).where(~sa.exists(has))
                .where(sa.func.coalesce(e.closed_at, 0.0) <= now - older_than)
                .order_by(e.closed_at, e.fleet, e.robot, e.episode))
        if limit is not None:
            stmt = stmt.limit(limit)
        with self._reader() as conn:
            return self._rows(conn, stmt)

    @_db_errors
    def query(self, *, fleet: str | Sequence[str] | None = None, robot: str | Sequence[str] | None = None,
              since: float | None = None, until: float | None = None, score_below: float | None = None,
              score_above: float | None = None, reason: str | None = None, model: str | None = None,
              tag: str | None = None, state: str | None = None, archive_root: str | os.PathLike[str] | None = None,
              limit: int | None = None) -> list[EpisodeRow]:
        """Episodes matching every given filter, by start time.

        fleet, robot: exact id(s). since/until: start time (wall clock, s since the epoch) in [since, until).
        score_below/score_above: a score (by `model`, or by any model) < / > the value (both: one score in
        between). reason: close reason, exact or a glob (`idle*`). model: only episodes with a result by this
        model. tag: has this tag. state: closed | announced | scored | unscored (for `model`, or any).
        archive_root: only rows of this archive (a shared PostgreSQL catalogue may index several)."""
        e, s, t = episodes.c, scores.c, tags.c
        stmt = sa.select(episodes)
        for col, val in ((e.fleet, fleet), (e.robot, robot)):
            if val is not None:
                stmt = stmt.where(col == val if isinstance(val, str) else col.in_(list(val)))
        started = sa.func.coalesce(e.started_at, e.closed_at)
        if since is not None:
            stmt = stmt.where(started >= since)
        if until is not None:
            stmt = stmt.where(started < until)
        if reason is not None:
            if any(ch in reason for ch in "*?"):
                stmt = stmt.where(_glob(e.reason, reason))
            else:
                stmt = stmt.where(e.reason == reason)
        same = [s.fleet == e.fleet, s.robot == e.robot, s.episode == e.episode]
        if model is not None:
            same.append(s.model_id == model)
        if score_below is not None or score_above is not None:
            cond = [*same, s.score.is_not(None)]
            if score_below is not None:
                cond.append(s.score < score_below)
            if score_above is not None:
                cond.append(s.score > score_above)
            stmt = stmt.where(sa.exists(sa.select(sa.literal(1)).where(*cond)))
        elif model is not None:
            stmt = stmt.where(sa.exists(sa.select(sa.literal(1)).where(*same)))
        if tag is not None:
            stmt = stmt.where(sa.exists(sa.select(sa.literal(1)).where(
                t.fleet == e.fleet, t.robot == e.robot, t.episode == e.episode, t.tag == tag)))
        if state is not None:
            scored = sa.exists(sa.select(sa.literal(1)).where(*same))
            if state == "scored":
                stmt = stmt.where(scored)
            elif state == "unscored":
                stmt = stmt.where(~scored)
            elif state in ("closed", "announced"):
                stmt = stmt.where(e.state == state, ~scored)
            else:
                raise CatalogueError(f"unknown state {state!r}: closed, announced, scored or unscored")
        if archive_root is not None:
            stmt = stmt.where(e.archive_root == str(Path(archive_root).resolve()))
        stmt = stmt.order_by(started, e.fleet, e.robot, e.episode)
        if limit is not None:
            stmt = stmt.limit(limit)
        with self._reader() as conn:
            return self._rows(conn, stmt)

    def iter_all(self) -> Iterator[EpisodeRow]:
        yield from self.query()

    @_db_errors
    def count(self) -> int:
        with self._reader() as conn:
            return int(conn.execute(sa.select(sa.func.count()).select_from(episodes)).scalar_one())

    # ------------------------------------------------------------------ from the files

    @_db_errors
    def rebuild(self, layout: Any, *, full: bool = True, hash_files: bool = True) -> RebuildReport:
        """Recreate the index of `layout`'s archive from its files (closed episodes and score records).

        full: re-read every episode; False (`sync`): only episodes whose MCAP size or mtime changed, plus
        score records. Rows of this archive whose files are gone are removed; an announced state is kept
        for episodes still present (an unannounced one is re-announced: at-least-once is safe)."""
        from socnav_stream.catalogue.files import episode_info, score_records

        root = Path(layout.root).resolve()
        if self.archive_root is None:
            self.archive_root = root
        report = RebuildReport()
        e = episodes.c
        with self._reader() as conn:
            known = {(r.fleet, r.robot, r.episode): (r.mcap_size, r.mcap_mtime_ns) for r in conn.execute(
                sa.select(e.fleet, e.robot, e.episode, e.mcap_size, e.mcap_mtime_ns).where(
                    e.archive_root == str(root)))}
            have_scores = {(m["fleet"], m["robot"], m["episode"], m["model_id"]): m["result"]
                           for m in conn.execute(sa.select(scores.c.fleet, scores.c.robot, scores.c.episode,
                                                           scores.c.model_id, scores.c.result)).mappings()}
        seen: set[tuple[str, str, str]] = set()
        for ref in layout.iter_closed():
            key = (ref.fleet, ref.robot, ref.episode)
            seen.add(key)
            report.episodes += 1
            mcap = Path(layout.mcap_path(ref))
            try:
                st = mcap.stat()
            except OSError:
                continue
            if full or known.get(key) != (st.st_size, st.st_mtime_ns):
                info = episode_info(layout, ref)
                if info is None:
                    report.unreadable.append(str(mcap))
                else:
                    info["archive_root"] = str(root)
                    if self.record_closed(info, hash_files=hash_files):
                        report.added += 1
                    else:
                        report.updated += 1
            for result in score_records(layout, ref):
                skey = (*key, str(result.get("model_id")))
                if full or _loads(have_scores.get(skey), None) != json.loads(_json(result)):
                    self.record_score(result)
                    report.scores += 1
        gone = [k for k in known if k not in seen]
        report.removed = self.forget(gone)
        return report

    def sync(self, layout: Any, *, hash_files: bool = True) -> RebuildReport:
        """Incremental `rebuild`: new or changed episodes and score records only."""
        return self.rebuild(layout, full=False, hash_files=hash_files)

    def prune(self, layout: Any, *, older_than_days: float | None = None, max_size: int | None = None,
              keep_rated: bool = False, include_unscored: bool = False, model: str | None = None,
              dry_run: bool = False, now: float | None = None) -> Any:
        """Sync with the files, plan retention (`catalogue.prune` rules) and, unless `dry_run`, delete.
        Returns the `PrunePlan` (its `problems` lists files that could not be removed)."""
        from socnav_stream.catalogue import prune as _prune

        self.sync(layout)
        p = _prune.plan(self, layout, older_than_days=older_than_days, max_size=max_size, keep_rated=keep_rated,
                        include_unscored=include_unscored, model=model, now=now)
        p.problems = [] if dry_run else _prune.apply(self, layout, p)
        return p

    @_db_errors
    def rated(self) -> set[tuple[str, str, str]]:
        """Episodes with human ratings: a `ratings` table's rows (added by the ratings schema version) or
        the tag `rated`."""
        out = {r.key for r in self.query(tag="rated")}
        insp = sa.inspect(self.engine)
        if insp.has_table("ratings"):
            table = sa.Table("ratings", sa.MetaData(), autoload_with=self.engine)
            if all(k in table.c for k in _EP_KEY):
                with self._reader() as conn:
                    out |= {tuple(r) for r in conn.execute(
                        sa.select(table.c.fleet, table.c.robot, table.c.episode).distinct())}  # type: ignore[misc]
        return out


def _opened_at(path: str | os.PathLike[str]) -> float | None:
    """`opened_at` of an episode MCAP's `socnav.episode` metadata (written first, so this reads little)."""
    from mcap.records import Message, Metadata
    from mcap.stream_reader import StreamReader

    try:
        with open(path, "rb") as fh:
            for record in StreamReader(fh, skip_magic=False, emit_chunks=False).records:
                if isinstance(record, Metadata) and record.name == "socnav.episode":
                    return float(record.metadata.get("opened_at", ""))
                if isinstance(record, Message):
                    return None
    except Exception:  # unreadable or cut file, no such key, not a number: unknown
        return None
    return None


def _glob(col: Any, pattern: str) -> Any:
    """A LIKE clause for a shell glob (`*`, `?`; `[` matched literally), escaping LIKE's own wildcards."""
    out = []
    for ch in pattern:
        if ch == "*":
            out.append("%")
        elif ch == "?":
            out.append("_")
        elif ch in "%_\\":
            out.append("\\" + ch)
        else:
            out.append(ch)
    return col.like("".join(out), escape="\\")


def _redact(url: str) -> str:
    return re.sub(r"://([^:/@]+):[^@]*@", r"://\1:***@", url)


def matches_reason(reason: str, pattern: str) -> bool:
    """The same reason match as `query(reason=...)`, for callers filtering in Python."""
    return fnmatch.fnmatchcase(reason, pattern) if any(ch in pattern for ch in "*?") else reason == pattern


__all__ = ["SQLITE_NAME", "Catalogue", "EpisodeRow", "RebuildReport", "metadata", "sha256_file"]
