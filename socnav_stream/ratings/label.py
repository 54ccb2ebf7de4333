"""Labelling (SN26_SPEC §F.7) with the §I.22 fixes.

Each rating becomes a copy of its trajectory with `context_description` and `label` added. Compared with
the reference:

* the rater's actual answered keys are used (sorted numerically), not 0…len(answers)−1;
* file names are deterministic, `{id:09d}_{rater}_{position:03d}.json` (rater = sanitised file stem),
  so re-running gives the same dataset and every file traces back to one answer;
* controls are recognised by *position* (the design's control and repeat positions). A control
  trajectory drawn at a random position with a random context is an ordinary sample;
* `merge_repeats=True` optionally replaces all ratings of one (trajectory, context) by their mean, one file
  `{id:09d}_mean_{sha256(context)[:12]}.json` each (controls and samples are merged separately);
* a rated id without a trajectory file is reported, not fatal.

A `labelling.json` manifest in the labelled root records where every file came from.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from socnav_stream._paths import safe_component
from socnav_stream.errors import RatingsError
from socnav_stream.ratings.controls import PAPER, ControlDesign
from socnav_stream.ratings.errors import DatasetError
from socnav_stream.ratings.quality import SkippedFile, load_ratings
from socnav_stream.ratings.select import prepare_output_dir

VARIANTS_NAME = "trajectory_variants.json"
MANIFEST_NAME = "labelling.json"


@dataclass(frozen=True)
class Rating:
    rater: str
    position: int
    trajectory: int
    context: str
    score: float
    control: bool


@dataclass(frozen=True)
class LabelledFile:
    """One written file. `ratings` lists (rater, position) of every answer it stands for."""

    path: str
    trajectory: int
    context: str
    label: float
    control: bool
    ratings: list[tuple[str, int]]


@dataclass
class LabelReport:
    out_dir: Path
    control_dir: Path
    files: list[LabelledFile] = field(default_factory=list)
    missing: dict[int, list[tuple[str, int]]] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    skipped: list[SkippedFile] = field(default_factory=list)
    variants_copied: bool = False
    n_ratings: int = 0

    @property
    def n_control(self) -> int:
        return sum(f.control for f in self.files)

    @property
    def n_samples(self) -> int:
        return len(self.files) - self.n_control

    def to_dict(self) -> dict[str, Any]:
        return {
            "ratings": self.n_ratings,
            "files": len(self.files),
            "samples": self.n_samples,
            "controls": self.n_control,
            "missing_trajectories": {f"{k:09d}": [list(r) for r in v] for k, v in sorted(self.missing.items())},
            "problems": self.problems,
            "skipped_rater_files": [{"file": s.path.name, "reason": s.reason} for s in self.skipped],
            "variants_copied": self.variants_copied,
        }


def index_trajectories(root: str | os.PathLike[str]) -> tuple[dict[int, Path], list[str]]:
    """Map id -> `<root>/<subdir>/{id:09d}.json` over the source sub-directories (sorted; first one wins)."""
    base = Path(root)
    if not base.is_dir():
        raise DatasetError(f"{base}: trajectories directory not found")
    found: dict[int, Path] = {}
    problems = []
    for sub in sorted(p for p in base.iterdir() if p.is_dir() and not p.name.startswith(".")):
        for f in sorted(sub.glob("*.json")):
            stem = f.stem
            if not stem.isdigit() or f"{int(stem):09d}" != stem:
                continue
            tid = int(stem)
            if tid in found:
                problems.append(f"{f.name} is in both {found[tid].parent.name}/ and {sub.name}/; "
                                f"using {found[tid].parent.name}/")
                continue
            found[tid] = f
    return found, problems


def default_control_dir(out_dir: str | os.PathLike[str]) -> Path:
    """`X_labeled` -> sibling `X_control_labeled` (the §A.11 layout); any other name `N` -> `N_control_labeled`."""
    out = Path(out_dir)
    stem = out.name[: -len("_labeled")] if out.name.endswith("_labeled") else out.name
    return out.parent / f"{stem}_control_labeled"


def collect_ratings(
    ratings_dir: str | os.PathLike[str], design: ControlDesign = PAPER
) -> tuple[list[Rating], list[SkippedFile], list[str]]:
    """Every answered position of every parsable rater file, in file then position order."""
    loaded = load_ratings(ratings_dir)
    ratings: list[Rating] = []
    problems: list[str] = []
    stems: dict[str, str] = {}
    fixed = design.fixed_positions
    for rater in loaded.raters:
        stem = safe_component(rater.name, default="rater")
        if stem in stems:
            raise RatingsError(f"rater files {stems[stem]!r} and {rater.path.name!r} both sanitise to {stem!r}; "
                               "rename one")
        stems[stem] = rater.path.name
        short = 0
        for q, score in rater.answers.items():
            if q >= len(rater.file.indices) or q >= len(rater.file.descriptions):
                short += 1
                continue
            ratings.append(Rating(stem, q, rater.file.indices[q], rater.file.descriptions[q], score, q in fixed))
        if short:
            problems.append(f"{rater.path.name}: {short} answer(s) at positions without a trajectory id or context")
    return ratings, loaded.skipped, problems


def _merge(ratings: list[Rating]) -> list[tuple[str, Rating, list[Rating]]]:
    groups: dict[tuple[bool, int, str], list[Rating]] = defaultdict(list)
    for r in ratings:
        groups[(r.control, r.trajectory, r.context.rstrip())].append(r)
    out = []
    for (_, tid, ctx), members in groups.items():
        digest = hashlib.sha256(ctx.encode("utf-8")).hexdigest()[:12]
        first = members[0]
        mean = float(np.mean([m.score for m in members]))
        out.append((f"{tid:09d}_mean_{digest}.json",
                    Rating("mean", first.position, tid, first.context, mean, first.control), members))
    return out


def label_dataset(
    trajectories: str | os.PathLike[str],
    ratings: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    *,
    control_dir: str | os.PathLike[str] | None = None,
    merge_repeats: bool = False,
    design: ControlDesign = PAPER,
    overwrite: bool = False,
) -> LabelReport:
    """Write the labelled dataset (§A.11 layout) and return what was written, missing and skipped."""
    root = Path(trajectories)
    out = Path(out_dir)
    ctrl = Path(control_dir) if control_dir is not None else default_control_dir(out)
    for d in (out, ctrl):
        if d.resolve() in (root.resolve(), Path(ratings).resolve()):
            raise DatasetError(f"{d}: output must differ from the trajectories and ratings directories")
    if out.resolve() == ctrl.resolve():
        raise DatasetError(f"{out}: the control directory must differ from the labelled directory")
    index, problems = index_trajectories(root)
    rated, skipped, rating_problems = collect_ratings(ratings, design)
    prepare_output_dir(out, overwrite, stale=("*.json", "*/*.json"))
    prepare_output_dir(ctrl, overwrite)
    report = LabelReport(out, ctrl, problems=problems + rating_problems, skipped=skipped, n_ratings=len(rated))

    if merge_repeats:
        planned = _merge(rated)
    else:
        planned = [(f"{r.trajectory:09d}_{r.rater}_{r.position:03d}.json", r, [r]) for r in rated]

    by_id: dict[int, list[tuple[str, Rating, list[Rating]]]] = defaultdict(list)
    for item in planned:
        tid = item[1].trajectory
        if tid in index:
            by_id[tid].append(item)
        else:
            report.missing.setdefault(tid, []).extend((m.rater, m.position) for m in item[2])

    for tid in sorted(by_id):
        src = index[tid]
        try:
            data = json.loads(src.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            report.problems.append(f"{src.parent.name}/{src.name}: unreadable trajectory, "
                                   f"{len(by_id[tid])} rating(s) dropped: {exc}")
            continue
        if not isinstance(data, dict):
            report.problems.append(f"{src.parent.name}/{src.name}: not a JSON object, rating(s) dropped")
            continue
        for name, r, members in by_id[tid]:
            target_dir = ctrl if r.control else out / src.parent.name
            target_dir.mkdir(parents=True, exist_ok=True)
            labelled = dict(data)
            labelled["context_description"] = r.context
            labelled["label"] = float(r.score)
            (target_dir / name).write_text(json.dumps(labelled), encoding="utf-8")
            rel = name if r.control else f"{src.parent.name}/{name}"
            report.files.append(LabelledFile(rel, tid, r.context, float(r.score), r.control,
                                             [(m.rater, m.position) for m in members]))

    variants = root / VARIANTS_NAME
    if variants.is_file():
        shutil.copyfile(variants, out / VARIANTS_NAME)
        report.variants_copied = True
    else:
        report.problems.append(f"{root}: no {VARIANTS_NAME}; splitting the labelled data needs it")
    manifest = {"merge_repeats": merge_repeats, "control_dir": ctrl.name, **report.to_dict(),
                "labelled": [asdict(f) for f in report.files]}
    (out / MANIFEST_NAME).write_text(json.dumps(manifest, indent=1), encoding="utf-8")
    return report
