"""The catalogue's tables (SQLAlchemy Core) and its forward migrations.

Version history (`schema_version` holds one row per applied migration):
1. `episodes` (one row per closed episode: identity, close facts, counts, files with sizes and sha256,
   state closed → announced), `scores` (one row per episode and model id) and `tags`.
2. the rating app (`socnav rate`): `rating_raters` (invitation token hash, consent, demographics, control
   design), `rating_assignments` (per rater and questionnaire position: the episode, its export trajectory
   id and the context), `ratings` (the answers with timings), `rating_trajectories` (stable integer ids of
   rated episodes for the §A.9 rater files; control ids are the design's) and `rating_queue`.

Adding a version (e.g. the ratings tables): define the new tables on `metadata` here, write a function
`_v2(conn)` that creates or alters exactly what changed (`table.create(conn)`, `ALTER TABLE ...`), and
append `(2, "description", _v2)` to `MIGRATIONS`. Migrations only go forward and run in one transaction
under a lock, so concurrent openers of a fresh database apply each one once.
"""

from __future__ import annotations

from collections.abc import Callable

import sqlalchemy as sa

metadata = sa.MetaData()

_ID = sa.String(64)

schema_version = sa.Table(
    "schema_version", metadata,
    sa.Column("version", sa.Integer, primary_key=True, autoincrement=False),
    sa.Column("description", sa.Text, nullable=False),
    sa.Column("applied_at", sa.Double, nullable=False),
)

episodes = sa.Table(
    "episodes", metadata,
    sa.Column("fleet", _ID, primary_key=True),
    sa.Column("robot", _ID, primary_key=True),
    sa.Column("episode", _ID, primary_key=True),
    sa.Column("day", sa.String(10)),
    sa.Column("state", sa.String(16), nullable=False, server_default="closed"),  # closed | announced
    sa.Column("reason", sa.Text, nullable=False, server_default=""),
    sa.Column("started_at", sa.Double),  # wall clock, s since the epoch (the MCAP's opened_at)
    sa.Column("closed_at", sa.Double),
    sa.Column("t_start", sa.Double),  # producer clock of the first and last robot sample
    sa.Column("t_end", sa.Double),
    sa.Column("duration", sa.Double),
    sa.Column("frames", sa.Integer, nullable=False, server_default="0"),
    sa.Column("samples", sa.Text, nullable=False, server_default="{}"),  # JSON: stream -> count
    sa.Column("lost_samples", sa.Integer, nullable=False, server_default="0"),
    sa.Column("late_samples", sa.Integer, nullable=False, server_default="0"),
    sa.Column("rejected_samples", sa.Integer, nullable=False, server_default="0"),
    sa.Column("task_id", sa.Text),
    sa.Column("task", sa.Text),  # JSON of the opening/latest task
    sa.Column("context", sa.Text),
    sa.Column("context_values", sa.Text),  # JSON list of 10 numbers
    sa.Column("aggregator", sa.Text, nullable=False, server_default=""),
    sa.Column("archive_root", sa.Text),
    sa.Column("mcap_path", sa.Text),  # relative to archive_root when inside it
    sa.Column("mcap_size", sa.BigInteger),
    sa.Column("mcap_sha256", sa.String(64)),
    sa.Column("mcap_mtime_ns", sa.BigInteger),
    sa.Column("trajectory_path", sa.Text),
    sa.Column("trajectory_size", sa.BigInteger),
    sa.Column("trajectory_sha256", sa.String(64)),
    sa.Column("announced_at", sa.Double),  # first announcement
    sa.Column("last_announced_at", sa.Double),
    sa.Column("announce_count", sa.Integer, nullable=False, server_default="0"),
    sa.Column("recorded_at", sa.Double, nullable=False),
    sa.Column("extra", sa.Text, nullable=False, server_default="{}"),  # JSON: anything else worth keeping
    sa.Index("ix_episodes_started", "started_at"),
    sa.Index("ix_episodes_closed", "closed_at"),
    sa.Index("ix_episodes_state", "state"),
)

scores = sa.Table(
    "scores", metadata,
    sa.Column("fleet", _ID, primary_key=True),
    sa.Column("robot", _ID, primary_key=True),
    sa.Column("episode", _ID, primary_key=True),
    sa.Column("model_id", sa.String(200), primary_key=True),
    sa.Column("score", sa.Double),  # NULL with `error` when the episode could not be scored
    sa.Column("error", sa.Text),
    sa.Column("steps", sa.Integer, nullable=False, server_default="0"),
    sa.Column("flavour", sa.Text, nullable=False, server_default=""),
    sa.Column("training_data", sa.Text, nullable=False, server_default=""),
    sa.Column("feature_mode", sa.Text, nullable=False, server_default=""),
    sa.Column("worker", sa.Text, nullable=False, server_default=""),
    sa.Column("scored_at", sa.Double),
    sa.Column("recorded_at", sa.Double, nullable=False),
    sa.Column("result", sa.Text, nullable=False),  # the full score record (JSON)
    sa.Index("ix_scores_model", "model_id", "score"),
)

