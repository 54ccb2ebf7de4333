"""Archives for the rating-app tests, built with the real archive writer and the aggregator's assembly core
(`testing.samples_from_trajectory` → `EpisodeWriter` + `EpisodeBuilder`), then catalogued."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

from socnav_stream.aggregator.assembly import EpisodeBuilder, Rules
from socnav_stream.archive import EpisodeWriter, Layout, ScoreStore
from socnav_stream.catalogue import Catalogue
from socnav_stream.ratings.controls import Control, ControlDesign
from socnav_stream.sim import example_trajectory
from socnav_stream.testing import samples_from_trajectory
from socnav_stream.wire import keys
from socnav_stream.wire.codec import decode
from socnav_stream.wire.messages import STREAM_MODELS

CONTEXT = "A delivery robot is navigating in a museum."
SMALL_DESIGN = ControlDesign(
    (Control(1, 11, "A robot is trying to locate the source of a noise in a library."),
     Control(3, 12, "A drug delivery robot is working in a hospital.")),
    ((5, 1), (6, 3)), 8)
"""Two controls (positions 1 and 3) repeated at 5 and 6: the browser test reaches them quickly."""


def write_episode(layout: Layout, fleet: str, robot: str, episode: str, opened_at: float, *, duration: float = 2.0,
                  reason: str = "end", scores: dict[str, float] | None = None, shift: float = 0.0) -> None:
    """One closed episode as the aggregator writes it (MCAP + trajectory JSON), with optional score records."""
    traj = example_trajectory(duration=duration)
    for f in traj["sequence"]:  # vary the motion a little between episodes
        f["robot"]["y"] += shift * math.sin(f["timestamp"])
    traj["context_description"] = CONTEXT
    samples = samples_from_trajectory(traj, fleet, robot, episode=episode, task_id=episode)
    ref = layout.claim(fleet, robot, episode, opened_at)
    writer = EpisodeWriter(layout, ref, {"aggregator": "test-agg"}, opened_at=opened_at, flush_interval=0)
    builder = EpisodeBuilder(fleet, robot, ref.episode, Rules())
    base_ns = int(opened_at * 1e9)
    task = None
    for i, (key, payload, t) in enumerate(samples):
        stream = keys.parse(key).kind
        writer.add(stream, payload, base_ns + i * 1000, int(t * 1e9))
        if stream != "episode":
            msg = decode(STREAM_MODELS[stream], payload)
            builder.add(stream, msg)
            task = msg if stream == "task" else task
    out = builder.trajectory(reason, "test-agg")
    closed_at = opened_at + duration + 1.0
    meta = {"reason": reason, "frames": str(len(out["sequence"])), "late_samples": "0", "lost_samples": "0",
            "rejected_samples": "0", "closed_at": repr(closed_at), "task": task.model_dump_json() if task else "",
            "context": CONTEXT, "tags": ""}
    writer.close(json.dumps(out).encode(), meta)
    store = ScoreStore(layout)
    for model, value in (scores or {}).items():
        store.record(ref, {"fleet": fleet, "robot": robot, "episode": ref.episode, "model_id": model,
                           "flavour": "gru", "training_data": "test", "feature_mode": "reference", "score": value,
                           "error": None, "steps": 5, "scored_at": closed_at + 1.0, "worker": "w1"})


def build_archive(root: Path, n: int = 6, *, duration: float = 2.0, fleets: tuple[str, ...] = ("fleetA",),
                  scores: dict[int, dict[str, float]] | None = None) -> Layout:
    """`n` episodes e0..e{n-1} (robots r0/r1, fleets in turn) opened a minute apart, catalogued."""
    root.mkdir(parents=True, exist_ok=True)
    layout = Layout(root)
    now = time.time() - 86400
    for i in range(n):
        write_episode(layout, fleets[i % len(fleets)], f"r{i % 2}", f"e{i}", now + 60 * i, duration=duration,
                      reason=("end", "idle-timeout")[i % 2], scores=(scores or {}).get(i), shift=0.1 * i)
    with Catalogue.open(root) as cat:
        cat.sync(layout)
    return layout


def rater_files(out: Path) -> list[dict[str, Any]]:
    return [json.loads(p.read_text()) for p in sorted((out / "ratings").glob("*.json"))]
