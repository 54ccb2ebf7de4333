"""`socnav rate queue`: which archived episodes to rate next (active learning over the catalogue).

Strategies (ties broken by fewer human ratings, then start time):
* `uncertain`: a model's score closest to its decision threshold (`threshold`, default 0.5);
* `low-score`: lowest score first (what the fleet probably does worst);
* `disagreement`: largest spread between the scores of two models (or all models of the episode);
* `coverage`: round-robin over (context category, close reason) strata, least-rated first, so the
  rated set covers contexts and close reasons evenly.
"""

from __future__ import annotations

from collections.abc import Sequence

from socnav_stream.catalogue import EpisodeRow
from socnav_stream.errors import RatingAppError
from socnav_stream.rating.assign import category
from socnav_stream.rating.store import QueueEntry

STRATEGIES = ("uncertain", "low-score", "disagreement", "coverage")


def _score(row: EpisodeRow, model: str | None) -> float | None:
    return row.score(model)


def plan(rows: Sequence[EpisodeRow], strategy: str, size: int, *, rated: dict[tuple[str, str, str], int] | None = None,
         model: str | None = None, other_model: str | None = None, threshold: float = 0.5) -> list[QueueEntry]:
    """The queue: at most `size` entries in rank order.

    rows: candidate episodes (catalogue rows with scores); rated: human ratings per episode so far;
    model/other_model: the model(s) whose scores count (None: the latest / all models); threshold: for
    `uncertain`."""
    if strategy not in STRATEGIES:
        raise RatingAppError(f"unknown strategy {strategy!r}: {', '.join(STRATEGIES)}")
    rated = rated or {}
    scored: list[tuple[tuple[float, ...], EpisodeRow, float | None, str]] = []
    if strategy in ("uncertain", "low-score"):
        for r in rows:
            s = _score(r, model)
            if s is None:
                continue
            v = abs(s - threshold) if strategy == "uncertain" else s
            why = f"score {s:.3f}, {v:.3f} from {threshold}" if strategy == "uncertain" else f"score {s:.3f}"
            scored.append(((v, rated.get(r.key, 0), r.started_at or 0.0), r, v, why))
    elif strategy == "disagreement":
        for r in rows:
            if other_model is not None:
                a, b = _score(r, model), _score(r, other_model)
                vals = [a, b] if a is not None and b is not None else []
            else:
                vals = [s["score"] for s in r.scores.values() if s.get("score") is not None]
            if len(vals) < 2:
                continue
            spread = max(vals) - min(vals)
            scored.append(((-spread, rated.get(r.key, 0), r.started_at or 0.0), r, spread,
                           f"models differ by {spread:.3f}"))
    else:
        strata: dict[tuple[str, str], list[EpisodeRow]] = {}
        for r in sorted(rows, key=lambda r: (rated.get(r.key, 0), r.started_at or 0.0)):
            strata.setdefault((category(r.context or ""), r.reason or ""), []).append(r)
        order = sorted(strata)
        depth = 0
        while len(scored) < size and any(depth < len(strata[k]) for k in order):
            for k in order:
                if depth < len(strata[k]) and len(scored) < size:
                    r = strata[k][depth]
                    scored.append(((float(len(scored)),), r, float(rated.get(r.key, 0)),
                                   f"stratum {k[0]}/{k[1] or '-'}, {rated.get(r.key, 0)} rating(s)"))
            depth += 1
    scored.sort(key=lambda x: x[0])
    return [QueueEntry(r.key, i, strategy, v, why) for i, (_, r, v, why) in enumerate(scored[:size])]
