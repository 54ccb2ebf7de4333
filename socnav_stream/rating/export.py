"""`socnav rate export` and `socnav rate status`: the stored answers as the paper's rater files (§A.9).

Export layout (everything the rater-file tools need, unchanged):

    OUT/ratings/<rater>.json            one questionnaire per rater: answers, indices, descriptions, age,
                                        gender, country (§A.9, proper JSON) plus `schema`, `rater` and the
                                        explicit `ratings` tuples with episode ids and timings (§H.3)
    OUT/design.json                     the control design the raters were given (`--design` of the tools)
    OUT/trajectories/archive/NNNNNNNNN.json   the rated episodes' trajectories by export id (§A.11)
    OUT/trajectories/trajectory_variants.json  one group per archived episode (a control copy included)
    OUT/episodes.json                   export id -> fleet/robot/episode

so that `socnav raters quality OUT/ratings --design OUT/design.json`, `raters select`, `label --trajectories
OUT/trajectories --ratings ...`, `split` and `train` run on it.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from socnav_stream.errors import MissingDependencyError, OutputNotEmptyError, RatingAppError
from socnav_stream.rating.store import AnswerRow, RaterRow, RatingStore
from socnav_stream.ratings.controls import PAPER, ControlDesign
from socnav_stream.spec.ratings import RaterFile

SCHEMA = "socnav-rate/1"
MARKER = "export.json"


def rater_document(rater: RaterRow, store: RatingStore, answers: list[AnswerRow]) -> dict[str, Any]:
    """One rater's §A.9 questionnaire (with the §H.3 recommended explicit tuples)."""
    items = store.assignment(rater.rater).items
    demo = rater.demographics or {}
    return {
        "schema": SCHEMA, "rater": rater.rater,
        "answers": {str(a.position): a.score for a in answers},
        "indices": [it.trajectory for it in items],
        "descriptions": [it.context for it in items],
        "age": str(demo["age"]) if "age" in demo else None,
        "gender": demo.get("gender"), "country": demo.get("country"),
        "finished": rater.finished_at is not None,
        "ratings": [{"position": a.position, "trajectory": a.trajectory, "context": a.context, "score": a.score,
                     "kind": a.kind, "fleet": a.episode[0], "robot": a.episode[1], "episode": a.episode[2],
                     "time_to_answer": a.time_to_answer, "replays": a.replays, "served_at": a.served_at,
                     "answered_at": a.answered_at, "revisions": a.revisions} for a in answers],
    }


def _by_rater(store: RatingStore) -> dict[str, list[AnswerRow]]:
    out: dict[str, list[AnswerRow]] = {}
    for a in store.answers():
        out.setdefault(a.rater, []).append(a)
    return out


def design_of(raters: list[RaterRow]) -> ControlDesign:
    """The one control design the raters used (the paper's if none is recorded); raises if they differ."""
    designs = {json.dumps(r.design, sort_keys=True) for r in raters if r.design}
    if len(designs) > 1:
        raise RatingAppError("raters were given different control designs; export them separately")
    return ControlDesign.from_dict(json.loads(designs.pop())) if designs else PAPER


@dataclass
class ExportReport:
    out: Path
    raters: list[str] = field(default_factory=list)
    answers: int = 0
    trajectories: int = 0
    missing: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"out": str(self.out), "raters": self.raters, "answers": self.answers,
                "trajectories": self.trajectories, "missing": self.missing}


