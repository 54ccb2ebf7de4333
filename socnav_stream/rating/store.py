"""The rating app's tables in the catalogue database (schema version 2, `catalogue.schema`).

Raters are known only by the sha256 of their invitation token; every read and write below takes the
rater id that the token resolved to, so one rater's requests can never name another rater's rows.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import secrets
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import sqlalchemy as sa

from socnav_stream.catalogue import Catalogue
from socnav_stream.catalogue.schema import (
    rating_assignments,
    rating_queue,
    rating_raters,
    rating_trajectories,
    ratings,
)
from socnav_stream.rating.assign import EpisodeKey, Item

FIRST_EPISODE_ID = 100001
"""Export trajectory ids of ordinary episodes start here; control ids (the design's) must stay below."""


def token_hash(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8", "surrogatepass")).hexdigest()


@dataclass
class RaterRow:
    """One invited rater (never holds the token itself)."""

    rater: str
    note: str = ""
    created_at: float = 0.0
    consent_at: float | None = None
    instructions_at: float | None = None
    demographics: dict[str, Any] | None = None
    demographics_at: float | None = None
    assigned_at: float | None = None
    finished_at: float | None = None
    n_positions: int = 0
    design: dict[str, Any] | None = None


@dataclass
class AnswerRow:
    rater: str
    position: int
    episode: EpisodeKey
    trajectory: int
    context: str
    kind: str
    score: float
    time_to_answer: float | None
    replays: int
    served_at: float | None
    answered_at: float
    revisions: int = 0


@dataclass
class QueueEntry:
    episode: EpisodeKey
    rank: int
    strategy: str
    value: float | None = None
    why: str = ""


@dataclass
class Assignment:
    items: list[Item] = field(default_factory=list)
    served: dict[int, float] = field(default_factory=dict)


def _rater(m: Any) -> RaterRow:
    d = dict(m)
    d.pop("token_sha256", None)
    d["demographics"] = json.loads(d["demographics"]) if d.get("demographics") else None
    d["design"] = json.loads(d["design"]) if d.get("design") else None
    return RaterRow(**d)


class RatingStore:
    """Rating data of one catalogue. cat: an open `Catalogue` (the store does not close it)."""

    def __init__(self, cat: Catalogue) -> None:
        self.cat = cat
        self.engine = cat.engine

    # ------------------------------------------------------------------ raters

    def invite(self, count: int, note: str = "", *, now: float | None = None) -> list[tuple[str, str]]:
        """Create `count` raters; returns (rater id, token) pairs. Only the token's hash is stored."""
        now = time.time() if now is None else now
        stamp = _dt.datetime.fromtimestamp(now, _dt.UTC).strftime("%Y%m%d-%H%M%S")
        out = []
        with self.engine.begin() as conn:
            for i in range(count):
                token = secrets.token_urlsafe(24)
                rater = f"r{stamp}-{i:04d}-{secrets.token_hex(3)}"  # sorts in invitation order (file order)
                conn.execute(rating_raters.insert().values(rater=rater, token_sha256=token_hash(token), note=note,
                                                           created_at=now))
                out.append((rater, token))
        return out

    def rater_for_token(self, token: str) -> RaterRow | None:
        if not token or len(token) > 200:
            return None
        with self.cat._reader() as conn:
            m = conn.execute(sa.select(rating_raters).where(
                rating_raters.c.token_sha256 == token_hash(token))).mappings().first()
        return _rater(m) if m else None

    def rater(self, rater: str) -> RaterRow | None:
        with self.cat._reader() as conn:
            m = conn.execute(sa.select(rating_raters).where(rating_raters.c.rater == rater)).mappings().first()
        return _rater(m) if m else None

    def raters(self) -> list[RaterRow]:
        with self.cat._reader() as conn:
            stmt = sa.select(rating_raters).order_by(rating_raters.c.rater)
            return [_rater(m) for m in conn.execute(stmt).mappings()]

    def update_rater(self, rater: str, **values: Any) -> None:
        """Set columns of one rater (`demographics`/`design` given as dicts)."""
        for k in ("demographics", "design"):
            if k in values and values[k] is not None:
                values[k] = json.dumps(values[k], sort_keys=True)
        with self.engine.begin() as conn:
            conn.execute(rating_raters.update().where(rating_raters.c.rater == rater).values(**values))

    def wipe(self, rater: str) -> None:
        """"cancel" (§H.1): delete the rater's answers, assignment, demographics and consent; the token stays
        valid and starts afresh."""
        with self.engine.begin() as conn:
            conn.execute(ratings.delete().where(ratings.c.rater == rater))
            conn.execute(rating_assignments.delete().where(rating_assignments.c.rater == rater))
            conn.execute(rating_raters.update().where(rating_raters.c.rater == rater).values(
                consent_at=None, instructions_at=None, demographics=None, demographics_at=None, assigned_at=None,
                finished_at=None, n_positions=0, design=None))

    # ------------------------------------------------------------------ export trajectory ids

    def episode_ids(self, episodes: Iterable[EpisodeKey]) -> dict[EpisodeKey, int]:
        """Stable export ids of ordinary episodes, allocating new ones (from `FIRST_EPISODE_ID`) as needed."""
        wanted = list(dict.fromkeys(episodes))
        for attempt in range(3):  # two servers on one PostgreSQL catalogue may race for the same new ids
            try:
                return self._episode_ids(wanted)
            except sa.exc.IntegrityError:
                if attempt == 2:
                    raise
        return {}

    def _episode_ids(self, wanted: list[EpisodeKey]) -> dict[EpisodeKey, int]:
        t = rating_trajectories.c
        with self.engine.begin() as conn:
            have = {(r.fleet, r.robot, r.episode): int(r.trajectory) for r in conn.execute(
                sa.select(t.fleet, t.robot, t.episode, t.trajectory).where(t.role == "episode"))}
            top = conn.execute(sa.select(sa.func.max(t.trajectory)).where(t.role == "episode")).scalar()
            nxt = max(int(top or 0) + 1, FIRST_EPISODE_ID)
            now = time.time()
            for key in wanted:
                if key not in have:
                    conn.execute(rating_trajectories.insert().values(trajectory=nxt, fleet=key[0], robot=key[1],
                                                                     episode=key[2], role="episode", created_at=now))
                    have[key] = nxt
                    nxt += 1
        return {k: have[k] for k in wanted}

    def controls(self) -> dict[int, EpisodeKey]:
        """Bound control trajectory ids -> episode."""
        t = rating_trajectories.c
        with self.cat._reader() as conn:
            return {int(r.trajectory): (r.fleet, r.robot, r.episode) for r in conn.execute(
                sa.select(t.trajectory, t.fleet, t.robot, t.episode).where(t.role == "control"))}

    def bind_controls(self, binding: dict[int, EpisodeKey]) -> dict[int, EpisodeKey]:
        """Store the control ids not bound yet; returns the complete binding (earlier bindings win)."""
        t = rating_trajectories.c
        with self.engine.begin() as conn:
            taken = {int(r.trajectory): (r.role, (r.fleet, r.robot, r.episode)) for r in conn.execute(
                sa.select(t.trajectory, t.role, t.fleet, t.robot, t.episode))}
            now = time.time()
            for tid, key in binding.items():
                if tid not in taken:
                    conn.execute(rating_trajectories.insert().values(trajectory=tid, fleet=key[0], robot=key[1],
                                                                     episode=key[2], role="control", created_at=now))
                    taken[tid] = ("control", key)
        return {tid: key for tid, (role, key) in taken.items() if role == "control"}

    def trajectory_map(self) -> dict[int, tuple[EpisodeKey, str]]:
        """Every export id -> (episode, role)."""
        t = rating_trajectories.c
        with self.cat._reader() as conn:
            return {int(r.trajectory): ((r.fleet, r.robot, r.episode), r.role) for r in conn.execute(
                sa.select(t.trajectory, t.fleet, t.robot, t.episode, t.role))}

    # ------------------------------------------------------------------ assignments

    def assignment(self, rater: str) -> Assignment:
        a = rating_assignments.c
        out = Assignment()
        with self.cat._reader() as conn:
            for r in conn.execute(sa.select(rating_assignments).where(a.rater == rater).order_by(a.position)):
                out.items.append(Item(int(r.position), r.kind, (r.fleet, r.robot, r.episode), int(r.trajectory),
                                      r.context, r.category))
                if r.served_at is not None:
                    out.served[int(r.position)] = float(r.served_at)
        return out

    def store_assignment(self, rater: str, items: Sequence[Item], design: dict[str, Any]) -> bool:
        """Store a rater's items unless they already have some; True if stored."""
        a = rating_assignments.c
        try:
            with self.engine.begin() as conn:
                if conn.execute(sa.select(sa.func.count()).where(a.rater == rater)).scalar_one():
                    return False
                self._insert_items(conn, rater, items, design)
        except sa.exc.IntegrityError:  # another server process assigned this rater at the same moment
            return False
        return True

    @staticmethod
    def _insert_items(conn: sa.Connection, rater: str, items: Sequence[Item], design: dict[str, Any]) -> None:
        conn.execute(rating_assignments.insert(), [
            {"rater": rater, "position": it.position, "kind": it.kind, "fleet": it.episode[0],
             "robot": it.episode[1], "episode": it.episode[2], "trajectory": it.trajectory,
             "context": it.context, "category": it.category} for it in items])
        conn.execute(rating_raters.update().where(rating_raters.c.rater == rater).values(
            assigned_at=time.time(), n_positions=len(items), design=json.dumps(design, sort_keys=True)))

    def mark_served(self, rater: str, position: int, at: float) -> float:
        """Note the first time an item was sent; returns that time."""
        a = rating_assignments.c
        with self.engine.begin() as conn:
            conn.execute(rating_assignments.update().where(a.rater == rater, a.position == position,
                                                           a.served_at.is_(None)).values(served_at=at))
            got = conn.execute(sa.select(a.served_at).where(a.rater == rater, a.position == position)).scalar()
        return float(got) if got is not None else at

    def assigned_counts(self) -> dict[EpisodeKey, int]:
        """How many random positions of all raters show each episode (for queue coverage)."""
        a = rating_assignments.c
        with self.cat._reader() as conn:
            return {(r.fleet, r.robot, r.episode): int(r.n) for r in conn.execute(
                sa.select(a.fleet, a.robot, a.episode, sa.func.count().label("n")).where(a.kind == "random")
                .group_by(a.fleet, a.robot, a.episode))}

    def n_assigned_random(self) -> int:
        a = rating_assignments.c
        with self.cat._reader() as conn:
            return int(conn.execute(sa.select(sa.func.count()).where(a.kind == "random")).scalar_one())

    # ------------------------------------------------------------------ answers

    def save_answer(self, rater: str, item: Item, score: float, time_to_answer: float | None, replays: int,
                    served_at: float | None, *, now: float | None = None) -> None:
        """Insert or replace the rater's answer at `item.position` (a revisit counts a revision)."""
        now = time.time() if now is None else now
        values = {"rater": rater, "position": item.position, "fleet": item.episode[0], "robot": item.episode[1],
                  "episode": item.episode[2], "trajectory": item.trajectory, "context": item.context,
                  "kind": item.kind, "score": float(score), "time_to_answer": time_to_answer,
                  "replays": int(replays), "served_at": served_at, "answered_at": now, "revisions": 0}
        stmt = self.cat._insert(ratings).values(**values)
        stmt = stmt.on_conflict_do_update(index_elements=["rater", "position"], set_={
            "score": stmt.excluded.score, "time_to_answer": stmt.excluded.time_to_answer,
            "replays": stmt.excluded.replays, "answered_at": stmt.excluded.answered_at,
            "revisions": ratings.c.revisions + 1})
        with self.engine.begin() as conn:
            conn.execute(stmt)

    def answers(self, rater: str | None = None) -> list[AnswerRow]:
        """Answers of one rater (None: of everyone), by rater and position."""
        r = ratings.c
        stmt = sa.select(ratings).order_by(r.rater, r.position)
        if rater is not None:
            stmt = stmt.where(r.rater == rater)
        with self.cat._reader() as conn:
            return [AnswerRow(m.rater, int(m.position), (m.fleet, m.robot, m.episode), int(m.trajectory), m.context,
                              m.kind, float(m.score), m.time_to_answer, int(m.replays), m.served_at,
                              float(m.answered_at), int(m.revisions)) for m in conn.execute(stmt)]

    def answer_counts(self) -> dict[EpisodeKey, int]:
        r = ratings.c
        with self.cat._reader() as conn:
            return {(m.fleet, m.robot, m.episode): int(m.n) for m in conn.execute(
                sa.select(r.fleet, r.robot, r.episode, sa.func.count().label("n"))
                .group_by(r.fleet, r.robot, r.episode))}

    # ------------------------------------------------------------------ queue

    def replace_queue(self, entries: Sequence[QueueEntry]) -> None:
        now = time.time()
        with self.engine.begin() as conn:
            conn.execute(rating_queue.delete())
            if entries:
                conn.execute(rating_queue.insert(), [
                    {"fleet": e.episode[0], "robot": e.episode[1], "episode": e.episode[2], "rank": e.rank,
                     "strategy": e.strategy, "value": e.value, "why": e.why, "queued_at": now} for e in entries])

    def queue(self) -> list[QueueEntry]:
        q = rating_queue.c
        with self.cat._reader() as conn:
            return [QueueEntry((m.fleet, m.robot, m.episode), int(m.rank), m.strategy, m.value, m.why)
                    for m in conn.execute(sa.select(rating_queue).order_by(q.rank))]
