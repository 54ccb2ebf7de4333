"""Qualitative panels (SN26_SPEC §G.5): score families of trajectories under forced contexts.

Config (YAML or JSON): FILES (text files listing trajectory JSONs, one family each, relative to the data
root), NAMES and COLORS (one per file), CONTEXTS (full strings) and ABBREVIATED_CONTEXTS; optional
DATA_ROOT (default: the config's directory). For each context one panel: every trajectory is scored with
that context forced (an explicit context always wins, §I 10) and plotted against its signed extreme
lateral deviation, the goal-frame robot_y of largest magnitude (saturating at ±10 m like the feature).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from socnav_stream.errors import SocnavError
from socnav_stream.features.arrays import episode_arrays
from socnav_stream.features.steps import compute_steps
from socnav_stream.sn26.scorer import Scorer
from socnav_stream.spec.reading import read_trajectory

REQUIRED = ("FILES", "NAMES", "CONTEXTS")


def load_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise SocnavError(f"{p}: cannot read: {exc.strerror}") from None
    if p.suffix.lower() in (".yaml", ".yml"):
        import yaml

        cfg = yaml.safe_load(text)
    else:
        cfg = json.loads(text)
    if not isinstance(cfg, dict) or any(k not in cfg for k in REQUIRED):
        raise SocnavError(f"{p}: a qualitative config needs {', '.join(REQUIRED)}")
    if len(cfg["NAMES"]) != len(cfg["FILES"]):
        raise SocnavError(f"{p}: NAMES and FILES must have the same length")
    cfg.setdefault("COLORS", [None] * len(cfg["FILES"]))
    cfg.setdefault("ABBREVIATED_CONTEXTS", cfg["CONTEXTS"])
    cfg.setdefault("DATA_ROOT", str(p.parent))
    return cfg


def signed_extreme_y(traj: Any, frame_threshold: float, mode: str) -> float:
    y = np.clip(compute_steps(episode_arrays(traj), mode, frame_threshold).values["robot_y"], -10, 10)  # type: ignore[arg-type]
    hi, lo = float(y.max()), float(y.min())
    return hi if abs(hi) >= abs(lo) else lo


def qualitative_panels(config: str | os.PathLike[str], scorer: Scorer, out: str | os.PathLike[str]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = load_config(config)
    root = Path(cfg["DATA_ROOT"])
    families = []
    for listing in cfg["FILES"]:
        lp = Path(listing) if Path(listing).is_absolute() else root / listing
        paths = [Path(line.strip()) for line in lp.read_text(encoding="utf-8").splitlines() if line.strip()]
        trajs = [read_trajectory(p if p.is_absolute() else root / p) for p in paths]
        xs = [signed_extreme_y(t, scorer.info.frame_threshold, scorer.info.feature_mode) for t in trajs]
        families.append((trajs, xs))
    contexts = list(cfg["CONTEXTS"])
    rows = math.ceil(len(contexts) / 2)
    fig, axes = plt.subplots(rows, 2, figsize=(10, 3.2 * rows), squeeze=False)
    for i, context in enumerate(contexts):
        ax = axes[i // 2][i % 2]
        for (trajs, xs), name, color in zip(families, cfg["NAMES"], cfg["COLORS"], strict=True):
            results = scorer.score_many([(t, context) for t in trajs])
            pts = sorted((x, r.value) for x, r in zip(xs, results, strict=True) if r.value is not None)
            if pts:
                ax.plot([p[0] for p in pts], [p[1] for p in pts], label=str(name), color=color)
        ax.set_ylim(0, 1)
        ax.set_xlabel("signed distance (m)")
        ax.set_ylabel("score")
        ax.text(0.02, 0.95, str(cfg["ABBREVIATED_CONTEXTS"][i]), transform=ax.transAxes, va="top", fontsize=9)
    for j in range(len(contexts), rows * 2):
        axes[j // 2][j % 2].axis("off")
    axes[0][0].legend(loc="lower right", fontsize=8)
    fig.suptitle(f"{scorer.info.model_id} ({scorer.info.training_data})", fontsize=9)
    fig.tight_layout()
    target = Path(out)
    target.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(target, dpi=100)
    plt.close(fig)
    return target
