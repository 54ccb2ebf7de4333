"""Rater selection (SN26_SPEC §F.6): consensus of the self-consistent raters, then two κ thresholds.

Every comparison is a strict ">" and NaN never passes. κ is computed in floating point by scikit-learn, so
a κ that is mathematically exactly on a threshold can come out a few ulps above it (e.g. an exact 0.2 is
returned as 0.20000000000000007) and would be kept by a bare ">". `Thresholds.tolerance` (default 1e-9,
far below the ≈1e-3 granularity of κ on 5–15 answers) makes such values count as "equal" and fail, as
§J.1.4 intends; `tolerance=0` is the reference's bare comparison.
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from socnav_stream._paths import safe_component
from socnav_stream.errors import RatingsError
from socnav_stream.ratings.controls import PAPER, ControlDesign
from socnav_stream.ratings.errors import OutputNotEmptyError
from socnav_stream.ratings.quality import QualityReport, analyse_ratings, discretise, kappa


@dataclass(frozen=True)
class Thresholds:
    intra_high: float = 0.4
    intra_low: float = 0.1
    inter: float = 0.2
    tolerance: float = 1e-9

    def passes(self, value: float, threshold: float) -> bool:
        """Strictly above the threshold (beyond float noise); NaN and ±inf never pass."""
        return value is not None and math.isfinite(value) and value > threshold + self.tolerance


@dataclass(frozen=True)
class Decision:
    name: str
    intra: float
    inter: float
    in_consensus: bool
    kept: bool
    reason: str


@dataclass(frozen=True)
class Selection:
    decisions: list[Decision]
    consensus_scores: np.ndarray | None
    consensus_classes: np.ndarray | None
    thresholds: Thresholds

    @property
    def kept(self) -> list[str]:
        return [d.name for d in self.decisions if d.kept]

    def to_dict(self) -> dict[str, Any]:
        def num(v: float) -> float | None:
            return float(v) if math.isfinite(v) else None

        return {
            "thresholds": {"intra_high": self.thresholds.intra_high, "intra_low": self.thresholds.intra_low,
                           "inter": self.thresholds.inter, "tolerance": self.thresholds.tolerance},
            "consensus_classes": None if self.consensus_classes is None else self.consensus_classes.tolist(),
            "raters": [{"name": d.name, "kappa_intra": num(d.intra), "kappa_consensus": num(d.inter),
                        "in_consensus": d.in_consensus, "kept": d.kept, "reason": d.reason}
                       for d in self.decisions],
            "kept": self.kept,
        }


def decide(
    intra: Sequence[float], inter: Sequence[float], thresholds: Thresholds = Thresholds(),
    names: Sequence[str] | None = None,
) -> list[Decision]:
    """Step 2 of §F.6 on given κ values: keep i iff κ_intra(i) > μ_intraL and κ(c_i, c̄) > μ_inter."""
    if len(intra) != len(inter):
        raise ValueError("one consensus κ per κ_intra is needed")
    names = list(names) if names is not None else [str(i) for i in range(len(intra))]
    out = []
    for name, ki, ke in zip(names, intra, inter, strict=True):
        ok_intra = thresholds.passes(ki, thresholds.intra_low)
        ok_inter = thresholds.passes(ke, thresholds.inter)
        reasons = []
        if not ok_intra:
            reasons.append(f"κ_intra {_fmt(ki)} is not > {thresholds.intra_low}")
        if not ok_inter:
            reasons.append(f"κ to consensus {_fmt(ke)} is not > {thresholds.inter}")
        out.append(Decision(name, ki, ke, thresholds.passes(ki, thresholds.intra_high), ok_intra and ok_inter,
                            "; ".join(reasons) or "kept"))
    return out


def _fmt(v: float) -> str:
    return "nan" if v is None or not math.isfinite(v) else f"{v:.6g}"


def select_raters(
    intra: Sequence[float], control_scores: Any, thresholds: Thresholds = Thresholds(),
    names: Sequence[str] | None = None,
) -> Selection:
    """§F.6 in full: H = {κ_intra > μ_intraH}; c̄ = round(10 · mean raw score over H); then `decide`.

    With an empty H the consensus is undefined, every consensus κ is NaN and nobody is kept.
    """
    scores = np.asarray(control_scores, dtype=np.float64)
    if scores.ndim != 2 or scores.shape[0] != len(intra):
        raise ValueError("control_scores must be an (n_raters, n_controls) array")
    if not np.all(np.isfinite(scores)):
        raise ValueError("control scores must be complete; apply the validity filter first")
    high = np.array([thresholds.passes(k, thresholds.intra_high) for k in intra], dtype=bool)
    if not high.any():
        return Selection(decide(intra, [math.nan] * len(intra), thresholds, names), None, None, thresholds)
    mean = scores[high].mean(axis=0)
    consensus = discretise(mean)
    inter = [kappa(discretise(row), consensus) for row in scores]
    return Selection(decide(intra, inter, thresholds, names), mean, consensus, thresholds)


def select_from_report(report: QualityReport, thresholds: Thresholds = Thresholds()) -> Selection:
    """Selection over the raters that passed the validity filter, in file order."""
    valid = report.valid
    k = len(report.design.control_positions)
    scores = np.array([r.control_scores for r in valid], dtype=np.float64).reshape(len(valid), k)
    return select_raters([r.intra for r in valid], scores, thresholds, [r.name for r in valid])


def prepare_output_dir(
    out_dir: str | os.PathLike[str], overwrite: bool, stale: Sequence[str] = ("*.json",)
) -> list[Path]:
    """Create `out_dir`, refusing a non-empty one unless `overwrite`.

    With `overwrite`, files matching the `stale` glob patterns are removed first (and returned): a stale
    rater or labelled file from an earlier run would otherwise silently join the new output. Other files
    and all directories are left alone.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise RatingsError(f"{out}: exists and is not a directory")
    removed: list[Path] = []
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise OutputNotEmptyError(f"{out}: output directory is not empty (use --overwrite)")
        for pattern in stale:
            for p in sorted(out.glob(pattern)):
                if p.is_file() or p.is_symlink():
                    p.unlink()
                    removed.append(p)
    out.mkdir(parents=True, exist_ok=True)
    return removed


