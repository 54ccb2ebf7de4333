"""§H.2 assignment: controls and repeats at the design's fixed positions with the design's pairs, the same
control episodes for every rater, contexts balanced by category (lab and fire 4× rarer) over many raters,
the configurable count, and queue mode covering the queue."""

from __future__ import annotations

import json
import random
from collections import Counter
from pathlib import Path

import pytest
from ratekit import SMALL_DESIGN, build_archive

from socnav_stream.catalogue import Catalogue
from socnav_stream.errors import RatingAppError
from socnav_stream.rating import RatingService, RatingStore, ServeConfig
from socnav_stream.rating.assign import ContextSampler, bind_controls, build, category, category_weights
from socnav_stream.rating.service import bundled_contexts
from socnav_stream.ratings.controls import PAPER

POOL = [("fleetA", f"r{i % 3}", f"e{i}") for i in range(40)]
IDS = {k: 100001 + i for i, k in enumerate(POOL)}
# a pool with every §H.2 category, several lines each
CONTEXTS = [f"{s} {i}" for s in ("A robot was assigned a task", "battery low", "routine patrol", "delivery run",
                                 "collection of cups", "it explores", "clean floors", "lab samples",
                                 "fire alarm", "a museum guide") for i in range(1 + len(s) % 4)]


def test_categories_by_keyword_in_order() -> None:
    assert category("An idle robot goes to recharge its battery.") == "battery"
    assert category("A robot is performing routine tasks in an office.") == "routine"
    assert category("A drug delivery robot is working in a hospital.") == "delivery"
    assert category("A cleaning robot working in a hospital is looking for dirty spots to clean.") == "clean"
    assert category("A robot is working with lab samples during a routine environmental study.") == "routine"
    assert category("A museum robot is looking for a fire extinguisher.") == "fire"
    assert category("A hotel robot is guiding a guest.") == "other"
    w = category_weights(CONTEXTS)
    assert w["lab"] == pytest.approx(w["battery"] / 4) and w["fire"] == pytest.approx(w["other"] / 4)


def test_paper_positions_and_category_balance_over_many_raters() -> None:
    sampler = ContextSampler(CONTEXTS)
    controls = bind_controls(PAPER, POOL, random.Random(1))
    assert len(set(controls.values())) == 15  # distinct control episodes while the pool has enough
    cats: Counter[str] = Counter()
    n_raters = 200
    for r in range(n_raters):
        items = build(300, POOL, IDS, sampler, PAPER, controls, random.Random(f"0:rater{r}"))
        assert [it.position for it in items] == list(range(300))
        for c in PAPER.controls:
            it = items[c.position]
            assert (it.kind, it.trajectory, it.context, it.episode) == ("control", c.trajectory, c.context,
                                                                        controls[c.trajectory])
        for rep, orig in PAPER.repeats:
            assert items[rep].kind == "repeat"
            assert (items[rep].trajectory, items[rep].context) == (items[orig].trajectory, items[orig].context)
        randoms = [it for it in items if it.kind == "random"]
        assert len(randoms) == 300 - 20 and all(it.trajectory == IDS[it.episode] for it in randoms)
        cats.update(it.category for it in randoms)
    total = sum(cats.values())
    weights = category_weights(CONTEXTS)
    for name, w in weights.items():
        assert cats[name] / total == pytest.approx(w, rel=0.08), (name, cats[name] / total, w)
    assert cats["lab"] / cats["battery"] == pytest.approx(0.25, rel=0.15)


def test_bundled_pool_and_small_archives() -> None:
    sampler = ContextSampler(bundled_contexts())
    assert {c.context for c in PAPER.controls} <= set(bundled_contexts())  # control contexts are in the table
    assert "other" in sampler.weights
    few = POOL[:4]
    controls = bind_controls(PAPER, few, random.Random(0))
    assert set(controls.values()) == set(few)  # fewer episodes than controls: cycled


def test_service_assigns_the_fixed_control_set_to_every_rater(tmp_path: Path) -> None:
    root = tmp_path / "archive"
    build_archive(root, 6)
    with Catalogue.open(root) as cat:
        store = RatingStore(cat)
        with pytest.raises(RatingAppError, match="too small"):
            RatingService(store, ServeConfig(count=50))  # the paper's fixed positions reach 83
        service = RatingService(store, ServeConfig(count=90))
        raters = [store.rater(r) for r, _ in store.invite(12)]
        seen_controls = set()
        for rater in raters:
            assert rater is not None
            items = service.assignment(rater)
            assert len(items) == 90 and service.assignment(rater) == items  # stored: the same on reload
            seen_controls.add(tuple((c.position, items[c.position].episode) for c in PAPER.controls))
            for rep, orig in PAPER.repeats:
                assert items[rep].episode == items[orig].episode
        assert len(seen_controls) == 1  # one fixed control set
        assert set(store.controls()) == {c.trajectory for c in PAPER.controls}
        # export ids: per episode, stable, above the control id range
        ids = store.episode_ids([("fleetA", "r0", "e0")])
        assert ids == store.episode_ids([("fleetA", "r0", "e0")]) and min(ids.values()) >= 100001


def test_queue_mode_walks_the_queue(tmp_path: Path) -> None:
    from socnav_stream.rating.store import QueueEntry

    root = tmp_path / "archive"
    build_archive(root, 6)
    with Catalogue.open(root) as cat:
        store = RatingStore(cat)
        queued = [("fleetA", "r1", "e1"), ("fleetA", "r0", "e4"), ("fleetA", "r1", "e5")]
        store.replace_queue([QueueEntry(k, i, "uncertain") for i, k in enumerate(queued)])
        service = RatingService(store, ServeConfig(count=8, design=SMALL_DESIGN, use_queue=True))
        counts: Counter[tuple[str, str, str]] = Counter()
        for r, _ in store.invite(3):
            rater = store.rater(r)
            assert rater is not None
            counts.update(it.episode for it in service.assignment(rater) if it.kind == "random")
        assert set(counts) == set(queued)
        assert max(counts.values()) - min(counts.values()) <= 1  # the raters together cover the queue evenly


def test_pool_filters_and_mcap_only_episodes(tmp_path: Path) -> None:
    root = tmp_path / "archive"
    layout = build_archive(root, 6, fleets=("fleetA", "fleetB"), scores={i: {"m": 0.1 * (i + 1)} for i in range(6)})
    with Catalogue.open(root) as cat:
        store = RatingStore(cat)
        pool = RatingService(store, ServeConfig(count=8, design=SMALL_DESIGN, fleet="fleetB")).pool()
        assert {r.key for r in pool} == {("fleetB", "r1", f"e{i}") for i in (1, 3, 5)}
        band = RatingService(store, ServeConfig(count=8, design=SMALL_DESIGN, model="m", score_above=0.25,
                                                score_below=0.45)).pool()
        assert {r.episode for r in band} == {"e2", "e3"}
        with pytest.raises(RatingAppError, match="no archived episodes"):
            RatingService(store, ServeConfig(count=8, design=SMALL_DESIGN, fleet="nobody")).pool()
        # an episode whose trajectory JSON is gone is drawn from its MCAP
        ref = next(r for r in layout.iter_closed() if r.episode == "e0")
        layout.trajectory_path(ref).unlink()
        service = RatingService(store, ServeConfig(count=8, design=SMALL_DESIGN))
        scene = json.loads(service.scene(("fleetA", "r0", "e0")))
        assert len(scene["frames"]) > 10 and scene["walls"] and "info" not in scene
