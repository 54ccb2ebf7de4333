"""Rating tools (§F): parsing, κ, validity, selection thresholds, labelling and splitting on synthetic data."""

from __future__ import annotations

import argparse
import json
import math
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from socnav_stream.errors import RatingsError, SocnavError
from socnav_stream.ratings.cli import register
from socnav_stream.ratings.controls import PAPER, ControlDesign
from socnav_stream.ratings.errors import ControlDesignError, DatasetError, OutputNotEmptyError
from socnav_stream.ratings.label import default_control_dir, label_dataset
from socnav_stream.ratings.quality import (
    analyse_ratings,
    discretise,
    intra_kappa,
    kappa,
    load_ratings,
    plot_consistency,
)
from socnav_stream.ratings.select import Thresholds, decide, select_ratings_dir
from socnav_stream.ratings.split import split_dataset, stratified_split_groups, stratify_bins
from socnav_stream.spec.ratings import read_rater_file

TRUTH = [6, 3, 7, 8, 2, 5, 9, 4, 6, 7, 3, 5, 8, 2, 6]  # consensus classes of the 15 controls


# ---------------------------------------------------------------- synthetic questionnaires

def questionnaire(
    controls: list[int], repeats: list[int] | None = None, *, n_answered: int = 90, seed: int = 0,
    design: ControlDesign = PAPER, objects: bool = False, shuffle_keys: bool = False, filler: float | None = None,
) -> dict:
    """A survey submission: classes k become scores k/10; positions ≥ n_answered are unanswered."""
    rng = random.Random(seed)
    n = design.n_positions
    indices = [rng.randint(1, 5618) for _ in range(n)]
    descriptions = [f"Random context {rng.randint(0, 834)}." for _ in range(n + 5)]
    for q in design.fixed_positions:
        c = design.control_at(q)
        indices[q], descriptions[q] = c.trajectory, c.context
    scores = {q: (rng.randint(0, 10) / 10 if filler is None else filler) for q in range(n_answered)}
    for c, k in zip(design.controls, controls, strict=True):
        if c.position < n_answered:
            scores[c.position] = k / 10
    if repeats is None:
        originals = dict(zip(design.control_positions, controls, strict=True))
        repeats = [originals[o] for _, o in design.repeats]
    for (r, _), k in zip(design.repeats, repeats, strict=True):
        if r < n_answered:
            scores[r] = k / 10
    keys = list(scores)
    if shuffle_keys:
        rng.shuffle(keys)
    answers = {str(q): ({"overall": scores[q], "safety": 0.5} if objects else scores[q]) for q in keys}
    return {"answers": answers, "indices": indices, "descriptions": descriptions,
            "age": "34", "gender": "not-say", "country": "GB"}


def original_text(obj: dict) -> str:
    """As the survey stored it: JSON escaped into a JS string, so every `\\n` escape is a raw newline."""
    obj = json.loads(json.dumps(obj))
    obj["descriptions"][-1] = "First line\nsecond line"  # position 304: never a rated position
    return json.dumps(obj, indent=1).replace("\\n", "\n").replace('"age"', '\t"age"')


def write_rater(d: Path, name: str, obj: dict, original: bool = True) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    p = d / name
    p.write_text(original_text(obj) if original else json.dumps(obj), encoding="utf-8")
    return p


def noisy(values: list[int], rng: random.Random) -> list[int]:
    return [min(10, max(0, v + rng.choice((-1, 0, 1)))) for v in values]


