"""Rater quality analysis (SN26_SPEC §F.2–§F.5), with the §I.23 bugs fixed.

Pure functions on explicit inputs: nothing accumulates across calls (the reference kept the intra scores
in a module-level list), unsorted answer keys are sorted numerically instead of aborting, and unparsable
files are skipped with their reason instead of being printed and forgotten. scikit-learn and matplotlib
are imported inside the functions that need them, so importing this module (e.g. from the CLI) is cheap
and works on the runtime install.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from socnav_stream.errors import RatingsError
from socnav_stream.ratings.controls import PAPER, ControlDesign
from socnav_stream.ratings.errors import MissingDependencyError
from socnav_stream.spec.ratings import AnswerObject, RaterFile, read_rater_file

N_CLASSES = 11
PLOT_NAME = "consistency_matrix.png"


# ---------------------------------------------------------------- parsing (§F.2)

@dataclass(frozen=True)
class Rater:
    """One parsed questionnaire. `name` is the file stem (the participant id of §A.9)."""

    name: str
    path: Path
    file: RaterFile
    answers: dict[int, float]


@dataclass(frozen=True)
class SkippedFile:
    path: Path
    reason: str


@dataclass(frozen=True)
class LoadedRatings:
    raters: list[Rater]
    skipped: list[SkippedFile]


def answer_map(rater: RaterFile) -> dict[int, float]:
    """Position -> score for every numeric key, sorted numerically; object answers map via `overall`.

    Keys that are not integers are ignored (as upstream). Two keys naming the same position ("7" and
    "07") are ambiguous and raise, because silently picking one would change the rater's answers.
    """
    out: dict[int, float] = {}
    for key, value in rater.answers.items():
        k = key.strip()
        if not k.isdigit():
            continue
        q = int(k)
        if q in out:
            raise RatingsError(f"answer keys {key!r} and another key both name position {q}")
        out[q] = float(value.overall) if isinstance(value, AnswerObject) else float(value)
    return dict(sorted(out.items()))


def rater_files(ratings_dir: str | os.PathLike[str]) -> list[Path]:
    """Every `*.json` regular file in the directory, in sorted file-name order (§F.2)."""
    d = Path(ratings_dir)
    if not d.is_dir():
        raise RatingsError(f"{d}: not a directory")
    return sorted((p for p in d.glob("*.json") if p.is_file()), key=lambda p: p.name)


def load_ratings(ratings_dir: str | os.PathLike[str]) -> LoadedRatings:
    """Parse every rater file; an unparsable one is skipped and reported with its reason, never fatal."""
    raters: list[Rater] = []
    skipped: list[SkippedFile] = []
    for path in rater_files(ratings_dir):
        try:
            file = read_rater_file(path)
            raters.append(Rater(path.stem, path, file, answer_map(file)))
        except RatingsError as exc:
            reason = str(exc)
            prefix = f"{path}: "
            skipped.append(SkippedFile(path, reason[len(prefix):] if reason.startswith(prefix) else reason))
    return LoadedRatings(raters, skipped)


# ---------------------------------------------------------------- validity (§F.3)

def validity_problem(answers: dict[int, float], design: ControlDesign = PAPER) -> str | None:
    """Why a rater fails the validity filter (not every control and repeat answered), or None if valid."""
    problems = []
    missing_c = [q for q in design.control_positions if q not in answers]
    if missing_c:
        n = len(design.control_positions)
        problems.append(f"answered {n - len(missing_c)} of {n} control positions (missing {_list(missing_c)})")
    missing_r = [q for q in design.repeat_positions if q not in answers]
    if missing_r:
        n = len(design.repeat_positions)
        problems.append(f"answered {n - len(missing_r)} of {n} repeat positions (missing {_list(missing_r)})")
    return "; ".join(problems) or None


def _list(values: Sequence[int], limit: int = 6) -> str:
    shown = ", ".join(str(v) for v in values[:limit])
    return shown + (", ..." if len(values) > limit else "")


def design_mismatches(rater: RaterFile, design: ControlDesign = PAPER) -> list[int]:
    """Fixed positions whose stored trajectory/context differ from the design: usually a wrong design file."""
    out = []
    for q in sorted(design.fixed_positions):
        ctrl = design.control_at(q)
        if ctrl is None or q >= len(rater.indices) or q >= len(rater.descriptions):
            continue
        if rater.indices[q] != ctrl.trajectory or rater.descriptions[q].rstrip() != ctrl.context.rstrip():
            out.append(q)
    return out


# ---------------------------------------------------------------- κ (§F.4)

def discretise(scores: Any) -> np.ndarray:
    """Scores in [0, 1] -> classes 0..10 via round(10·s) with numpy's half-to-even rounding on float64 (parity)."""
    s = np.asarray(scores, dtype=np.float64)
    if not np.all(np.isfinite(s)):
        raise ValueError("cannot discretise non-finite scores")
    return np.clip(np.round(10.0 * s), 0, N_CLASSES - 1).astype(np.int64)


