"""The rating app's logic without HTTP: pages a rater is at, assignment on first use, items and answers.

`RatingService(store, config)`; the Starlette app (`rating.app`) only authenticates, parses and calls it.
"""

from __future__ import annotations

import csv
import io
import json
import random
import threading
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from socnav_stream.catalogue import Catalogue, EpisodeRow
from socnav_stream.errors import RatingAppError
from socnav_stream.rating.assign import ContextSampler, EpisodeKey, Item, bind_controls, build
from socnav_stream.rating.store import FIRST_EPISODE_ID, RaterRow, RatingStore
from socnav_stream.ratings.controls import PAPER, ControlDesign

GENDERS = ("female", "male", "non-binary", "transgender", "other", "not-say")
COUNTRIES = frozenset("""AD AE AF AG AI AL AM AO AQ AR AS AT AU AW AX AZ BA BB BD BE BF BG BH BI BJ BL BM BN BO BQ BR BS
BT BV BW BY BZ CA CC CD CF CG CH CI CK CL CM CN CO CR CU CV CW CX CY CZ DE DJ DK DM DO DZ EC EE EG EH ER ES ET FI FJ FK
FM FO FR GA GB GD GE GF GG GH GI GL GM GN GP GQ GR GS GT GU GW GY HK HM HN HR HT HU ID IE IL IM IN IO IQ IR IS IT JE JM
JO JP KE KG KH KI KM KN KP KR KW KY KZ LA LB LC LI LK LR LS LT LU LV LY MA MC MD ME MF MG MH MK ML MM MN MO MP MQ MR MS
MT MU MV MW MX MY MZ NA NC NE NF NG NI NL NO NP NR NU NZ OM PA PE PF PG PH PK PL PM PN PR PS PT PW PY QA RE RO RS RU RW
SA SB SC SD SE SG SH SI SJ SK SL SM SN SO SR SS ST SV SX SY SZ TC TD TF TG TH TJ TK TL TM TN TO TR TT TV TW TZ UA UG UM
US UY UZ VA VC VE VG VI VN VU WF WS YE YT ZA ZM ZW""".split())
"""ISO 3166-1 alpha-2 codes (the §H.1 country drop-down; names come from the browser's Intl.DisplayNames)."""
MAX_FRAMES = 3000
"""Longer episodes are sent to the canvas with every k-th frame (the last frame always kept)."""


@dataclass
class ServeConfig:
    """What `socnav rate serve` was started with.

    count: positions per rater (§H.2: 300); milestone: the "q/50" counter step; design: control design;
    contexts: the context pool (default: the bundled context table); fleet/since/until/score_below/
    score_above/model: restrict the pool (catalogue filters); use_queue: draw from the rating queue;
    speed: playback speed factor of the animation; seed: base seed (rater seeds derive from it and the id);
    archive_root: only episodes of this archive.
    """

    count: int = 300
    milestone: int = 50
    design: ControlDesign = PAPER
    contexts: Sequence[str] = ()
    fleet: str | None = None
    since: float | None = None
    until: float | None = None
    score_below: float | None = None
    score_above: float | None = None
    model: str | None = None
    use_queue: bool = False
    speed: float = 1.0
    seed: int = 0
    archive_root: str | None = None
    ethics: str = "(ethics approval reference: set with --ethics)"
    extra: dict[str, Any] = field(default_factory=dict)


def bundled_contexts() -> list[str]:
    """Context sentences of the bundled context table (they include the paper's 15 control contexts)."""
    path = Path(__file__).resolve().parent.parent / "data" / "contexts.csv"
    return [row["context"] for row in csv.DictReader(io.StringIO(path.read_text(encoding="utf-8")))]


def read_contexts(path: str | Path) -> list[str]:
    """A context pool: a `.csv` context table (its `context` column) or a text file, one sentence a line."""
    p = Path(path)
    text = p.read_text(encoding="utf-8")
    if p.suffix.lower() == ".csv":
        return [row["context"] for row in csv.DictReader(io.StringIO(text)) if row.get("context")]
    return [line.strip() for line in text.splitlines() if line.strip()]


