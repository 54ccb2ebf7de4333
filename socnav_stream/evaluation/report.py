"""`socnav evaluate`: SN26 and the analytic metrics against labels (SN26_SPEC §G.1–§G.5).

Writes `report.md`, `report.json` and PNG plots. Statistics come from scipy (Pearson and Spearman with
p-values); CCC is Lin's concordance with population moments (§G.4). The control comparison scores
every control group (the reference kept only its last batch, §I 27).
"""

from __future__ import annotations

import json
import math
import os
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from socnav_stream.context.table import ContextTable
from socnav_stream.errors import SocnavError
from socnav_stream.features.analytic import METRICS
from socnav_stream.sn26.scorer import Scorer
from socnav_stream.spec.reading import read_trajectory

# the paper's table rows (§G.3) and the metric that stands for each
PAPER_ROWS: tuple[tuple[str, str], ...] = (
    ("success", "success"),
    ("min. distance to humans", "min_dist_human"),
    ("min. distance to objects", "min_dist_object"),
    ("collisions with humans", "human_collision"),
    ("collisions with objects", "object_collision"),
    ("social space intrusions ratio A", "intrusion_ratio_A"),
    ("social space intrusions ratio B", "intrusion_ratio_B"),
    ("social space intrusions ratio C", "intrusion_ratio_C"),
    ("max. num. of near humans A", "max_near_humans_A"),
    ("max. num. of near humans B", "max_near_humans_B"),
    ("max. num. of near humans C", "max_near_humans_C"),
    ("min. time to collision", "min_ttc"),
    ("max. fear", "max_fear"),
    ("maximum panic", "max_panic"),
    ("path efficiency ratio", "path_efficiency"),
    ("cumulative heading changes", "cumulative_heading_change"),
)
RULES = {m.name: m.rule for m in METRICS}


def _files(data: Path, root: Path | None) -> list[Path]:
    if data.is_file():
        base = root or data.parent.parent
        out = []
        for line in data.read_text(encoding="utf-8").splitlines():
            line = line.strip()
            if line and not line.startswith("#"):
                p = Path(line)
                out.append(p if p.is_absolute() else base / p)
        return out
    if data.is_dir():
        return sorted(p for p in data.rglob("*.json") if p.name not in ("trajectory_variants.json", "labelling.json"))
    raise SocnavError(f"{data}: no such split file or directory")


def ccc(pred: np.ndarray, label: np.ndarray) -> float:
    """Lin's concordance correlation coefficient, population moments."""
    mp, ml = pred.mean(), label.mean()
    vp, vl = pred.var(), label.var()
    cov = np.mean((pred - mp) * (label - ml))
    den = vp + vl + (mp - ml) ** 2
    return float(2 * cov / den) if den > 0 else float("nan")


def correlations(x: np.ndarray, y: np.ndarray) -> dict[str, float]:
    from scipy import stats

    if len(x) < 3 or np.all(x == x[0]) or np.all(y == y[0]):
        return {"pearson": math.nan, "pearson_p": math.nan, "spearman": math.nan, "spearman_p": math.nan}
    pr = stats.pearsonr(x, y)
    sr = stats.spearmanr(x, y)
    return {"pearson": float(pr.statistic), "pearson_p": float(pr.pvalue),
            "spearman": float(sr.statistic), "spearman_p": float(sr.pvalue)}


@dataclass
class Evaluation:
    n: int
    failed: list[tuple[str, str]]
    sn26: dict[str, float]
    metrics: dict[str, dict[str, float]]
    controls: dict[str, Any] | None
    model: dict[str, Any]
    plots: list[str] = field(default_factory=list)


def _scored(scorer: Scorer, files: list[Path]) -> tuple[list[Any], list[float], list[tuple[str, str]], list[Path]]:
    items, labels, failed, kept = [], [], [], []
    for f in files:
        try:
            traj = read_trajectory(f)
        except SocnavError as exc:
            failed.append((str(f), str(exc)))
            continue
        if traj.label is None:
            failed.append((str(f), "no label"))
            continue
        items.append((traj, None))
        labels.append(float(traj.label))
        kept.append(f)
    results = scorer.score_many(items, names=[str(f) for f in kept])
    good, good_labels, good_files = [], [], []
    for r, y, f in zip(results, labels, kept, strict=True):
        if r.error:
            failed.append((str(f), r.error))
        else:
            good.append(r)
            good_labels.append(y)
            good_files.append(f)
    return good, good_labels, failed, good_files


def _controls(scorer: Scorer, control_dir: Path) -> dict[str, Any] | None:
    groups: dict[str, list[Path]] = defaultdict(list)
    for p in sorted(control_dir.rglob("*.json")):
        groups[p.name.split("_")[0]].append(p)
    if not groups:
        return None
    rows = []
    for gid, files in sorted(groups.items()):
        labels = [float(read_trajectory(f).label or 0.0) for f in files]
        r = scorer.score(read_trajectory(files[0]), name=str(files[0]))
        rows.append({"trajectory": gid, "n": len(files), "mean": float(np.mean(labels)),
                     "median": float(np.median(labels)), "std": float(np.std(labels)), "predicted": r.value})
    pred = np.array([r["predicted"] for r in rows])
    mean = np.array([r["mean"] for r in rows])
    return {"groups": rows, "mse": float(np.mean((pred - mean) ** 2)), "mae": float(np.mean(np.abs(pred - mean)))}