def kappa(a: Any, b: Any) -> float:
    """Quadratic-weighted Cohen's κ over the 11 classes; NaN when undefined (e.g. both constant and equal)."""
    try:
        from sklearn.metrics import cohen_kappa_score
    except ImportError:  # pragma: no cover - depends on the install
        raise MissingDependencyError("κ needs scikit-learn: pip install 'socnav-stream[train]'") from None
    x = np.asarray(a, dtype=np.int64)
    y = np.asarray(b, dtype=np.int64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"κ needs two equally long vectors, got shapes {x.shape} and {y.shape}")
    if x.size == 0:
        return math.nan
    labels = list(range(N_CLASSES))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # sklearn/numpy warn on the undefined case; NaN says it already
        try:
            value = cohen_kappa_score(x, y, weights="quadratic", labels=labels, replace_undefined_by=np.nan)
        except TypeError:  # scikit-learn < 1.6 has no replace_undefined_by
            value = cohen_kappa_score(x, y, weights="quadratic", labels=labels)
    value = float(value)
    return value if math.isfinite(value) else math.nan


# ---------------------------------------------------------------- consistency (§F.5)

def intra_kappa(answers: dict[int, float], design: ControlDesign = PAPER) -> float:
    """κ between each repeat and the control it repeats; 0 when fewer than 2 such pairs are answered (REF)."""
    pairs = [(answers[r], answers[o]) for r, o in design.repeats if r in answers and o in answers]
    if len(pairs) < 2:
        return 0.0
    rep, orig = zip(*pairs, strict=True)
    return kappa(discretise(rep), discretise(orig))


def control_vector(answers: dict[int, float], design: ControlDesign = PAPER) -> np.ndarray:
    """Raw control scores in design order; NaN where unanswered."""
    return np.array([answers.get(q, math.nan) for q in design.control_positions], dtype=np.float64)


def inter_matrix(control_scores: Any, intra: Sequence[float]) -> np.ndarray:
    """M[i, j] = κ of the discretised control vectors of raters i and j; the diagonal holds κ_intra."""
    scores = np.asarray(control_scores, dtype=np.float64)
    n = scores.shape[0]
    if len(intra) != n:
        raise ValueError("one κ_intra per rater is needed")
    classes = [discretise(row) for row in scores]
    m = np.empty((n, n), dtype=np.float64)
    for i in range(n):
        m[i, i] = intra[i]
        for j in range(i + 1, n):
            m[i, j] = m[j, i] = kappa(classes[i], classes[j])
    return m


@dataclass(frozen=True)
class RaterQuality:
    name: str
    path: Path
    n_answers: int
    problem: str | None
    intra: float
    control_scores: tuple[float, ...]
    mismatched_positions: tuple[int, ...] = ()

    @property
    def valid(self) -> bool:
        return self.problem is None


