"""A synthetic SocNav dataset: simulated episodes, wall variants, and survey files from scripted raters.

The layout is the real one (SN26_SPEC §A.10–§A.11, §F): `trajectories/<source>/NNNNNNNNN.json` with
`trajectory_variants.json`, and `ratings/*.json` in the survey format with the 15 control questions at
their fixed positions and 5 repeats. So the rater-QC, labelling, splitting, training and evaluation
tools run on it unchanged. The labels come from `socnav_stream.synth.rater`: synthetic, not human.
"""

from __future__ import annotations

import json
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from socnav_stream.context.table import ContextTable, demo_table
from socnav_stream.errors import SocnavError
from socnav_stream.features.analytic import analytic_metrics
from socnav_stream.spec.reading import read_trajectory
from socnav_stream.synth.rater import RATER_VERSION, RaterProfile, rater_panel

SOURCE_DIR = "sim"
LABEL = "synthetic ratings from a scripted rater (socnav-stream scripted-rater-v1), not human ratings"


@dataclass
class SynthSummary:
    out: Path
    episodes: int
    files: int
    raters: int
    ratings: int
    controllers: dict[str, int] = field(default_factory=dict)
    labelled: int = 0
    selected_raters: int = 0

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["out"] = str(self.out)
        return d


def _simulate(job: tuple[int, int, list[str]]) -> tuple[int, dict[str, Any]]:
    from socnav_stream.sim.scenario import Scenario, run_episode

    traj_id, seed, contexts = job
    scenario = Scenario.from_seed(seed, contexts=contexts)
    return traj_id, run_episode(scenario)


def _ids(n: int, reserved: list[int]) -> list[int]:
    """n trajectory ids: the control ids first (so the paper's control design applies), then 1, 2, ..."""
    out = list(reserved[:n])
    k = 1
    taken = set(out)
    while len(out) < n:
        if k not in taken:
            out.append(k)
        k += 1
    return out


def _survey(profile: RaterProfile, pool: list[int], metrics: dict[int, dict[str, float]], table: ContextTable,
            contexts: list[str], answers: int, rng: np.random.Generator, design: Any,
            object_answers: bool) -> dict[str, Any]:
    indices = [int(rng.choice(pool)) for _ in range(answers)]
    descriptions = [str(rng.choice(contexts)) for _ in range(answers)]
    for c in design.controls:
        if c.position < answers:
            indices[c.position], descriptions[c.position] = c.trajectory, c.context
    for pos, src in design.repeats:
        if pos < answers:
            indices[pos], descriptions[pos] = indices[src], descriptions[src]
    scores: dict[str, Any] = {}
    for q in range(answers):
        s = round(profile.rate(metrics[indices[q]], table.lookup(descriptions[q]), rng), 4)
        if object_answers:
            parts = {k: round(float(np.clip(s + rng.normal(0, 0.05), 0, 1)), 4)
                     for k in ("safety", "predictability", "naturalness", "social_appropriateness")}
            scores[str(q)] = {**parts, "overall": s}
        else:
            scores[str(q)] = s
    return {"answers": scores, "indices": indices, "descriptions": descriptions,
            "age": str(int(rng.integers(18, 80))), "gender": str(rng.choice(["female", "male", "non-binary",
                                                                               "not-say"])),
            "country": str(rng.choice(["GB", "ES", "DE", "US", "IN", "BR"]))}


