"""Model hot swap (issue 14.4): a worker watching a model directory switches to a new model id without a
restart, while it scores a live simulation on real Zenoh (127.0.0.1) with real onnxruntime; a broken file
is refused and the old model keeps scoring; the new model's backlog is scored beside the old scores, and
nothing is scored twice by the same model. Plus the watcher's rules, poll by poll (no threads)."""

from __future__ import annotations

import json
import shutil
import threading
from pathlib import Path
from typing import Any

from socnav_stream.aggregator.assembly import Rules
from socnav_stream.aggregator.service import AggregatorService
from socnav_stream.catalogue import Catalogue
from socnav_stream.context.table import demo_table
from socnav_stream.errors import ModelError
from socnav_stream.producer.simulate import make_fleet, run_fleet
from socnav_stream.sn26.scorer import DEFAULT_MODEL, Scorer
from socnav_stream.testing import CollectingSink, wait_until
from socnav_stream.wire import keys
from socnav_stream.wire.messages import ErrorRecord, ScoreResult, ServiceStatus
from socnav_stream.worker.models import ModelWatcher, file_sha256
from socnav_stream.worker.service import WorkerService, models_key

FLEET = "hotswap"


def model_copy(out: Path, model_id: str) -> Path:
    """The bundled model with another model id (same weights), written to `out`."""
    import onnx

    m = onnx.load(str(DEFAULT_MODEL))
    for p in m.metadata_props:
        if p.key == "socnav.model_id":
            p.value = model_id
    onnx.save(m, str(out))
    return out


def _rows(archive: Path) -> dict[str, Any]:
    with Catalogue.open(archive) as cat:
        return {r.episode: r for r in cat.query(fleet=FLEET)}


def test_worker_switches_model_while_scoring_a_live_simulation(tmp_path: Path, bus_pair: Any) -> None:
    services, robots_session = bus_pair
    archive, models = tmp_path / "archive", tmp_path / "models"
    old_scorer = Scorer(context_table=demo_table())
    old_id, new_id = old_scorer.info.model_id, "sn26-hotswap-2"
    kx = [f"socnav/{FLEET}/**"]
    seen = CollectingSink()
    subs = [robots_session.declare_subscriber(k, seen.on_sample)
            for k in (keys.ALL_SCORES, keys.SERVICE_ERRORS, keys.status("worker", "hs-worker"),
                      models_key("hs-worker"))]
    agg = AggregatorService(services, archive, key_exprs=kx, rules=Rules(), ident="hs-agg", catalogue=str(archive))
    worker = WorkerService(services, old_scorer, key_exprs=kx, archive=archive, ident="hs-worker",
                           catalogue=str(archive), model_dir=models, rescan_interval=2.0, join_grace=0.0)
    stop = threading.Event()
    agg.start()
    worker.start()
    sim = None
    try:
        fleet = make_fleet(robots_session, 3, seed=5, fleet=FLEET)
        sim = threading.Thread(target=run_fleet, args=(fleet, 3600.0), kwargs={"rate": 4.0, "stop": stop},
                               daemon=True)
        sim.start()

        def scored_by(model: str) -> set[str]:
            return {r.episode for r in seen.decoded(ScoreResult, keys.ALL_SCORES) if r.model_id == model}

        wait_until(lambda: len(scored_by(old_id)) >= 2, timeout=120, message="two episodes scored by the old model")

        # a broken file: reported (error record + counter), the old model keeps scoring
        (models / "broken.onnx").write_bytes(b"this is not an ONNX model")
        wait_until(lambda: any(e.kind == "model" and "broken.onnx" in e.key
                               for e in seen.decoded(ErrorRecord, keys.SERVICE_ERRORS)),
                   timeout=30, message="an error record for the broken model file")
        assert worker.core.model_id == old_id and worker.core.counters["model_errors"] == 1
        before = len(scored_by(old_id))
        wait_until(lambda: len(scored_by(old_id)) > before, timeout=120, message="the old model still scores")

        # the new model: copied in place (the watcher waits until the file is stable), then switched to
        shutil.copyfile(model_copy(tmp_path / "staging.onnx", new_id), models / "sn26-hotswap-2.onnx")
        wait_until(lambda: worker.core.model_id == new_id, timeout=30, message="the worker switched to the new model")
        status_key = keys.status("worker", "hs-worker")
        wait_until(lambda: any(s.model == new_id for s in seen.decoded(ServiceStatus, status_key)), timeout=10,
                   message="the status heartbeat names the new model")
        announced = [json.loads(p) for p in seen.payloads(models_key("hs-worker"))]
        assert announced[-1]["model_id"] == new_id and announced[-1]["switches"] == 1
        old_done = scored_by(old_id)
        # live episodes are scored by the new model, and the old model's episodes are rescored beside
        wait_until(lambda: len(scored_by(new_id) - old_done) >= 1, timeout=120,
                   message="an episode closed after the switch scored by the new model")
        wait_until(lambda: old_done <= scored_by(new_id), timeout=60,
                   message="the old model's episodes rescored by the new model (backlog)")
        stop.set()
        sim.join(30)
        agg.close_open("test stopped").wait(30)
        wait_until(lambda: agg.queue_depth() == 0 and not agg.core.pending, timeout=60,
                   message="every closed episode scored")
        assert agg.catalogue is not None and agg.catalogue.flush(30)
        assert worker.catalogue is not None and worker.catalogue.flush(30)
        rows = wait_until(lambda: (r := _rows(archive)) and all(new_id in row.scores for row in r.values()) and r,
                          timeout=30, message="every catalogued episode has a score by the new model")
    finally:
        stop.set()
        if sim is not None:
            sim.join(30)
        worker.stop()
        agg.stop()
        for s in subs:
            s.undeclare()
    both = [e for e, row in rows.items() if {old_id, new_id} <= set(row.scores)]
    assert len(both) >= 3 and set(old_done) <= set(both)
    assert all(row.state_for(new_id) == "scored" for row in rows.values())
    # nothing scored twice by the same model: one scoring (one scored_at) per (episode, model id), even where
    # a result was re-published for a repeated announcement
    runs: dict[tuple[str, str], set[float]] = {}
    for r in seen.decoded(ScoreResult, keys.ALL_SCORES):
        runs.setdefault((r.episode, r.model_id), set()).add(r.scored_at)
    assert all(len(v) == 1 for v in runs.values()), {k: v for k, v in runs.items() if len(v) > 1}
    c = worker.core.counters
    assert c["scored"] + c["failed"] == len(runs) and c["model_switches"] == 1
    assert agg.counters["catalogue_errors"] == 0 and worker.core.counters["catalogue_errors"] == 0


