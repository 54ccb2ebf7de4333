"""Train/val/test splitting by variant group (SN26_SPEC §F.8) with the §I.21 fixes.

All files of one recorded scenario (its original, no-walls and some-walls variants, under every context
and rater) land in the same split, so no scenario leaks from training into evaluation. Fixes over the
reference: the shuffle is seeded (a fresh seed is drawn and recorded when none is given), the files go to
a chosen directory, and the seed, ratios and counts are written to a `split.json` sidecar. The split files
themselves stay plain path lists (no header line) so existing loaders read them unchanged.

Grouping: a labelled file's group is looked up by its 9-digit prefix (§A.10). A file whose trajectory is
in no group gets its own group per trajectory id, so the ratings of one trajectory still stay together.

Stratification (`stratify=True`) follows the newer NP script: group mean label, binned with upper edges
`linspace(0, 1, bins)` (first edge ≥ mean; with the default 5 bins the first bin holds only means of
exactly 0), then per bin n_train = round(train·n), n_val = round(val·n) (Python's half-to-even round), rest
test. Without it, the reference rule applies to the whole group list: ⌊train·n⌋, ⌊val·n⌋, rest.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import random
import secrets
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from socnav_stream.ratings.errors import DatasetError

VARIANTS_NAME = "trajectory_variants.json"
SPLIT_NAMES = ("train", "val", "test")
SIDECAR_NAME = "split.json"
_EPS = 1e-9  # so that e.g. 0.29 · 100 = 28.999999999999996 still floors to 29


def load_variant_groups(data_dir: str | os.PathLike[str]) -> tuple[dict[str, str], list[str]]:
    """Trajectory file stem -> group id from `trajectory_variants.json`; a stem in two groups keeps the first."""
    path = Path(data_dir) / VARIANTS_NAME
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DatasetError(f"{path}: not found; the split needs the variant groups (§A.10)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: unreadable: {exc}") from None
    if not isinstance(raw, dict) or not all(isinstance(v, list) for v in raw.values()):
        raise DatasetError(f"{path}: expected an object of group id -> list of file names")
    out: dict[str, str] = {}
    problems = []
    for group in sorted(raw, key=str):
        for name in raw[group]:
            stem = str(name).rsplit(".", 1)[0] if str(name).endswith(".json") else str(name)
            if stem in out and out[stem] != str(group):
                problems.append(f"{name} is listed in groups {out[stem]!r} and {group!r}; using {out[stem]!r}")
                continue
            out[stem] = str(group)
    return out, problems


def is_control_dir(name: str) -> bool:
    return name.endswith("control_labeled")


def labelled_files(data_dir: str | os.PathLike[str]) -> list[Path]:
    """`<data_dir>/<subdir>/*.json`, skipping hidden and control (`*control_labeled`) directories."""
    base = Path(data_dir)
    if not base.is_dir():
        raise DatasetError(f"{base}: labelled dataset directory not found")
    out = []
    for sub in sorted(p for p in base.iterdir() if p.is_dir()):
        if sub.name.startswith(".") or is_control_dir(sub.name):
            continue
        out.extend(sorted(f for f in sub.glob("*.json") if f.is_file()))
    return out


def group_of(path: Path, stem_to_group: dict[str, str]) -> str:
    prefix = path.stem.split("_", 1)[0]
    group = stem_to_group.get(prefix)
    return group if group is not None else f"ungrouped:{prefix}"


def _check_ratios(train: float, val: float) -> None:
    if not (0.0 <= train <= 1.0 and 0.0 <= val <= 1.0) or train + val > 1.0 + 1e-12:
        raise DatasetError(f"ratios train={train} val={val} must be in [0, 1] and sum to at most 1")


def split_groups(groups: Sequence[str], seed: int, train: float = 0.9, val: float = 0.05) -> dict[str, list[str]]:
    """Reference rule on the sorted, then seeded-shuffled group list: ⌊train·n⌋, ⌊val·n⌋, the rest."""
    _check_ratios(train, val)
    order = sorted(set(groups))
    random.Random(seed).shuffle(order)
    n = len(order)
    n_train = math.floor(train * n + _EPS)
    n_val = min(math.floor(val * n + _EPS), n - n_train)
    return {"train": order[:n_train], "val": order[n_train:n_train + n_val], "test": order[n_train + n_val:]}


def stratify_bins(means: dict[str, float], bins: int = 5) -> dict[int, list[str]]:
    """Bin index per group: the first upper edge of `linspace(0, 1, bins)` that is ≥ the mean (NP rule)."""
    if bins < 1:
        raise DatasetError("stratification needs at least one bin")
    edges = np.linspace(0.0, 1.0, bins)
    out: dict[int, list[str]] = defaultdict(list)
    for g in sorted(means):
        b = int(np.searchsorted(edges, means[g], side="left"))
        out[min(b, bins - 1)].append(g)
    return dict(sorted(out.items()))


def stratified_split_groups(
    means: dict[str, float], seed: int, train: float = 0.9, val: float = 0.05, bins: int = 5
) -> dict[str, list[str]]:
    """Per bin (in bin order, one seeded generator): shuffle, round(train·n) to train, round(val·n) to val."""
    _check_ratios(train, val)
    rng = random.Random(seed)
    out: dict[str, list[str]] = {k: [] for k in SPLIT_NAMES}
    for members in stratify_bins(means, bins).values():
        order = list(members)
        rng.shuffle(order)
        n = len(order)
        n_train = min(round(train * n), n)
        n_val = min(round(val * n), n - n_train)
        out["train"] += order[:n_train]
        out["val"] += order[n_train:n_train + n_val]
        out["test"] += order[n_train + n_val:]
    return out


def _abs(p: str | os.PathLike[str]) -> Path:
    """Absolute and normalised, without resolving symlinks (a symlinked dataset keeps its visible paths)."""
    return Path(os.path.abspath(p))


def _label(path: Path) -> float:
    try:
        value = json.loads(path.read_text(encoding="utf-8")).get("label")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError) as exc:
        raise DatasetError(f"{path}: unreadable labelled file: {exc}") from None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise DatasetError(f"{path}: no finite 'label' (needed for --stratify)")
    return float(value)


@dataclass
class SplitResult:
    seed: int
    train: float
    val: float
    stratify: bool
    groups: dict[str, list[str]]
    files: dict[str, list[str]]
    ungrouped: int = 0
    problems: list[str] = field(default_factory=list)
    written: list[Path] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "ratios": {"train": self.train, "val": self.val, "test": max(0.0, 1.0 - self.train - self.val)},
            "stratify": self.stratify,
            "groups": {k: len(v) for k, v in self.groups.items()},
            "files": {k: len(v) for k, v in self.files.items()},
            "ungrouped_trajectories": self.ungrouped,
            "problems": self.problems,
        }


def split_dataset(
    data_dir: str | os.PathLike[str],
    out_dir: str | os.PathLike[str] | None = None,
    *,
    seed: int | None = None,
    train: float = 0.9,
    val: float = 0.05,
    stratify: bool = False,
    bins: int = 5,
    root: str | os.PathLike[str] | None = None,
) -> SplitResult:
    """Write train_set.txt, val_set.txt, test_set.txt and split.json into `out_dir` (default: `data_dir`).

    Paths are POSIX and relative to `root` (default: the parent of `data_dir`, so they start with the
    dataset directory's name as in the reference). Lines are sorted so the files diff cleanly.
    """
    _check_ratios(train, val)
    data = Path(data_dir)
    files = labelled_files(data)
    stem_to_group, problems = load_variant_groups(data)
    base = _abs(root) if root is not None else _abs(data).parent
    try:
        _abs(data).relative_to(base)
    except ValueError:
        raise DatasetError(f"{data}: not inside the data root {base}") from None
    if seed is None:
        seed = secrets.randbits(32)

    per_group: dict[str, list[Path]] = defaultdict(list)
    for f in files:
        per_group[group_of(f, stem_to_group)].append(f)
    ungrouped = sum(1 for g in per_group if g.startswith("ungrouped:"))

    if stratify:
        means = {g: float(np.mean([_label(f) for f in fs])) for g, fs in per_group.items()}
        groups = stratified_split_groups(means, seed, train, val, bins)
    else:
        groups = split_groups(list(per_group), seed, train, val)

    listed = {
        k: sorted(_abs(f).relative_to(base).as_posix() for g in groups[k] for f in per_group[g])
        for k in SPLIT_NAMES
    }
    result = SplitResult(seed, train, val, stratify, groups, listed, ungrouped, problems)

    out = Path(out_dir) if out_dir is not None else data
    out.mkdir(parents=True, exist_ok=True)
    digests = {}
    for k in SPLIT_NAMES:
        text = "".join(f"{line}\n" for line in listed[k])
        target = out / f"{k}_set.txt"
        target.write_text(text, encoding="utf-8")
        digests[k] = hashlib.sha256(text.encode("utf-8")).hexdigest()
        result.written.append(target)
    sidecar = {**result.to_dict(), "bins": bins if stratify else None,
               "dataset": _abs(data).relative_to(base).as_posix(), "sha256": digests}
    (out / SIDECAR_NAME).write_text(json.dumps(sidecar, indent=1), encoding="utf-8")
    result.written.append(out / SIDECAR_NAME)
    return result