def export(store: RatingStore, out_dir: str | os.PathLike[str], *, finished_only: bool = False) -> ExportReport:
    """Write the export layout (module docstring) for every rater with at least one answer.

    out_dir: empty, new, or an earlier export (replaced); finished_only: only raters who pressed "send"."""
    from socnav_stream.rating.service import load_trajectory

    out = Path(out_dir)
    if out.exists() and any(out.iterdir()) and not (out / MARKER).is_file():
        raise OutputNotEmptyError(f"{out}: not empty and not an earlier `socnav rate export`")
    by_rater = _by_rater(store)
    raters = [r for r in store.raters() if by_rater.get(r.rater) and (r.finished_at is not None or not finished_only)]
    design = design_of(raters)
    ratings_dir, traj_dir = out / "ratings", out / "trajectories" / "archive"
    for d in (ratings_dir, traj_dir):
        d.mkdir(parents=True, exist_ok=True)
        for old in d.glob("*.json"):
            old.unlink()
    report = ExportReport(out)
    used: set[int] = set()
    for r in raters:
        doc = rater_document(r, store, by_rater[r.rater])
        RaterFile.model_validate(doc)  # what the tools will read
        (ratings_dir / f"{r.rater}.json").write_text(json.dumps(doc, indent=1), encoding="utf-8")
        report.raters.append(r.rater)
        report.answers += len(by_rater[r.rater])
        used |= {a.trajectory for a in by_rater[r.rater]}
    tmap = store.trajectory_map()
    groups: dict[str, list[str]] = {}
    cache: dict[tuple[str, str, str], bytes] = {}
    for tid in sorted(used):
        key, _role = tmap[tid]
        name = f"{tid:09d}.json"
        if key not in cache:
            row = store.cat.get(*key)
            try:
                if row is None:
                    raise RatingAppError("not in the catalogue")
                cache[key] = json.dumps(load_trajectory(row)).encode()
            except (OSError, ValueError, RatingAppError) as exc:
                report.missing.append(f"{'/'.join(key)} ({name}): {exc}")
                continue
        (traj_dir / name).write_bytes(cache[key])
        groups.setdefault("/".join(key), []).append(name)
        report.trajectories += 1
    (out / "trajectories" / "trajectory_variants.json").write_text(json.dumps(groups, indent=1), encoding="utf-8")
    (out / "design.json").write_text(json.dumps(design.to_dict(), indent=1), encoding="utf-8")
    (out / "episodes.json").write_text(json.dumps(
        {f"{tid:09d}": {"fleet": k[0], "robot": k[1], "episode": k[2], "role": role}
         for tid, (k, role) in sorted(tmap.items()) if tid in used}, indent=1), encoding="utf-8")
    (out / MARKER).write_text(json.dumps({"schema": SCHEMA, **report.to_dict()}, indent=1), encoding="utf-8")
    return report


def status(store: RatingStore) -> dict[str, Any]:
    """Raters (invited, consented, answers, finished), controls answered/valid, κ_intra and the mean
    inter-rater κ of the controls so far; κ needs scikit-learn (None without it)."""
    from socnav_stream.ratings.quality import Rater, analyse_raters, answer_map

    by_rater = _by_rater(store)
    raters = store.raters()
    design = design_of(raters)
    parsed = []
    for r in raters:
        if by_rater.get(r.rater):
            file = RaterFile.model_validate(rater_document(r, store, by_rater[r.rater]))
            parsed.append(Rater(r.rater, Path(f"{r.rater}.json"), file, answer_map(file)))
    kappa_ok = True
    try:
        report = analyse_raters(parsed, design) if parsed else None
    except MissingDependencyError:
        report, kappa_ok = None, False
    quality = {q.name: q for q in report.raters} if report else {}
    rows = []
    for r in raters:
        answers = {a.position: a.score for a in by_rater.get(r.rater, [])}
        q = quality.get(r.rater)
        rows.append({
            "rater": r.rater, "consent": r.consent_at is not None, "demographics": r.demographics is not None,
            "answers": len(answers), "positions": r.n_positions, "finished": r.finished_at is not None,
            "controls": sum(p in answers for p in design.control_positions),
            "repeats": sum(p in answers for p in design.repeat_positions),
            "valid": bool(q and q.valid),
            "kappa_intra": _num(q.intra) if q and kappa_ok else None,
        })
    inter = None
    if report is not None and len(report.valid) >= 2:
        m = report.matrix
        vals = [m[i, j] for i in range(m.shape[0]) for j in range(m.shape[0]) if i != j and math.isfinite(m[i, j])]
        inter = sum(vals) / len(vals) if vals else None
    return {"raters": rows, "invited": len(raters), "answers": sum(len(v) for v in by_rater.values()),
            "valid": sum(r["valid"] for r in rows), "kappa_inter_mean": inter,
            "controls": len(design.control_positions), "repeat_count": len(design.repeat_positions),
            "kappa_available": kappa_ok}


def _num(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)
