"""Archive retention: delete closed episodes by age and total size, never open or unscored ones unless asked.

Rules, in order: only closed episodes of the archive are candidates (an open `.active` journal is never
touched, but counts towards the size); unscored episodes (no result for `model`, or for any model) are
kept unless `include_unscored`; with `keep_rated`, rated episodes are kept. Then every candidate closed
more than `older_than_days` ago is deleted, and, while the archive is still larger than `max_size`
bytes, the oldest remaining candidates too. `plan()` decides, `apply()` deletes exactly that plan, so a
dry run lists what the real prune deletes.
"""

from __future__ import annotations

import contextlib
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from socnav_stream.catalogue.core import Catalogue, EpisodeRow
from socnav_stream.catalogue.files import episode_files, size_of
from socnav_stream.errors import CatalogueError

_UNITS = {"": 1, "b": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40,
          "kib": 1 << 10, "mib": 1 << 20, "gib": 1 << 30, "tib": 1 << 40,
          "kb": 10**3, "mb": 10**6, "gb": 10**9, "tb": 10**12}


def parse_size(text: str) -> int:
    """Bytes of a size: `500`, `200M`, `1.5G`, `10GiB` (K/M/G/T and KiB... are powers of 1024; KB/MB/GB/TB
    powers of 1000)."""
    m = re.fullmatch(r"\s*([0-9]+(?:\.[0-9]*)?)\s*([A-Za-z]*)\s*", text)
    unit = (m.group(2).lower() if m else "")
    if m is None or unit not in _UNITS:
        raise CatalogueError(f"bad size {text!r}: use e.g. 500M, 20G, 1.5T or a number of bytes")
    return int(float(m.group(1)) * _UNITS[unit])


def human_size(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(n) < 1024:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"


@dataclass
class PruneItem:
    """One episode the plan deletes: its catalogue row, its files, their size and why (age | size)."""

    row: EpisodeRow
    ref: Any
    files: list[Path]
    size: int
    why: str


@dataclass
class PrunePlan:
    delete: list[PruneItem] = field(default_factory=list)
    total_before: int = 0
    total_after: int = 0
    protected: dict[str, int] = field(default_factory=dict)  # unscored / rated / open -> count
    size_unreachable: bool = False
    problems: list[str] = field(default_factory=list)

    @property
    def freed(self) -> int:
        return self.total_before - self.total_after


def plan(catalogue: Catalogue, layout: Any, *, older_than_days: float | None = None, max_size: int | None = None,
         keep_rated: bool = False, include_unscored: bool = False, model: str | None = None,
         now: float | None = None) -> PrunePlan:
    """Decide what to delete (see the module rules). The catalogue should be in sync with the files
    (`catalogue.sync(layout)`)."""
    if older_than_days is None and max_size is None:
        raise CatalogueError("give --older-than DAYS and/or --max-size SIZE")
    if older_than_days is not None and older_than_days < 0:
        raise CatalogueError("--older-than must be >= 0 days")
    now = time.time() if now is None else now
    out = PrunePlan()
    active = list(layout.iter_active()) + list(getattr(layout, "iter_recovering", lambda: [])())
    out.protected["open"] = len(active)
    total = size_of(active)
    rated = catalogue.rated() if keep_rated else set()
    candidates: list[tuple[EpisodeRow, Any, list[Path], int]] = []
    for row in catalogue.query():
        ref = layout.find(row.fleet, row.robot, row.episode)
        if ref is None or not Path(layout.mcap_path(ref)).is_file():
            continue  # not (or no longer) a closed episode of this archive
        files = episode_files(layout, ref)
        size = size_of(files)
        total += size
        if not include_unscored and row.state_for(model) != "scored":
            out.protected["unscored"] = out.protected.get("unscored", 0) + 1
            continue
        if row.key in rated:
            out.protected["rated"] = out.protected.get("rated", 0) + 1
            continue
        candidates.append((row, ref, files, size))
    candidates.sort(key=lambda c: (c[0].closed_at or 0.0, c[0].key))
    out.total_before = remaining = total
    rest = []
    for row, ref, files, size in candidates:
        if older_than_days is not None and (row.closed_at or 0.0) < now - older_than_days * 86400:
            out.delete.append(PruneItem(row, ref, files, size, "age"))
            remaining -= size
        else:
            rest.append((row, ref, files, size))
    if max_size is not None:
        for row, ref, files, size in rest:
            if remaining <= max_size:
                break
            out.delete.append(PruneItem(row, ref, files, size, "size"))
            remaining -= size
        out.size_unreachable = remaining > max_size
    out.total_after = remaining
    return out


def apply(catalogue: Catalogue, layout: Any, the_plan: PrunePlan) -> list[str]:
    """Delete the plan's files and catalogue rows. Returns problems (files that could not be removed)."""
    problems = []
    done = []
    for item in the_plan.delete:
        # the MCAP goes last: an interrupted prune leaves a closed episode that a rebuild still sees
        for path in sorted(item.files, key=lambda p: p.suffix == ".mcap"):
            try:
                os.unlink(path)
            except FileNotFoundError:
                pass
            except OSError as exc:
                problems.append(f"{path}: {exc.strerror or exc}")
        if hasattr(layout, "scores_dir"):
            with contextlib.suppress(OSError):
                Path(layout.scores_dir(item.ref)).rmdir()
        done.append(item.row.key)
    catalogue.forget(done)
    return problems