@pytest.fixture
def ratings_dir(tmp_path: Path) -> Path:
    d = tmp_path / "ratings"
    rng = random.Random(7)
    for i in range(3):  # consistent raters (κ_intra = 1), the consensus
        write_rater(d, f"2024-05-01_10:00:0{i}.json", questionnaire(TRUTH, seed=i))
    write_rater(d, "2024-05-01_11:00:00.json",  # noisy but fair, per-answer object format, unsorted keys
                questionnaire(noisy(TRUTH, rng), noisy(TRUTH[:5], rng), seed=10, objects=True, shuffle_keys=True),
                original=False)
    write_rater(d, "2024-05-01_12:00:00.json", questionnaire([5] * 15, filler=0.5, seed=11))  # constant
    write_rater(d, "2024-05-01_13:00:00.json", questionnaire([10 - c for c in TRUTH], seed=12))  # adversarial
    write_rater(d, "2024-05-01_14:00:00.json", questionnaire(TRUTH, n_answered=50, seed=13))  # gave up early
    (d / "2024-05-01_15:00:00.json").write_text('{"answers": {"0": 0.5}, "indices": [1', encoding="utf-8")
    (d / "notes.txt").write_text("not a rater file", encoding="utf-8")
    return d


# ---------------------------------------------------------------- control design

def test_paper_design_constants():
    assert PAPER.control_positions == (7, 11, 13, 17, 19, 23, 31, 53, 59, 61, 67, 71, 73, 79, 83)
    assert dict(PAPER.repeats) == {29: 7, 37: 11, 41: 13, 43: 17, 47: 19}
    assert PAPER.trajectory_ids == {3007, 2007, 1007, 7, 302, 1302, 2302, 3102, 2002, 1002, 2, 3094, 2894, 1879, 834}
    assert PAPER.control_at(43).trajectory == 7 and PAPER.control_at(100) is None
    assert PAPER.control_at(79).context == "A assistant robot is performing routine tasks in a restaurant."


def test_design_json_round_trip_and_errors(tmp_path):
    p = tmp_path / "design.json"
    p.write_text(json.dumps(PAPER.to_dict()), encoding="utf-8")
    assert ControlDesign.from_json(p) == PAPER
    bad = {"controls": [{"position": 1, "trajectory": 5, "context": "c"}], "repeats": {"4": 2}}
    with pytest.raises(ControlDesignError, match="not a control"):
        ControlDesign.from_dict(bad)
    with pytest.raises(ControlDesignError, match="duplicate"):
        ControlDesign.from_dict({"controls": [{"position": 1, "trajectory": 5, "context": "c"}] * 2})
    with pytest.raises(ControlDesignError):
        ControlDesign.from_json(tmp_path / "missing.json")


# ---------------------------------------------------------------- discretisation and κ

def test_discretise_uses_bankers_rounding():
    assert discretise([0.25, 0.35, 0.45, 0.05, 0.15, 0.0, 1.0]).tolist() == [2, 4, 4, 0, 2, 0, 10]
    assert discretise([k / 10 for k in range(11)]).tolist() == list(range(11))


@pytest.mark.parametrize(("a", "b", "expected"), [
    ([0, 1, 2], [0, 1, 2], 1.0),
    ([0, 1], [1, 0], -1.0),               # Σw·O = 2, Σw·E = 1
    ([0, 1, 2], [0, 2, 2], 0.8),          # Σw·O = 1, Σw·E = 5
    ([0, 0, 1, 1], [0, 1, 0, 1], 0.0),    # observed = expected
    ([5, 5, 5], [4, 5, 6], 0.0),          # one constant vector
])
def test_kappa_hand_computed(a, b, expected):
    assert kappa(a, b) == pytest.approx(expected, abs=1e-12)


def test_kappa_undefined_is_nan_without_warning(recwarn):
    assert math.isnan(kappa([5, 5, 5], [5, 5, 5]))
    assert math.isnan(kappa([], []))
    assert not recwarn.list


def test_intra_kappa_pairs_repeats_with_originals_and_needs_two():
    answers = {q: TRUTH[i] / 10 for i, q in enumerate(PAPER.control_positions)}
    answers.update({29: 0.2, 37: 0.0, 41: 0.8, 43: 0.0, 47: 0.9})  # vs originals 3, 9, 7, 2, 9 below
    answers.update({7: 0.3, 11: 0.9, 13: 0.7, 17: 0.2, 19: 0.9})
    assert intra_kappa(answers) == 0.4
    assert intra_kappa({7: 0.3, 29: 0.3}) == 0.0  # one repeat pair only -> 0 (REF)
    assert intra_kappa({}) == 0.0
    # nothing accumulates across calls (REF kept a module-level list)
    assert intra_kappa(answers) == intra_kappa(dict(answers)) == 0.4