def evaluate(data: str | os.PathLike[str], out: str | os.PathLike[str], *, model: str | None = None,
             table: ContextTable | None = None, control_dir: str | None = None, root: str | None = None,
             threads: int = 1, qualitative: str | None = None) -> Evaluation:
    scorer = Scorer(model, threads=threads, context_table=table)
    files = _files(Path(data), Path(root) if root else None)
    if not files:
        raise SocnavError(f"{data}: no labelled files")
    results, labels, failed, _ = _scored(scorer, files)
    if not results:
        raise SocnavError(f"{data}: none of the {len(files)} files could be scored; first problem: {failed[0][1]}")
    y = np.asarray(labels)
    p = np.asarray([r.value for r in results])
    sn26 = {"mse": float(np.mean((p - y) ** 2)), "mae": float(np.mean(np.abs(p - y))), "ccc": ccc(p, y),
            **correlations(p, y)}
    metrics = {}
    for _, name in PAPER_ROWS:
        x = np.asarray([r.metrics[name] for r in results], dtype=float)
        metrics[name] = correlations(x, y)
    controls = _controls(scorer, Path(control_dir)) if control_dir else None
    info = scorer.info
    ev = Evaluation(len(results), failed, sn26, metrics, controls,
                    {"model_id": info.model_id, "flavour": info.flavour, "training_data": info.training_data,
                     "feature_mode": info.feature_mode, "human_aligned": info.human_aligned})
    outp = Path(out)
    outp.mkdir(parents=True, exist_ok=True)
    ev.plots = _plots(outp, p, y, controls)
    if qualitative:
        from socnav_stream.evaluation.qualitative import qualitative_panels

        qualitative_panels(qualitative, scorer, outp / "qualitative.png")
        ev.plots.append("qualitative.png")
    _write(outp, ev, str(data))
    return ev


def _plots(out: Path, pred: np.ndarray, label: np.ndarray, controls: dict[str, Any] | None) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    order = np.argsort(label)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(np.arange(len(order)), label[order], color="black", label="label")
    ax.scatter(np.arange(len(order)), pred[order], s=6, color="tab:orange", label="SN26")
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("sample (sorted by label)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "expected_vs_predicted.png", dpi=100)
    plt.close(fig)
    names.append("expected_vs_predicted.png")
    if controls:
        rows = sorted(controls["groups"], key=lambda r: r["mean"])
        xs = np.arange(len(rows))
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.errorbar(xs, [r["mean"] for r in rows], yerr=[r["std"] for r in rows], fmt="s", color="black",
                    label="label mean ± std")
        ax.scatter(xs, [r["predicted"] for r in rows], color="tab:orange", marker="o", label="SN26", zorder=3)
        ax.set_xticks(xs, [r["trajectory"].lstrip("0") for r in rows], rotation=60, fontsize=7)
        ax.set_ylim(0, 1.1)
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "control_results.png", dpi=100)
        plt.close(fig)
        names.append("control_results.png")
    return names


def _fmt(v: float, p: float | None = None) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    s = f"{v:.3f}"
    return f"{s} (n.s.)" if p is not None and not (p <= 0.05) else s


def _write(out: Path, ev: Evaluation, data: str) -> None:
    def clean(o: Any) -> Any:
        if isinstance(o, float) and not math.isfinite(o):
            return None
        if isinstance(o, dict):
            return {k: clean(v) for k, v in o.items()}
        if isinstance(o, list | tuple):
            return [clean(v) for v in o]
        return o

    (out / "report.json").write_text(json.dumps(clean({
        "data": data, "n": ev.n, "failed": ev.failed, "model": ev.model, "sn26": ev.sn26, "metrics": ev.metrics,
        "rules": {name: RULES[name] for _, name in PAPER_ROWS}, "controls": ev.controls, "plots": ev.plots,
    }), indent=2), encoding="utf-8")
    m = ev.model
    lines = [
        "# SN26 evaluation",
        "",
        f"Data: `{data}` ({ev.n} scored samples, {len(ev.failed)} not scored).",
        f"Model: `{m['model_id']}` ({m['flavour']}, {m['feature_mode']} features), trained on: {m['training_data']}.",
    ]
    if not m["human_aligned"]:
        lines.append("**This model was not trained on human ratings; its agreement below is with the labels "
                     "given, not with people.**")
    s = ev.sn26
    lines += ["", "| quantity | value |", "|---|---|",
              f"| MSE | {s['mse']:.4f} |", f"| MAE | {s['mae']:.4f} |", f"| CCC | {_fmt(s['ccc'])} |",
              f"| Pearson r | {_fmt(s['pearson'], s['pearson_p'])} |",
              f"| Spearman ρ | {_fmt(s['spearman'], s['spearman_p'])} |", "",
              "## Correlation with the labels (paper table, §G.3); n.s. = p > 0.05", "",
              "| metric | aggregation | Pearson r | Spearman ρ |", "|---|---|---|---|"]
    for title, name in PAPER_ROWS:
        c = ev.metrics[name]
        rule = RULES[name].replace("|", r"\|")
        lines.append(f"| {title} | {rule} | {_fmt(c['pearson'], c['pearson_p'])} | "
                     f"{_fmt(c['spearman'], c['spearman_p'])} |")
    lines.append(f"| learned metric (SN26) | model output | {_fmt(s['pearson'], s['pearson_p'])} | "
                 f"{_fmt(s['spearman'], s['spearman_p'])} |")
    if ev.controls:
        c = ev.controls
        lines += ["", "## Control questions (§G.2)", "",
                  f"{len(c['groups'])} control trajectories; MSE {c['mse']:.4f}, MAE {c['mae']:.4f} against the "
                  "per-trajectory label means.", "", "![controls](control_results.png)"]
    lines += ["", "![expected vs predicted](expected_vs_predicted.png)", ""]
    if "qualitative.png" in ev.plots:
        lines += ["## Qualitative panels (§G.5)", "", "![qualitative](qualitative.png)", ""]
    if ev.failed:
        lines += ["## Not scored", ""] + [f"- `{f}`: {why}" for f, why in ev.failed[:50]]
    (out / "report.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