class _Rec:
    def __init__(self, active_id: str, active_sha: str | None) -> None:
        self.active = (active_id, active_sha)
        self.ready: list[tuple[str, Path]] = []
        self.errors: list[tuple[Path, str]] = []

    def on_ready(self, scorer: Scorer, path: Path, sha: str) -> None:
        self.ready.append((scorer.info.model_id, path))
        self.active = (scorer.info.model_id, sha)

    def on_error(self, path: Path, reason: str) -> None:
        self.errors.append((path, reason))


def test_watcher_rules_poll_by_poll(tmp_path: Path) -> None:
    models = tmp_path / "models"
    models.mkdir()
    shutil.copyfile(DEFAULT_MODEL, models / "same.onnx")  # the active model itself: nothing to do, no error
    rec = _Rec(Scorer().info.model_id, file_sha256(DEFAULT_MODEL))
    w = ModelWatcher(models, load=lambda p: Scorer(p), on_ready=rec.on_ready, on_error=rec.on_error,
                     active=lambda: rec.active)
    try:
        assert not w.poll() and rec.ready == [] and rec.errors == []
        (models / "bad.onnx").write_bytes(b"\0" * 100)
        assert not w.poll()  # new: seen once, taken when it is unchanged at the next poll
        assert not w.poll() and len(rec.errors) == 1 and "bad.onnx" in str(rec.errors[0][0])
        assert not w.poll() and len(rec.errors) == 1  # reported once per version of the file
        # the same model id as the active one in a different file: refused with a reason
        other = model_copy(tmp_path / "x.onnx", rec.active[0])
        import onnx

        m = onnx.load(str(other))
        m.doc_string = "changed bytes"
        onnx.save(m, str(models / "sameid.onnx"))
        w.poll()
        assert not w.poll() and "is the active model's" in rec.errors[-1][1]
        # two new files at once: the newest wins, the other is not loaded afterwards
        model_copy(models / "a.onnx", "model-a")
        model_copy(models / "b.onnx", "model-b")
        w.poll()
        assert w.poll() and [m for m, _ in rec.ready] == ["model-b"]
        assert not w.poll() and len(rec.ready) == 1
        # a file rewritten under the same name with a new id is taken again (no stale session cache)
        model_copy(models / "b.onnx", "model-c")
        w.poll()
        assert w.poll() and rec.ready[-1][0] == "model-c"
    finally:
        w.stop()


def test_validate_refuses_a_model_without_a_usable_id(tmp_path: Path) -> None:
    from socnav_stream.worker.models import validate

    bad = model_copy(tmp_path / "bad-id.onnx", "no spaces allowed")
    try:
        validate(Scorer(bad))
    except ModelError as exc:
        assert "model id" in str(exc)
    else:
        raise AssertionError("a model id with spaces was accepted")