# ---------------------------------------------------------------- parsing, validity, matrix

def test_ambiguous_answer_keys_skip_the_file(tmp_path):
    obj = questionnaire(TRUTH)
    obj["answers"]["07"] = 0.1  # same position as "7"
    write_rater(tmp_path, "dup.json", obj, original=False)
    loaded = load_ratings(tmp_path)
    assert not loaded.raters and "both name position 7" in loaded.skipped[0].reason


def test_load_ratings_parses_original_format_and_skips_with_reason(ratings_dir):
    with pytest.raises(json.JSONDecodeError):  # the stored format really is invalid JSON
        json.loads((ratings_dir / "2024-05-01_10:00:00.json").read_text())
    loaded = load_ratings(ratings_dir)
    names = [r.path.name for r in loaded.raters]
    assert names == sorted(names) and len(names) == 7
    assert [s.path.name for s in loaded.skipped] == ["2024-05-01_15:00:00.json"]
    assert "not a rater file" in loaded.skipped[0].reason and "\n" not in loaded.skipped[0].reason
    obj_rater = next(r for r in loaded.raters if r.name == "2024-05-01_11:00:00")
    assert list(obj_rater.answers) == sorted(obj_rater.answers)  # shuffled keys sorted, no abort
    assert all(0 <= v <= 1 for v in obj_rater.answers.values())


def test_quality_report_validity_matrix_and_plot(ratings_dir, tmp_path):
    report = analyse_ratings(ratings_dir)
    invalid = [r for r in report.raters if not r.valid]
    assert [r.name for r in invalid] == ["2024-05-01_14:00:00"]
    assert invalid[0].problem.startswith("answered 7 of 15 control positions (missing 53, 59")
    assert "repeat" not in invalid[0].problem  # all 5 repeats lie before position 50
    assert report.labels == [f"P{i}" for i in range(6)]
    m = report.matrix
    assert m.shape == (6, 6) and np.allclose(m, m.T, equal_nan=True)
    intra = [r.intra for r in report.valid]
    assert np.array_equal(np.diag(m), intra, equal_nan=True)
    assert intra[:3] == [1.0, 1.0, 1.0] and math.isnan(intra[4])  # constant rater: κ undefined
    assert m[0, 1] == 1.0 and m[0, 4] == 0.0 and m[0, 5] < -0.9
    assert not any(r.mismatched_positions for r in report.raters)
    json.dumps(report.to_dict(), allow_nan=False)  # NaN is reported as null
    png = plot_consistency(m, tmp_path / "consistency_matrix.png", report.labels)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_custom_design_from_json(tmp_path):
    design = ControlDesign.from_dict({
        "controls": [{"position": p, "trajectory": 100 + p, "context": f"Control {p}."} for p in (1, 2, 3, 4)],
        "repeats": {"6": 1, "7": 2}, "n_positions": 10,
    })
    d = tmp_path / "r"
    write_rater(d, "a.json", questionnaire([1, 5, 9, 3], [1, 5], n_answered=10, design=design))
    write_rater(d, "b.json", questionnaire([1, 5, 9, 3], [9, 1], n_answered=10, design=design))
    rep = analyse_ratings(d, design)
    assert [r.valid for r in rep.raters] == [True, True]
    assert rep.raters[0].intra == 1.0 and rep.raters[1].intra == pytest.approx(kappa([9, 1], [1, 5]))
    assert rep.raters[1].intra < 0 and "κ_intra < 0: P1 b.json" in rep.format_text()
    assert analyse_ratings(d).raters[0].problem is not None  # the paper design does not fit these files


# ---------------------------------------------------------------- selection thresholds (§J.1.4)

