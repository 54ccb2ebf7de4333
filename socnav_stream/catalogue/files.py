"""What the catalogue learns from an archive's files (for `rebuild`, `info` and `prune`)."""

from __future__ import annotations

import json
import os
from collections import Counter
from pathlib import Path
from typing import Any

from socnav_stream.catalogue.core import sha256_file


def _num(text: Any, kind: type = float) -> Any:
    try:
        return kind(text)
    except (TypeError, ValueError):
        return None


def info_from_read(read: Any) -> dict[str, Any]:
    """The catalogue fields of a read MCAP episode (`archive.read_episode` result): identity, close
    metadata, per-stream message counts, producer-time span of the trajectory."""
    opened = read.meta.get("socnav.episode", {})
    close = read.meta.get("socnav.close", {})
    counts = Counter(s.stream for s in read.samples)
    traj = read.trajectory if isinstance(read.trajectory, dict) else None
    seq = (traj or {}).get("sequence") or []
    t_start = _num(seq[0].get("timestamp")) if seq and isinstance(seq[0], dict) else None
    t_end = _num(seq[-1].get("timestamp")) if seq and isinstance(seq[-1], dict) else None
    task = close.get("task") or None
    task_d = None
    if task:
        try:
            task_d = json.loads(task)
        except ValueError:
            task_d = None
    frames = _num(close.get("frames"), int)
    info: dict[str, Any] = {
        "fleet": opened.get("fleet"), "robot": opened.get("robot"), "episode": opened.get("episode"),
        "day": opened.get("day"), "started_at": _num(opened.get("opened_at")),
        "closed_at": _num(close.get("closed_at")), "reason": close.get("reason", ""),
        "frames": frames if frames is not None else len(seq),
        "samples": dict(sorted(counts.items())),
        "lost_samples": _num(close.get("lost_samples"), int) or 0,
        "late_samples": _num(close.get("late_samples"), int) or 0,
        "rejected_samples": _num(close.get("rejected_samples"), int) or counts.get("rejected", 0),
        "t_start": t_start, "t_end": t_end, "task": task_d,
        "context": close.get("context") or (traj or {}).get("context_description") or None,
        "context_values": (traj or {}).get("context_values"),
        "aggregator": opened.get("aggregator") or close.get("aggregator") or "",
    }
    if close.get("flags"):
        info["flags"] = [f for f in close["flags"].split(",") if f]
    if close.get("tags"):
        info["tags"] = [t for t in close["tags"].split(",") if t]
    if read.truncated:
        info["truncated"] = read.error or True
    return info


def episode_info(layout: Any, ref: Any) -> dict[str, Any] | None:
    """`record_closed` info for one closed episode of `layout`, read from its MCAP (None if unreadable)."""
    from socnav_stream.archive import read_episode

    mcap = Path(layout.mcap_path(ref))
    try:
        read = read_episode(mcap)
    except (OSError, ValueError) as exc:
        del exc
        return None
    info = info_from_read(read)
    info.update(fleet=ref.fleet, robot=ref.robot, episode=ref.episode, day=ref.day)
    traj = Path(layout.trajectory_path(ref))
    info["archive"] = {"mcap": str(mcap), "trajectory": str(traj) if traj.exists() else None}
    if info.get("closed_at") is None:
        try:
            info["closed_at"] = mcap.stat().st_mtime
        except OSError:
            pass
    return info


def score_records(layout: Any, ref: Any) -> list[dict[str, Any]]:
    """The episode's score records (one per model id), as stored by `archive.ScoreStore`."""
    from socnav_stream.archive import ScoreStore

    out = []
    for model_id, result in sorted(ScoreStore(layout).get(ref).items()):
        rec = dict(result)
        rec.setdefault("model_id", model_id)
        rec.update(fleet=ref.fleet, robot=ref.robot, episode=ref.episode)
        out.append(rec)
    return out


def episode_files(layout: Any, ref: Any) -> list[Path]:
    """Every file of a closed episode: MCAP, trajectory JSON, score records, rejection record."""
    files = [Path(layout.mcap_path(ref)), Path(layout.trajectory_path(ref))]
    scores_dir = Path(layout.scores_dir(ref)) if hasattr(layout, "scores_dir") else None
    if scores_dir is not None and scores_dir.is_dir():
        files += sorted(p for p in scores_dir.iterdir() if p.is_file())
    if hasattr(layout, "rejected_path"):
        files.append(Path(layout.rejected_path(ref)))
    return [p for p in files if p.is_file() and not p.is_symlink()]


def size_of(paths: list[Path]) -> int:
    total = 0
    for p in paths:
        try:
            total += p.stat().st_size
        except OSError:
            pass
    return total


def verify(row: Any) -> list[str]:
    """Problems with a catalogued episode's files: missing, size or sha256 changed."""
    problems = []
    for what in ("mcap", "trajectory"):
        path: Path | None = getattr(row, f"{what}_file")
        if path is None:
            continue
        if not path.is_file():
            problems.append(f"{what} file {path} is missing")
            continue
        size = getattr(row, f"{what}_size")
        if size is not None and os.path.getsize(path) != size:
            problems.append(f"{what} file {path} has {os.path.getsize(path)} bytes, catalogued {size}")
        digest = getattr(row, f"{what}_sha256")
        if digest and sha256_file(path) != digest:
            problems.append(f"{what} file {path} sha256 differs from the catalogue")
    return problems