def build_dataset(out: str | os.PathLike[str], episodes: int, *, raters: int = 16, answers: int = 100,
                  seed: int = 0, table: ContextTable | None = None, variants: bool = True, label: bool = True,
                  workers: int = 2, overwrite: bool = False, progress: bool = False) -> SynthSummary:
    from socnav_stream.ratings.controls import PAPER

    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise SocnavError(f"{out}: not empty (pass --overwrite to reuse it)")
    if episodes < len(PAPER.controls) + 5:
        raise SocnavError(f"need at least {len(PAPER.controls) + 5} episodes (15 are the control trajectories)")
    if answers < 84:
        raise SocnavError("each rater must answer at least 84 questions to reach every control position")
    table = table or demo_table()
    contexts = sorted(table.rows)
    missing = [c.context for c in PAPER.controls if c.context not in table]
    if missing:
        raise SocnavError(f"the context table lacks control context(s): {missing[:3]}")
    rng = np.random.default_rng(seed)
    traj_dir = out / "trajectories" / SOURCE_DIR
    traj_dir.mkdir(parents=True, exist_ok=True)
    ids = _ids(episodes, [c.trajectory for c in PAPER.controls])
    jobs = [(tid, seed * 1_000_003 + tid, contexts) for tid in ids]
    from socnav_stream._progress import Progress

    bar = Progress("synth-dataset: simulating", total=len(jobs), unit="episodes", enabled=progress)
    results = []
    if workers > 1:
        with ProcessPoolExecutor(workers) as pool:
            for r in pool.map(_simulate, jobs, chunksize=2):
                results.append(r)
                bar.advance()
    else:
        for j in jobs:
            results.append(_simulate(j))
            bar.advance()
    bar.close()
    metrics: dict[int, dict[str, float]] = {}
    groups: dict[str, list[str]] = {}
    controllers: dict[str, int] = {}
    next_variant = max(ids) + 1
    for tid, traj in results:
        try:
            name = str(json.loads(traj.get("metadata") or "{}").get("controller"))
        except (ValueError, AttributeError):
            name = "unknown"
        controllers[name] = controllers.get(name, 0) + 1
        traj.pop("context_description", None)  # contexts come with the ratings, as in the survey
        members = [(tid, traj)]
        if variants and traj["walls"]:
            no_walls = {**traj, "walls": []}
            keep = [w for w in traj["walls"] if rng.random() < 0.5] or traj["walls"][:1]
            members += [(next_variant, no_walls), (next_variant + 1, {**traj, "walls": keep})]
            next_variant += 2
        names = []
        for vid, data in members:
            name = f"{vid:09d}.json"
            (traj_dir / name).write_text(json.dumps(data), encoding="utf-8")
            metrics[vid] = analytic_metrics(read_trajectory(data))
            names.append(name)
        groups[f"g{tid:06d}"] = names
    (out / "trajectories" / "trajectory_variants.json").write_text(json.dumps(groups, indent=1), encoding="utf-8")
    ratings_dir = out / "ratings"
    ratings_dir.mkdir(exist_ok=True)
    pool_ids = sorted(metrics)
    panel = rater_panel(raters, rng)
    for i, profile in enumerate(panel):
        survey = _survey(profile, pool_ids, metrics, table, contexts, answers, rng, PAPER, object_answers=i % 2 == 1)
        (ratings_dir / f"2026-12-01_{10 + i // 60:02d}_{i % 60:02d}_00.json").write_text(json.dumps(survey),
                                                                                        encoding="utf-8")
    summary = SynthSummary(out, episodes, len(metrics), raters, raters * answers, controllers)
    card = {"generator": "socnav-stream synth-dataset", "seed": seed, "episodes": episodes, "variants": variants,
            "raters": [asdict(p) for p in panel], "answers_per_rater": answers, "rater": RATER_VERSION,
            "labels": LABEL, "context_table": table.source}
    if label:
        if progress:
            print("socnav: synth-dataset: rater QC, selection, labelling and split", file=sys.stderr, flush=True)
        from socnav_stream.ratings.label import label_dataset
        from socnav_stream.ratings.select import select_ratings_dir
        from socnav_stream.ratings.split import split_dataset

        selected = out / "ratings_selected"
        sel = select_ratings_dir(ratings_dir, selected, overwrite=True)
        summary.selected_raters = len(sel.selection.kept)
        report = label_dataset(out / "trajectories", selected, out / "trajectories_labeled", overwrite=True)
        summary.labelled = len(report.files)
        split_dataset(out / "trajectories_labeled", seed=seed, root=out)
    card["summary"] = summary.as_dict()
    (out / "synth.json").write_text(json.dumps(card, indent=2), encoding="utf-8")
    return summary