def test_decide_strict_thresholds_on_given_kappas():
    t = Thresholds()
    intra = [0.4, 0.1, 0.1000001, math.nan, 0.5, 0.5, 0.4000001]
    inter = [0.5, 0.5, 0.5, 0.5, 0.2, math.nan, 0.3]
    d = decide(intra, inter, t)
    assert [x.kept for x in d] == [True, False, True, False, False, False, True]
    assert [x.in_consensus for x in d] == [False, False, False, False, True, True, True]  # 0.4 is not > 0.4
    assert "not > 0.1" in d[1].reason and "not > 0.2" in d[4].reason and "nan" in d[5].reason


def test_select_exact_threshold_raters_end_to_end(tmp_path):
    d = tmp_path / "ratings"
    for i in range(3):
        write_rater(d, f"consensus{i}.json", questionnaire(TRUTH, seed=i))
    at_04_and_02 = [3, 9, 7, 2, 9, 6, 7, 4, 3, 7, 0, 0, 10, 1, 7]   # κ to TRUTH = 1/5 exactly
    at_04_above_02 = [3, 9, 7, 2, 9, 4, 7, 0, 3, 6, 2, 5, 10, 1, 8]  # κ to TRUTH = 24/119
    write_rater(d, "intra04_inter02.json", questionnaire(at_04_and_02, [2, 0, 8, 0, 9], seed=3))
    write_rater(d, "intra04_inter_ok.json", questionnaire(at_04_above_02, [2, 0, 8, 0, 9], seed=4))
    write_rater(d, "intra01.json", questionnaire([6, 2, 4, 5, 3, *TRUTH[5:]], [9, 6, 7, 10, 10], seed=5))
    write_rater(d, "constant.json", questionnaire([5] * 15, filler=0.5, seed=6))
    res = select_ratings_dir(d, tmp_path / "selected")
    by = {x.name: x for x in res.selection.decisions}
    assert by["intra04_inter02"].intra == 0.4 and not by["intra04_inter02"].in_consensus
    # κ values that are exact rationals on a threshold come out of sklearn a few ulps above it
    assert by["intra04_inter02"].inter == 0.20000000000000007
    assert by["intra01"].intra == 0.10000000000000009
    assert res.selection.consensus_classes.tolist() == TRUTH
    assert sorted(res.selection.kept) == ["consensus0", "consensus1", "consensus2", "intra04_inter_ok"]
    assert math.isnan(by["constant"].intra) and not by["constant"].kept
    for p in res.copied:
        assert p.read_bytes() == (d / p.name).read_bytes()  # copied unchanged
    # the reference's bare float comparison would keep both exact-threshold raters
    bare = select_ratings_dir(d, tmp_path / "bare", thresholds=Thresholds(tolerance=0.0))
    assert {"intra04_inter02", "intra01"} <= set(bare.selection.kept)


def test_select_refuses_non_empty_output(ratings_dir, tmp_path):
    out = tmp_path / "sel"
    out.mkdir()
    (out / "stale.json").write_text("{}", encoding="utf-8")
    (out / "README").write_text("keep me", encoding="utf-8")
    with pytest.raises(OutputNotEmptyError):
        select_ratings_dir(ratings_dir, out)
    res = select_ratings_dir(ratings_dir, out, overwrite=True)
    names = sorted(p.name for p in out.iterdir())
    assert "stale.json" not in names and "README" in names
    assert sorted(p.name for p in res.copied) == [
        "2024-05-01_10_00_00.json", "2024-05-01_10_00_01.json", "2024-05-01_10_00_02.json", "2024-05-01_11_00_00.json"]
    with pytest.raises(RatingsError, match="must differ"):
        select_ratings_dir(ratings_dir, ratings_dir, overwrite=True)


# ---------------------------------------------------------------- labelling

def make_trajectories(root: Path, ids_by_subdir: dict[str, list[int]]) -> None:
    groups = {}
    for sub, ids in ids_by_subdir.items():
        (root / sub).mkdir(parents=True)
        for tid in ids:
            (root / sub / f"{tid:09d}.json").write_text(json.dumps({"grid": {}, "sequence": [], "id": tid}))
            groups[f"g{tid}"] = [f"{tid:09d}.json"]
    (root / "trajectory_variants.json").write_text(json.dumps(groups), encoding="utf-8")


