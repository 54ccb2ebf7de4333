"""Score records: one JSON file per (episode, model id), beside the episode in `.scores/<episode>/`.

The MCAP is never touched. Recording is idempotent: a successful score for a model is kept (scores of one
model are deterministic, so a later one is the same score with other timings); a failed one (score None)
is replaced by a later result. Writes are temp file + rename, so concurrent recorders (aggregator and
worker) never see a partial file and need no lock file.
"""

from __future__ import annotations

import json
from typing import Any

from socnav_stream.archive.layout import SCORES_DIR, EpisodeRef, Layout, _files, _valid
from socnav_stream.errors import ArchiveError


class ScoreStore:
    """Score records of an archive. layout: the archive."""

    def __init__(self, layout: Layout) -> None:
        self.layout = layout

    def record(self, ref: EpisodeRef, result: dict[str, Any]) -> bool:
        """Record `result` (a ScoreResult as a JSON dict with `model_id`) for episode `ref`; True if the
        record is new or replaced a failed one, False if an equal or successful record was there."""
        model_id = result.get("model_id")
        if not isinstance(model_id, str):
            raise ArchiveError("a score result needs a string model_id", "model_id")
        path = self.layout.score_path(ref, model_id)
        data = json.dumps(result, sort_keys=True, allow_nan=False).encode()
        old = self._load(path)
        if old is not None and (old.get("score") is not None or old == result):
            return False
        self.layout.write_atomic(path, data)
        return True

    def has(self, ref: EpisodeRef, model_id: str, *, failed: bool = False) -> bool:
        """Whether `ref` has a successful score by `model_id` (with `failed`: any record, even a failed one)."""
        rec = self._load(self.layout.score_path(ref, model_id))
        return rec is not None and (failed or rec.get("score") is not None)

    def get(self, ref: EpisodeRef) -> dict[str, dict[str, Any]]:
        """Every score record of `ref`, by model id."""
        out = {}
        for entry in _files(self.layout.scores_dir(ref)):
            if not entry.name.endswith(".json") or _valid(entry.name[:-5], "model id") is None:
                continue
            rec = self._load(self.layout.scores_dir(ref) / entry.name)
            if rec is not None:
                out[entry.name[:-5]] = rec
        return out

    @staticmethod
    def _load(path: Any) -> dict[str, Any] | None:
        try:
            with open(path, "rb") as fh:
                rec = json.load(fh)
        except (OSError, ValueError):
            return None
        return rec if isinstance(rec, dict) else None


__all__ = ["SCORES_DIR", "ScoreStore"]
