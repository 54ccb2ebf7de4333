"""`socnav rescore`: score the archived backlog with a new model, beside the old models' scores.

Each result is recorded as the worker records it: a score record in the archive (`archive.ScoreStore`,
one file per episode and model id) and a row in the catalogue's `scores` table (keyed by model id, so old
scores stay). Episodes that already have a result by the new model id (in either place) are skipped, so a
re-run scores nothing twice; a failed result is retried only with `retry_failed`.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from socnav_stream.archive import Layout, ScoreStore
from socnav_stream.catalogue import Catalogue, EpisodeRow
from socnav_stream.errors import SocnavError
from socnav_stream.wire.messages import ScoreResult


@dataclass
class RescoreReport:
    model_id: str
    candidates: int = 0
    skipped: int = 0
    scored: int = 0
    failed: int = 0
    unreadable: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"model_id": self.model_id, "candidates": self.candidates, "skipped": self.skipped,
                "scored": self.scored, "failed": self.failed, "unreadable": self.unreadable,
                "seconds": round(self.seconds, 3)}


def make_scorer(model: str | Path, *, context_table: str | None = None, threads: int = 1) -> Any:
    """A `Scorer` for `model` with its context table: `context_table`, else the one recorded in the model,
    else the bundled table."""
    from socnav_stream.context.table import demo_table, load_table
    from socnav_stream.sn26 import Scorer

    scorer = Scorer(model, threads=threads, context_table=load_table(context_table) if context_table else None)
    if scorer.context_table is None:
        scorer.context_table = scorer.info.table() or demo_table()
    return scorer


def rescore(cat: Catalogue, layout: Layout, scorer: Any, *, since: float | None = None, fleet: str | None = None,
            batch: int = 32, retry_failed: bool = False, dry_run: bool = False,
            progress: Callable[[int, int], None] | None = None) -> RescoreReport:
    """Score every catalogued episode of `layout` (started at/after `since`, of `fleet`) that has no result
    by `scorer`'s model id yet. batch: episodes per onnxruntime run; dry_run: count only."""
    from socnav_stream.rating.service import load_trajectory

    t0 = time.perf_counter()
    model_id = scorer.info.model_id
    report = RescoreReport(model_id)
    store = ScoreStore(layout)
    rows = cat.query(fleet=fleet, since=since)  # episodes of other archives (shared catalogue): no ref, skipped
    report.candidates = len(rows)
    todo: list[tuple[EpisodeRow, Any]] = []
    for row in rows:
        ref = layout.find(*row.key)
        have = row.scores.get(model_id)
        done = have is not None and (have.get("score") is not None or not retry_failed)
        if not done and ref is not None and store.has(ref, model_id, failed=not retry_failed):
            done = True
            for rec in store.get(ref).values():  # the catalogue missed it: catch it up
                if rec.get("model_id") == model_id:
                    cat.record_score(rec)
        if done or ref is None:
            report.skipped += 1
            continue
        todo.append((row, ref))
    if dry_run:
        report.seconds = time.perf_counter() - t0
        return report
    for start in range(0, len(todo), batch):
        chunk = todo[start:start + batch]
        items, kept = [], []
        for row, ref in chunk:
            try:
                data = json.dumps(load_trajectory(row)).encode()
            except (OSError, ValueError, SocnavError) as exc:
                report.unreadable.append(f"{row.name}: {exc}")
                continue
            values = [float(v) for v in row.context_values] if row.context_values else None
            items.append((data, values))
            kept.append((row, ref))
        results = scorer.score_many(items, names=[r.episode for r, _ in kept]) if items else []
        now = time.time()
        for (row, ref), res in zip(kept, results, strict=True):
            out = ScoreResult(fleet=row.fleet, robot=row.robot, episode=row.episode, model_id=model_id,
                              flavour=res.flavour, training_data=res.training_data, feature_mode=res.feature_mode,
                              score=res.value, error=res.error, steps=res.steps,
                              context=res.context.as_dict() if res.context else None,
                              metrics={k: (v if v == v and abs(v) != float("inf") else None)
                                       for k, v in res.metrics.items()},
                              reason=row.reason, closed_at=row.closed_at or 0.0, scored_at=now, worker="rescore")
            record = out.model_dump(mode="json", exclude_none=True)
            store.record(ref, record)
            cat.record_score(record)
            if res.value is None:
                report.failed += 1
            else:
                report.scored += 1
        if progress is not None:
            progress(min(start + batch, len(todo)), len(todo))
    report.seconds = time.perf_counter() - t0
    return report