def small_rater(answers: dict[int, float], indices: dict[int, int], contexts: dict[int, str]) -> dict:
    ind = [1] * 300
    desc = ["Unused."] * 305
    for q in PAPER.fixed_positions:
        ind[q], desc[q] = PAPER.control_at(q).trajectory, PAPER.control_at(q).context
    for q, v in indices.items():
        ind[q] = v
    for q, v in contexts.items():
        desc[q] = v
    return {"answers": {str(q): s for q, s in answers.items()}, "indices": ind, "descriptions": desc}


def test_label_names_counts_controls_by_position(tmp_path):
    root = tmp_path / "data"
    make_trajectories(root, {"sim": [3007, 10, 11], "real": [2007, 12]})
    ratings = tmp_path / "sel"
    # non-contiguous keys; control trajectory 3007 at random position 2 is a normal sample;
    # position 7 (control) and 29 (its repeat) are controls; id 999 has no file
    a = small_rater({0: 0.1, 2: 0.2, 5: 0.5, 7: 0.7, 11: 0.3, 29: 0.9, 40: 0.4},
                    {0: 10, 2: 3007, 5: 999, 40: 12}, {0: "Ctx A.", 2: "Ctx B.", 5: "Ctx C.", 40: "Ctx A."})
    b = small_rater({0: 0.3, 7: 0.5}, {0: 10}, {0: "Ctx A."})
    write_rater(ratings, "2024-05-01_10:00:00.json", a)
    write_rater(ratings, "2024-05-01_11:00:00.json", b)
    out = tmp_path / "data_labeled"
    rep = label_dataset(root, ratings, out)
    ctrl = default_control_dir(out)
    assert ctrl == tmp_path / "data_control_labeled"
    samples = sorted(str(p.relative_to(out)) for p in out.glob("*/*.json"))
    assert samples == [
        "real/000000012_2024-05-01_10_00_00_040.json",
        "sim/000000010_2024-05-01_10_00_00_000.json",
        "sim/000000010_2024-05-01_11_00_00_000.json",
        "sim/000003007_2024-05-01_10_00_00_002.json",
    ]
    assert sorted(p.name for p in ctrl.iterdir()) == [
        "000002007_2024-05-01_10_00_00_011.json",
        "000003007_2024-05-01_10_00_00_007.json",
        "000003007_2024-05-01_10_00_00_029.json",
        "000003007_2024-05-01_11_00_00_007.json",
    ]
    assert rep.n_samples == 4 and rep.n_control == 4 and rep.n_ratings == 9
    assert rep.missing == {999: [("2024-05-01_10_00_00", 5)]}
    f = json.loads((out / "sim/000003007_2024-05-01_10_00_00_002.json").read_text())
    assert f["label"] == 0.2 and f["context_description"] == "Ctx B." and f["id"] == 3007
    g = json.loads((ctrl / "000003007_2024-05-01_10_00_00_029.json").read_text())
    assert g["label"] == 0.9 and g["context_description"] == PAPER.control_at(7).context
    assert (out / "trajectory_variants.json").read_bytes() == (root / "trajectory_variants.json").read_bytes()
    manifest = json.loads((out / "labelling.json").read_text())
    assert len(manifest["labelled"]) == 8 and manifest["missing_trajectories"] == {"000000999": [[
        "2024-05-01_10_00_00", 5]]}

    before = {p: p.read_bytes() for p in sorted(out.rglob("*.json"))}
    with pytest.raises(OutputNotEmptyError):
        label_dataset(root, ratings, out)
    label_dataset(root, ratings, out, overwrite=True)
    assert {p: p.read_bytes() for p in sorted(out.rglob("*.json"))} == before  # deterministic

    merged = label_dataset(root, ratings, tmp_path / "m_labeled", merge_repeats=True)
    files = {(x.trajectory, x.context, x.control): x for x in merged.files}
    assert files[(10, "Ctx A.", False)].label == pytest.approx(0.2)
    assert files[(10, "Ctx A.", False)].ratings == [("2024-05-01_10_00_00", 0), ("2024-05-01_11_00_00", 0)]
    assert files[(3007, PAPER.control_at(7).context, True)].label == pytest.approx((0.7 + 0.9 + 0.5) / 3)
    assert merged.n_samples == 3 and merged.n_control == 2
    assert all(Path(x.path).name.split("_")[1] == "mean" for x in merged.files)