def check_design(design: ControlDesign, count: int) -> None:
    if any(c.trajectory >= FIRST_EPISODE_ID or c.trajectory < 0 for c in design.controls):
        raise RatingAppError(f"control trajectory ids must be in 0..{FIRST_EPISODE_ID - 1}")
    need = max(design.fixed_positions) + 1
    if count < need:
        raise RatingAppError(f"--count {count} is too small for the control design: its fixed positions need "
                             f"at least {need} positions")


def load_trajectory(row: EpisodeRow) -> dict[str, Any]:
    """An archived episode's trajectory: its `.json`, else rebuilt from the MCAP."""
    path = row.trajectory_file
    if path is not None and path.is_file():
        data = json.loads(path.read_bytes())
        if isinstance(data, dict):
            return data
    mcap = row.mcap_file
    if mcap is None or not mcap.is_file():
        raise RatingAppError(f"{row.name}: no trajectory file and no MCAP in the archive")
    from socnav_stream.aggregator.assembly import EpisodeBuilder, Rules
    from socnav_stream.archive import trajectory_from_mcap

    return trajectory_from_mcap(mcap, builder=lambda f, r, e: EpisodeBuilder(f or "fleet", r or "robot",
                                                                             e or "episode", Rules()))


def scene_payload(trajectory: dict[str, Any]) -> dict[str, Any]:
    """What the canvas draws: `scene.describe(...).as_dict()` without episode facts (no hints for raters)."""
    from socnav_stream.scene import describe

    d = describe(trajectory).as_dict()
    d.pop("info", None)
    d.pop("context", None)
    frames = d["frames"]
    if len(frames) > MAX_FRAMES:
        step = -(-len(frames) // MAX_FRAMES)
        d["frames"] = frames[::step] + ([frames[-1]] if (len(frames) - 1) % step else [])
    return d


class RatingService:
    """store: the rating tables; config: `ServeConfig`."""

    def __init__(self, store: RatingStore, config: ServeConfig) -> None:
        check_design(config.design, config.count)
        self.store = store
        self.cat: Catalogue = store.cat
        self.config = config
        self.contexts = ContextSampler(list(config.contexts) or bundled_contexts())
        self._lock = threading.Lock()
        self._scenes: OrderedDict[EpisodeKey, bytes] = OrderedDict()

    # ------------------------------------------------------------------ pool and assignment

    def pool(self) -> list[EpisodeRow]:
        """Archived episodes to rate (catalogue filters; the rating queue in rank order with `use_queue`)."""
        c = self.config
        rows = self.cat.query(fleet=c.fleet, since=c.since, until=c.until, score_below=c.score_below,
                              score_above=c.score_above, model=c.model, archive_root=c.archive_root)
        rows = [r for r in rows if r.trajectory_file or r.mcap_file]
        if c.use_queue:
            by_key = {r.key: r for r in rows}
            queued = [by_key[e.episode] for e in self.store.queue() if e.episode in by_key]
            if not queued:
                raise RatingAppError("the rating queue is empty (or none of it matches the filters): "
                                     "run `socnav rate queue` first")
            return queued
        if not rows:
            raise RatingAppError("no archived episodes match (catalogue empty? run `socnav catalogue rebuild`)")
        return rows

    def assignment(self, rater: RaterRow) -> list[Item]:
        """The rater's items, assigned on first use (§H.2) and stored, so a reload gets the same ones."""
        got = self.store.assignment(rater.rater).items
        if got:
            return got
        with self._lock:
            got = self.store.assignment(rater.rater).items
            if got:
                return got
            c = self.config
            keys = [r.key for r in self.pool()]
            ids = self.store.episode_ids(keys)
            binding = self.store.controls()
            missing = [x for x in c.design.controls if x.trajectory not in binding]
            if missing:
                binding = self.store.bind_controls(bind_controls(c.design, keys, random.Random(f"controls:{c.seed}")))
            rng = random.Random(f"{c.seed}:{rater.rater}")
            offset = self.store.n_assigned_random() if c.use_queue else None
            items = build(c.count, keys, ids, self.contexts, c.design, binding, rng, queue_offset=offset)
            self.store.store_assignment(rater.rater, items, c.design.to_dict())
            return self.store.assignment(rater.rater).items

    # ------------------------------------------------------------------ pages

    def state(self, rater: RaterRow) -> dict[str, Any]:
        """Where the rater is (page, answered positions with their scores, next position) for the client."""
        if rater.consent_at is None:
            page = "welcome"
        elif rater.instructions_at is None:
            page = "instructions"
        elif rater.demographics is None:
            page = "demographics"
        elif rater.finished_at is not None:
            page = "done"
        else:
            page = "rating"
        out: dict[str, Any] = {"page": page, "count": self.config.count, "milestone": self.config.milestone,
                               "speed": self.config.speed, "ethics": self.config.ethics}
        if page in ("rating", "done"):
            items = self.assignment(rater)
            answers = {a.position: a.score for a in self.store.answers(rater.rater)}
            nxt = next((it.position for it in items if it.position not in answers), len(items))
            out.update(count=len(items), answered=len(answers), next=nxt,
                       scores={str(k): v for k, v in sorted(answers.items())})
            if nxt >= len(items) and page == "rating":
                self.store.update_rater(rater.rater, finished_at=time.time())
                out["page"] = "done"
        return out

    def item(self, rater: RaterRow, position: int) -> bytes:
        """One position's JSON for the client: context, scene, the rater's own stored answer. Positions
        after the first unanswered one are refused (an answer is required before "next")."""
        items = self.assignment(rater)
        answers = {a.position: a.score for a in self.store.answers(rater.rater)}
        nxt = next((it.position for it in items if it.position not in answers), len(items))
        if position < 0 or position >= len(items):
            raise RatingAppError(f"position {position} is outside 0..{len(items) - 1}")
        if position > nxt:
            raise RatingAppError(f"position {position} is not open yet: answer position {nxt} first")
        it = items[position]
        self.store.mark_served(rater.rater, position, time.time())
        head = json.dumps({"position": position, "count": len(items), "context": it.context,
                           "answer": answers.get(position), "next": nxt})
        return (head[:-1] + ',"scene":').encode() + self.scene(it.episode) + b"}"

    def scene(self, key: EpisodeKey) -> bytes:
        with self._lock:
            hit = self._scenes.get(key)
            if hit is not None:
                self._scenes.move_to_end(key)
                return hit
        row = self.cat.get(*key)
        if row is None:
            raise RatingAppError(f"{'/'.join(key)} is no longer in the catalogue")
        data = json.dumps(scene_payload(load_trajectory(row)), separators=(",", ":")).encode()
        with self._lock:
            self._scenes[key] = data
            while len(self._scenes) > 64:
                self._scenes.popitem(last=False)
        return data

    def answer(self, rater: RaterRow, position: int, score: float, time_to_answer: float | None,
               replays: int) -> dict[str, Any]:
        """Store an answer at an open position (the next one or an earlier one: "prev" can change it)."""
        items = self.assignment(rater)
        answers = {a.position for a in self.store.answers(rater.rater)}
        nxt = next((it.position for it in items if it.position not in answers), len(items))
        if position < 0 or position >= len(items):
            raise RatingAppError(f"position {position} is outside 0..{len(items) - 1}")
        if position > nxt:
            raise RatingAppError(f"position {position} is not open yet: answer position {nxt} first")
        if rater.finished_at is not None:
            raise RatingAppError("this questionnaire was already sent")
        served = self.store.assignment(rater.rater).served.get(position)
        if served is None:
            raise RatingAppError(f"position {position} was never shown")
        self.store.save_answer(rater.rater, items[position], score, time_to_answer, replays, served)
        return self.state(self.store.rater(rater.rater) or rater)