tags = sa.Table(
    "tags", metadata,
    sa.Column("fleet", _ID, primary_key=True),
    sa.Column("robot", _ID, primary_key=True),
    sa.Column("episode", _ID, primary_key=True),
    sa.Column("tag", sa.String(200), primary_key=True),
    sa.Index("ix_tags_tag", "tag"),
)


rating_raters = sa.Table(
    "rating_raters", metadata,
    sa.Column("rater", _ID, primary_key=True),
    sa.Column("token_sha256", sa.String(64), nullable=False, unique=True),
    sa.Column("note", sa.Text, nullable=False, server_default=""),
    sa.Column("created_at", sa.Double, nullable=False),
    sa.Column("consent_at", sa.Double),
    sa.Column("instructions_at", sa.Double),
    sa.Column("demographics", sa.Text),  # JSON {country, age, gender}
    sa.Column("demographics_at", sa.Double),
    sa.Column("assigned_at", sa.Double),
    sa.Column("finished_at", sa.Double),
    sa.Column("n_positions", sa.Integer, nullable=False, server_default="0"),
    sa.Column("design", sa.Text),  # JSON of the control design used for this rater
)

rating_assignments = sa.Table(
    "rating_assignments", metadata,
    sa.Column("rater", _ID, primary_key=True),
    sa.Column("position", sa.Integer, primary_key=True, autoincrement=False),
    sa.Column("kind", sa.String(16), nullable=False),  # random | control | repeat
    sa.Column("fleet", _ID, nullable=False),
    sa.Column("robot", _ID, nullable=False),
    sa.Column("episode", _ID, nullable=False),
    sa.Column("trajectory", sa.Integer, nullable=False),
    sa.Column("context", sa.Text, nullable=False),
    sa.Column("category", sa.String(32), nullable=False, server_default=""),
    sa.Column("served_at", sa.Double),  # first time the item was sent to the rater
)

ratings = sa.Table(
    "ratings", metadata,
    sa.Column("rater", _ID, primary_key=True),
    sa.Column("position", sa.Integer, primary_key=True, autoincrement=False),
    sa.Column("fleet", _ID, nullable=False),
    sa.Column("robot", _ID, nullable=False),
    sa.Column("episode", _ID, nullable=False),
    sa.Column("trajectory", sa.Integer, nullable=False),
    sa.Column("context", sa.Text, nullable=False),
    sa.Column("kind", sa.String(16), nullable=False),
    sa.Column("score", sa.Double, nullable=False),
    sa.Column("time_to_answer", sa.Double),  # s from the slider appearing to the answer (browser clock)
    sa.Column("replays", sa.Integer, nullable=False, server_default="0"),
    sa.Column("served_at", sa.Double),
    sa.Column("answered_at", sa.Double, nullable=False),
    sa.Column("revisions", sa.Integer, nullable=False, server_default="0"),
    sa.Index("ix_ratings_episode", "fleet", "robot", "episode"),
)

rating_trajectories = sa.Table(
    "rating_trajectories", metadata,
    sa.Column("trajectory", sa.Integer, primary_key=True, autoincrement=False),
    sa.Column("fleet", _ID, nullable=False),
    sa.Column("robot", _ID, nullable=False),
    sa.Column("episode", _ID, nullable=False),
    sa.Column("role", sa.String(32), nullable=False),  # "episode", or "control" for a design's control id
    sa.Column("created_at", sa.Double, nullable=False),
    sa.UniqueConstraint("fleet", "robot", "episode", "role", "trajectory", name="uq_rating_trajectories"),
    sa.Index("ix_rating_trajectories_episode", "fleet", "robot", "episode", "role"),
)

rating_queue = sa.Table(
    "rating_queue", metadata,
    sa.Column("fleet", _ID, primary_key=True),
    sa.Column("robot", _ID, primary_key=True),
    sa.Column("episode", _ID, primary_key=True),
    sa.Column("rank", sa.Integer, nullable=False),
    sa.Column("strategy", sa.String(32), nullable=False),
    sa.Column("value", sa.Double),
    sa.Column("why", sa.Text, nullable=False, server_default=""),
    sa.Column("queued_at", sa.Double, nullable=False),
    sa.Index("ix_rating_queue_rank", "rank"),
)


def _v1(conn: sa.Connection) -> None:
    for table in (episodes, scores, tags):
        table.create(conn, checkfirst=True)


def _v2(conn: sa.Connection) -> None:
    for table in (rating_raters, rating_assignments, ratings, rating_trajectories, rating_queue):
        table.create(conn, checkfirst=True)


Migration = tuple[int, str, Callable[[sa.Connection], None]]
MIGRATIONS: list[Migration] = [
    (1, "episodes, scores, tags", _v1),
    (2, "ratings", _v2),
]
SCHEMA_VERSION = MIGRATIONS[-1][0]