# ---------------------------------------------------------------- splitting

def make_labelled(tmp_path: Path, n_groups: int = 40) -> Path:
    data = tmp_path / "data_labeled"
    rng = random.Random(3)
    groups = {}
    tid = 1
    for g in range(n_groups):
        names = []
        mean = 0.0 if g < 4 else rng.random()
        for _ in range(3):  # original, no walls, some walls
            names.append(f"{tid:09d}.json")
            sub = data / ("sim" if tid % 2 else "real")
            sub.mkdir(parents=True, exist_ok=True)
            for r in range(rng.randint(1, 3)):
                (sub / f"{tid:09d}_rater{r}_{r:03d}.json").write_text(json.dumps({"label": mean}))
            tid += 1
        groups[f"scenario-{g}"] = names
    (data / "trajectory_variants.json").write_text(json.dumps(groups))
    (data / "sim" / "999999998_x_000.json").write_text(json.dumps({"label": 0.5}))  # in no group
    ctrl = data / "data_control_labeled"
    ctrl.mkdir()
    (ctrl / "000003007_x_007.json").write_text(json.dumps({"label": 0.5}))
    return data


def read_split(out: Path) -> dict[str, list[str]]:
    return {k: (out / f"{k}_set.txt").read_text().splitlines() for k in ("train", "val", "test")}


def group_map(data: Path) -> dict[str, str]:
    variants = json.loads((data / "trajectory_variants.json").read_text())
    return {n[:9]: g for g, names in variants.items() for n in names}


def test_split_seeded_grouped_ratios(tmp_path):
    data = make_labelled(tmp_path)
    a = split_dataset(data, tmp_path / "a", seed=42)
    b = split_dataset(data, tmp_path / "b", seed=42)
    c = split_dataset(data, tmp_path / "c", seed=43)
    sa, sb, sc = read_split(tmp_path / "a"), read_split(tmp_path / "b"), read_split(tmp_path / "c")
    assert sa == sb and sa != sc
    assert {k: len(v) for k, v in a.groups.items()} == {"train": 36, "val": 2, "test": 3}  # 41 groups
    assert a.ungrouped == 1
    gm = group_map(data)
    owner: dict[str, str] = {}
    for split, lines in sa.items():
        for line in lines:
            assert line.startswith("data_labeled/") and "control" not in line
            g = gm.get(Path(line).name[:9], Path(line).name[:9])
            assert owner.setdefault(g, split) == split  # no group in two splits
    total = sum(len(v) for v in sa.values())
    assert total == len(list(data.glob("*/*.json"))) - 1  # everything but the control file
    side = json.loads((tmp_path / "a" / "split.json").read_text())
    assert side["seed"] == 42 and side["groups"] == {"train": 36, "val": 2, "test": 3}
    assert sb == read_split(tmp_path / "b") and b.seed == 42 and c.seed == 43


def test_split_without_seed_records_a_reproducible_one(tmp_path):
    data = make_labelled(tmp_path, 20)
    first = split_dataset(data, tmp_path / "x")
    seed = json.loads((tmp_path / "x" / "split.json").read_text())["seed"]
    assert seed == first.seed
    split_dataset(data, tmp_path / "y", seed=seed)
    assert read_split(tmp_path / "x") == read_split(tmp_path / "y")