def copy_raters(paths: Sequence[Path], out_dir: str | os.PathLike[str], overwrite: bool = False) -> list[Path]:
    """Copy rater files byte for byte. Names go through `safe_component` (server names contain ':')."""
    out = Path(out_dir)
    targets: dict[str, Path] = {}
    for p in paths:
        name = safe_component(p.name, default="rater.json")
        if name in targets:
            raise RatingsError(f"{p.name} and {targets[name].name} both map to the output name {name}")
        targets[name] = p
    sources = {p.resolve().parent for p in paths}
    if out.resolve() in sources:
        raise RatingsError(f"{out}: the output directory must differ from the ratings directory")
    prepare_output_dir(out, overwrite)
    copied = []
    for name, src in targets.items():
        shutil.copyfile(src, out / name)
        copied.append(out / name)
    return copied


@dataclass(frozen=True)
class SelectResult:
    report: QualityReport
    selection: Selection
    copied: list[Path]


def select_ratings_dir(
    ratings_dir: str | os.PathLike[str], out_dir: str | os.PathLike[str], *, overwrite: bool = False,
    thresholds: Thresholds = Thresholds(), design: ControlDesign = PAPER,
) -> SelectResult:
    """Parse, filter, select and copy the kept raters' files unchanged to `out_dir`."""
    if Path(out_dir).resolve() == Path(ratings_dir).resolve():
        raise RatingsError(f"{out_dir}: the output directory must differ from the ratings directory")
    report = analyse_ratings(ratings_dir, design)
    selection = select_from_report(report, thresholds)
    by_name = {r.name: r.path for r in report.valid}
    copied = copy_raters([by_name[n] for n in selection.kept], out_dir, overwrite)
    return SelectResult(report, selection, copied)
