"""Questionnaire assignment (SN26_SPEC §H.2): which episode and which context each position shows.

* Random positions: episodes drawn from the pool (uniformly with replacement, as the paper; or, from a
  rating queue, in queue order so that raters together cover the queue), contexts drawn independently of
  the episode, balanced by category (§H.2: categories equiprobable, "lab" and "fire" 4× rarer; drawing a
  category first and then a line of it is the paper's rejection sampling without its routine/"routine
  tasks" mismatch).
* Fixed positions: the control design's (trajectory, context) pairs at its control positions, and the
  same pair again at each repeat position (§F.1). Control trajectory ids are bound once to archived
  episodes (`bind_controls`), so every rater sees the same control set.
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from dataclasses import dataclass

from socnav_stream.ratings.controls import ControlDesign

CATEGORIES = ("assign", "battery", "routine", "delivery", "collection", "explores", "clean", "lab", "fire")
"""Context categories by keyword, matched in this order (§H.2); a context matching none is `other`."""
RARE = {"lab": 0.25, "fire": 0.25}
OTHER = "other"

EpisodeKey = tuple[str, str, str]


def category(context: str) -> str:
    """The §H.2 category of a context sentence: the first keyword it contains (case-insensitive)."""
    low = context.lower()
    for name in CATEGORIES:
        if name in low:
            return name
    return OTHER


def category_weights(contexts: Sequence[str]) -> dict[str, float]:
    """Probability of each category present in `contexts` (equal, lab and fire ×1/4), summing to 1."""
    present = sorted({category(c) for c in contexts})
    raw = {c: RARE.get(c, 1.0) for c in present}
    total = sum(raw.values())
    return {c: w / total for c, w in raw.items()}


class ContextSampler:
    """Draws contexts balanced by category. contexts: the pool (duplicates removed, order kept)."""

    def __init__(self, contexts: Sequence[str]) -> None:
        pool = list(dict.fromkeys(c.strip() for c in contexts if c and c.strip()))
        if not pool:
            raise ValueError("the context pool is empty")
        self.by_category: dict[str, list[str]] = {}
        for c in pool:
            self.by_category.setdefault(category(c), []).append(c)
        self.weights = category_weights(pool)
        self._names = list(self.weights)
        self._w = [self.weights[n] for n in self._names]

    def draw(self, rng: random.Random) -> tuple[str, str]:
        """(context, category)."""
        cat = rng.choices(self._names, weights=self._w)[0]
        return rng.choice(self.by_category[cat]), cat


@dataclass(frozen=True)
class Item:
    """One questionnaire position. kind: random | control | repeat; trajectory: the export id (§A.9)."""

    position: int
    kind: str
    episode: EpisodeKey
    trajectory: int
    context: str
    category: str


def build(n_positions: int, pool: Sequence[EpisodeKey], ids: dict[EpisodeKey, int], contexts: ContextSampler,
          design: ControlDesign, controls: dict[int, EpisodeKey], rng: random.Random, *,
          queue_offset: int | None = None) -> list[Item]:
    """The `n_positions` items of one rater.

    pool: episodes for the random positions; ids: their export trajectory ids; contexts: the context
    sampler; design: control positions/repeats; controls: design trajectory id -> bound episode;
    rng: the rater's random generator; queue_offset: None draws uniformly with replacement, an int walks
    `pool` (a rating queue, in rank order) cyclically from that offset.
    """
    if not pool:
        raise ValueError("no archived episodes to rate")
    items: list[Item] = []
    k = 0
    for q in range(n_positions):
        ctrl = design.control_at(q) if q in design.fixed_positions else None
        if ctrl is not None:
            kind = "control" if q in design.control_positions else "repeat"
            items.append(Item(q, kind, controls[ctrl.trajectory], ctrl.trajectory, ctrl.context,
                              category(ctrl.context)))
            continue
        if queue_offset is None:
            ep = pool[rng.randrange(len(pool))]
        else:
            ep = pool[(queue_offset + k) % len(pool)]
            k += 1
        ctx, cat = contexts.draw(rng)
        items.append(Item(q, "random", ep, ids[ep], ctx, cat))
    return items


def bind_controls(design: ControlDesign, pool: Sequence[EpisodeKey], rng: random.Random) -> dict[int, EpisodeKey]:
    """Design control trajectory id -> an episode of `pool`: distinct episodes while the pool has enough,
    then cycling (a small archive); fixed once chosen (stored by the caller)."""
    if not pool:
        raise ValueError("no archived episodes to bind the control set to")
    order = list(pool)
    rng.shuffle(order)
    out: dict[int, EpisodeKey] = {}
    for i, c in enumerate(design.controls):
        out.setdefault(c.trajectory, order[i % len(order)])
    return out


def random_slots(design: ControlDesign, n_positions: int) -> int:
    """How many positions of a questionnaire are random (not fixed)."""
    return sum(1 for q in range(n_positions) if q not in design.fixed_positions)