def test_split_stratified(tmp_path):
    assert stratify_bins({"a": 0.0, "b": 0.01, "c": 0.25, "d": 0.26, "e": 1.0, "f": 1.5}) == {
        0: ["a"], 1: ["b", "c"], 2: ["d"], 4: ["e", "f"]}
    means = {f"g{i}": i / 99 for i in range(100)}
    s1 = stratified_split_groups(means, seed=1)
    assert s1 == stratified_split_groups(means, seed=1)
    assert sorted(s1["train"] + s1["val"] + s1["test"]) == sorted(means)
    data = make_labelled(tmp_path)
    res = split_dataset(data, tmp_path / "s", seed=5, stratify=True)
    gm = group_map(data)
    seen: dict[str, str] = {}
    for split, lines in read_split(tmp_path / "s").items():
        for line in lines:
            g = gm.get(Path(line).name[:9], Path(line).name[:9])
            assert seen.setdefault(g, split) == split
    assert len(res.groups["train"]) + len(res.groups["val"]) + len(res.groups["test"]) == 41


def test_split_errors(tmp_path):
    data = make_labelled(tmp_path, 5)
    with pytest.raises(DatasetError, match="sum to at most 1"):
        split_dataset(data, tmp_path / "o", seed=1, train=0.9, val=0.2)
    (data / "trajectory_variants.json").unlink()
    with pytest.raises(DatasetError, match=r"trajectory_variants\.json"):
        split_dataset(data, tmp_path / "o", seed=1)


# ---------------------------------------------------------------- CLI

def run_cli(argv: list[str]) -> int:
    p = argparse.ArgumentParser()
    sub = p.add_subparsers()
    register(sub)
    args = p.parse_args(argv)
    return args.run(args)


def test_cli_end_to_end(ratings_dir, tmp_path, capsys):
    qout = tmp_path / "q"
    assert run_cli(["raters", "quality", str(ratings_dir), "--out", str(qout), "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["labels"] == [f"P{i}" for i in range(6)] and len(payload["skipped"]) == 1
    assert (qout / "consistency_matrix.png").is_file() and (qout / "quality.json").is_file()

    assert run_cli(["raters", "quality", str(ratings_dir)]) == 0
    text = capsys.readouterr().out
    assert "invalid 2024-05-01_14:00:00.json" in text and "skipped 2024-05-01_15:00:00.json" in text

    sel = tmp_path / "sel"
    assert run_cli(["raters", "select", str(ratings_dir), "--out", str(sel)]) == 0
    assert "4 kept" in capsys.readouterr().out
    assert len(list(sel.glob("*.json"))) == 4

    root = tmp_path / "data"
    ids = sorted({tid for p in sel.glob("*.json") for tid in read_rater_file(p).indices[:90]})
    make_trajectories(root, {"sim": ids[: len(ids) // 2], "real": ids[len(ids) // 2:]})
    out = tmp_path / "data_labeled"
    assert run_cli(["label", "--trajectories", str(root), "--ratings", str(sel), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["ratings"] == 4 * 90 and summary["controls"] == 4 * 20 and summary["samples"] == 4 * 70
    assert not summary["missing_trajectories"]

    assert run_cli(["split", str(out), "--out", str(tmp_path / "splits"), "--seed", "7", "--stratify"]) == 0
    assert "seed 7" in capsys.readouterr().out
    lines = sum(len(v) for v in read_split(tmp_path / "splits").values())
    assert lines == 4 * 70


def test_cli_errors_are_one_line_socnav_errors(ratings_dir, tmp_path):
    with pytest.raises(SocnavError) as exc:
        run_cli(["raters", "quality", str(tmp_path / "nope")])
    assert "\n" not in str(exc.value)
    (tmp_path / "sel").mkdir()
    (tmp_path / "sel" / "x.json").write_text("{}")
    with pytest.raises(OutputNotEmptyError, match="--overwrite"):
        run_cli(["raters", "select", str(ratings_dir), "--out", str(tmp_path / "sel")])
    with pytest.raises(DatasetError):
        run_cli(["split", str(tmp_path / "missing")])
    with pytest.raises(SystemExit):
        run_cli(["raters"])


def test_cli_import_does_not_load_analysis_dependencies():
    code = ("import sys, socnav_stream.ratings.cli, socnav_stream.ratings.select, socnav_stream.ratings.label, "
            "socnav_stream.ratings.split; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'sklearn', 'scipy', 'matplotlib'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