@dataclass
class QualityReport:
    """Everything §F.2–§F.5 computes. The matrix and the P-labels cover the valid raters, in file order."""

    design: ControlDesign
    raters: list[RaterQuality]
    skipped: list[SkippedFile] = field(default_factory=list)
    matrix: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))

    @property
    def valid(self) -> list[RaterQuality]:
        return [r for r in self.raters if r.valid]

    @property
    def labels(self) -> list[str]:
        return [f"P{i}" for i in range(len(self.valid))]

    @property
    def negative_intra(self) -> list[tuple[str, RaterQuality]]:
        return [(lab, r) for lab, r in zip(self.labels, self.valid, strict=True) if r.intra < 0]

    def to_dict(self) -> dict[str, Any]:
        labels = dict(zip((r.name for r in self.valid), self.labels, strict=True))
        return {
            "files": len(self.raters) + len(self.skipped),
            "skipped": [{"file": s.path.name, "reason": s.reason} for s in self.skipped],
            "raters": [
                {
                    "file": r.path.name,
                    "participant": labels.get(r.name),
                    "valid": r.valid,
                    "problem": r.problem,
                    "answers": r.n_answers,
                    "kappa_intra": _num(r.intra),
                    "design_mismatches": list(r.mismatched_positions),
                }
                for r in self.raters
            ],
            "labels": self.labels,
            "matrix": [[_num(v) for v in row] for row in self.matrix.tolist()],
        }

    def format_text(self) -> str:
        lines = [
            f"{len(self.raters) + len(self.skipped)} file(s): {len(self.skipped)} unparsable, "
            f"{len(self.raters) - len(self.valid)} invalid, {len(self.valid)} valid "
            f"(all {len(self.design.control_positions)} controls and {len(self.design.repeat_positions)} repeats)"
        ]
        lines += [f"skipped {s.path.name}: {s.reason}" for s in self.skipped]
        lines += [f"invalid {r.path.name}: {r.problem}" for r in self.raters if not r.valid]
        lines += [f"warning {r.path.name}: positions {_list(list(r.mismatched_positions))} differ from the control "
                  "design (wrong --design?)" for r in self.raters if r.mismatched_positions]
        for lab, r in zip(self.labels, self.valid, strict=True):
            lines.append(f"{lab:>4} {r.path.name}  κ_intra={_fmt(r.intra)}")
        for lab, r in self.negative_intra:
            lines.append(f"κ_intra < 0: {lab} {r.path.name} ({_fmt(r.intra)})")
        return "\n".join(lines)


def _num(v: float) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def _fmt(v: float) -> str:
    return "nan" if not math.isfinite(v) else f"{v:.3f}"


def analyse_raters(
    raters: Sequence[Rater], design: ControlDesign = PAPER, skipped: Sequence[SkippedFile] = ()
) -> QualityReport:
    """Validity filter, κ_intra and the inter-rater matrix for already parsed raters."""
    qualities = [
        RaterQuality(
            name=r.name,
            path=r.path,
            n_answers=len(r.answers),
            problem=validity_problem(r.answers, design),
            intra=intra_kappa(r.answers, design),
            control_scores=tuple(control_vector(r.answers, design).tolist()),
            mismatched_positions=tuple(design_mismatches(r.file, design)),
        )
        for r in raters
    ]
    valid = [q for q in qualities if q.valid]
    k = len(design.control_positions)
    scores = np.array([q.control_scores for q in valid], dtype=np.float64).reshape(len(valid), k)
    matrix = inter_matrix(scores, [q.intra for q in valid])
    return QualityReport(design, qualities, list(skipped), matrix)


def analyse_ratings(ratings_dir: str | os.PathLike[str], design: ControlDesign = PAPER) -> QualityReport:
    """§F.2–§F.5 on a ratings directory."""
    loaded = load_ratings(ratings_dir)
    return analyse_raters(loaded.raters, design, loaded.skipped)


# ---------------------------------------------------------------- consistency map

def plot_consistency(
    matrix: Any, path: str | os.PathLike[str], labels: Sequence[str] | None = None
) -> Path:
    """The §F.5 heatmap: range −1…1, diverging colours, every cell annotated, the diagonal (κ_intra) bold.

    Uses the Agg canvas directly (no pyplot), so it never touches the process-wide backend or a display.
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:  # pragma: no cover - depends on the install
        raise MissingDependencyError("the consistency map needs matplotlib: pip install 'socnav-stream[train]'") \
            from None
    m = np.asarray(matrix, dtype=np.float64)
    n = m.shape[0] if m.ndim == 2 else 0
    if n == 0 or m.shape != (n, n):
        raise RatingsError("the consistency map needs a non-empty square matrix (no valid raters?)")
    labels = list(labels) if labels is not None else [f"P{i}" for i in range(n)]
    side = max(4.0, 0.45 * n + 2.0)
    fig = Figure(figsize=(side + 1.0, side))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    image = ax.imshow(np.ma.masked_invalid(m), cmap="RdBu", vmin=-1.0, vmax=1.0)
    fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04, label="quadratic-weighted κ")
    ax.set_xticks(range(n), labels=labels, rotation=90)
    ax.set_yticks(range(n), labels=labels)
    size = 8 if n <= 20 else max(4, int(160 / n))
    for i in range(n):
        for j in range(n):
            v = m[i, j]
            text = "nan" if not math.isfinite(v) else f"{v:.2f}"
            colour = "white" if math.isfinite(v) and abs(v) > 0.6 else "black"
            ax.text(j, i, text, ha="center", va="center", fontsize=size, color=colour,
                    fontweight="bold" if i == j else "normal")
    ax.set_title("Rater consistency (diagonal: intra-rater κ)")
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=100, bbox_inches="tight")
    return out
