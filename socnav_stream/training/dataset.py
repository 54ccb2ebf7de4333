"""Labelled trajectories as feature matrices, with the reference's load-time mirroring (§E.2, §F.7).

Features are computed once per file (numpy, the same code the scorer runs, from the same bytes → arrays
fast reader), so training sees exactly the inputs inference will see. Files come from a labelled
directory or from split lists of paths.
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from socnav_stream.context.resolve import resolve_context
from socnav_stream.context.table import ContextTable
from socnav_stream.errors import SocnavError
from socnav_stream.features.fast import load_episode
from socnav_stream.features.matrix import normalise, raw_matrix
from socnav_stream.features.steps import compute_steps
from socnav_stream.training import transforms

SPLIT_FILES = ("train_set.txt", "val_set.txt", "test_set.txt")


@dataclass
class Sample:
    """One labelled episode: its unnormalised (T, 47) float64 matrix, kept-step times and label.

    path_length: cumulative distance travelled per step, so the pose-noise transform can recompute
    `path_efficiency_ratio` (§E.3); mirrored: whether this is the load-time mirror copy (§E.2).
    """

    path: str
    raw: np.ndarray  # (T, 47) unnormalised float64
    t: np.ndarray
    label: float
    mirrored: bool = False
    path_length: np.ndarray | None = None

    def matrix(self) -> np.ndarray:
        """The normalised float32 matrix the GRU is fed."""
        return normalise(self.raw).astype(np.float32)


def load_sample(path: Path, table: ContextTable | None, mode: str, frame_threshold: float) -> Sample:
    """Read one labelled trajectory file (fast reader) into a `Sample`.

    table: context table for the file's `context_description`; mode, frame_threshold: feature settings.
    Raises `SocnavError` for unreadable, unlabelled or unscorable files.
    """
    episode = load_episode(path)
    if episode.label is None:
        raise SocnavError(f"{path}: no 'label' (not a labelled file)")
    ctx = resolve_context(file_context=episode.context_description, table=table)
    steps = compute_steps(episode.arrays, mode, frame_threshold)  # type: ignore[arg-type]
    raw = raw_matrix(steps, ctx.values)
    if not np.all(np.isfinite(normalise(raw))):
        raise SocnavError(f"{path}: features contain NaN")
    return Sample(str(path), raw, steps.t, float(episode.label), path_length=steps.path_length)


def labelled_files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*.json") if p.name != "trajectory_variants.json")


def read_split(path: Path, data_root: Path) -> list[Path]:
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            p = Path(line)
            out.append(p if p.is_absolute() or p.exists() else data_root / p)
    return out


def _group(path: Path) -> str:
    return path.name.split("_")[0].removesuffix(".json")


def auto_split(files: list[Path], seed: int, val: float, test: float) -> tuple[list[Path], list[Path], list[Path]]:
    """Seeded split by trajectory id (all ratings of one trajectory stay together)."""
    groups: dict[str, list[Path]] = {}
    for f in files:
        groups.setdefault(_group(f), []).append(f)
    keys = sorted(groups)
    random.Random(seed).shuffle(keys)
    n = len(keys)
    n_val = max(1, int(val * n)) if n >= 3 else 0
    n_test = max(1, int(test * n)) if n >= 3 else 0
    parts = (keys[n_val + n_test:], keys[:n_val], keys[n_val:n_val + n_test])
    return tuple([f for k in part for f in groups[k]] for part in parts)  # type: ignore[return-value]


def with_mirrors(samples: list[Sample]) -> list[Sample]:
    out = []
    for s in samples:
        out.append(s)
        out.append(Sample(s.path, transforms.mirror(s.raw, s.t), s.t, s.label, mirrored=True,
                          path_length=s.path_length))
    return out


def pad_batch(matrices: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    lengths = np.asarray([m.shape[0] for m in matrices], dtype=np.int64)
    x = np.zeros((len(matrices), int(lengths.max()), matrices[0].shape[1]), dtype=np.float32)
    for i, m in enumerate(matrices):
        x[i, : len(m)] = m
    return x, lengths
