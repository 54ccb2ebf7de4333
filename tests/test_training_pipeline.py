"""The offline model loop end to end on a small synthetic dataset: synth → QC → label → split → train →
export → evaluate → score (torch is used only here, through the `train` extra)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("sklearn")

from socnav_stream.cli import main
from socnav_stream.synth.dataset import LABEL, build_dataset
from socnav_stream.synth.rater import RaterProfile, ideal_score
from socnav_stream.training import transforms
from socnav_stream.training.config import TrainConfig
from socnav_stream.training.train import train

TINY = """
hidden_size = 8
num_layers = 2
linear_layers = [8]
lr = 0.003
max_epochs = 2
batch_size = 16
threads = 1
training_data = "synthetic ratings (tiny CI run), not human"
"""


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    summary = build_dataset(out, 22, raters=7, answers=88, seed=5, workers=2)  # same files as workers=1
    return out, summary


def test_synthetic_dataset_layout_and_qc(dataset):
    out, s = dataset
    assert s.files == 66 and s.raters == 7
    assert 0 < s.selected_raters < 7  # the random and constant raters are rejected by QC
    variants = json.loads((out / "trajectories" / "trajectory_variants.json").read_text())
    assert len(variants) == 22 and all(len(v) == 3 for v in variants.values())
    assert (out / "trajectories" / "sim" / "000003007.json").is_file()  # a control trajectory id
    for name in ("train_set.txt", "val_set.txt", "test_set.txt"):
        assert (out / "trajectories_labeled" / name).read_text().strip()
    card = json.loads((out / "synth.json").read_text())
    assert card["labels"] == LABEL and "not human" in LABEL


def test_rater_is_a_transparent_function():
    good = {"success": 1.0, "success_ever": 1.0, "path_efficiency": 1.0, "human_collision": 0.0,
            "object_collision": 0.0, "wall_collision": 0.0, "intrusion_ratio_B": 0.0, "max_fear": 0.0,
            "mean_speed": 0.7, "min_dist_human": 2.0}
    bad = {**good, "success": 0.0, "success_ever": 0.0, "human_collision": 1.0, "intrusion_ratio_B": 0.5}
    ctx = [50.0] * 10
    assert ideal_score(good, ctx) > 0.7 > 0.2 > ideal_score(bad, ctx)
    careful_ctx = ctx.copy()
    careful_ctx[3] = 100.0  # distance_from_human
    intrusive = {**good, "intrusion_ratio_B": 0.4}
    assert ideal_score(intrusive, careful_ctx) < ideal_score(intrusive, ctx)
    rng = np.random.default_rng(0)
    assert RaterProfile("c", kind="constant").rate(good, ctx, rng) == 0.5


def test_rating_tools_on_the_synthetic_ratings(dataset, tmp_path, capsys):
    out, _ = dataset
    assert main(["raters", "quality", str(out / "ratings"), "--out", str(tmp_path / "q")]) == 0
    assert (tmp_path / "q" / "consistency_matrix.png").stat().st_size > 1000
    assert main(["raters", "select", str(out / "ratings"), "--out", str(tmp_path / "sel")]) == 0
    assert len(list((tmp_path / "sel").glob("*.json"))) == len(list((out / "ratings_selected").glob("*.json")))


def test_train_tiny_reproducibly_then_export_evaluate_score(dataset, tmp_path, capsys):
    out, _ = dataset
    cfg_path = tmp_path / "tiny.toml"
    cfg_path.write_text(TINY)
    cfg = TrainConfig.load(cfg_path)
    split = out / "trajectories_labeled"
    a = train(out, tmp_path / "run-a", cfg, split, quiet=True)
    b = train(out, tmp_path / "run-b", cfg, split, quiet=True)
    assert a.best_val_loss == b.best_val_loss  # same seed, same data, same loss (CPU)
    rows = (tmp_path / "run-a" / "losses.csv").read_text().splitlines()
    assert rows[0].startswith("epoch,train_loss,val_loss") and len(rows) == 3
    for png in ("loss_curve.png", "expected_vs_predicted.png"):
        assert (tmp_path / "run-a" / png).stat().st_size > 1000
    model = tmp_path / "tiny.onnx"
    assert main(["export-onnx", str(a.checkpoint), "--out", str(model)]) == 0
    report = tmp_path / "eval"
    files = sorted((out / "trajectories" / "sim").glob("*.json"))
    (tmp_path / "fam_a.txt").write_text("".join(f"{p}\n" for p in files[:6]))
    (tmp_path / "fam_b.txt").write_text("".join(f"{p}\n" for p in files[6:12]))
    qual = tmp_path / "qual.yaml"
    qual.write_text("FILES: [fam_a.txt, fam_b.txt]\nNAMES: ['0.4 m/s', '0.8 m/s']\nCOLORS: [green, orange]\n"
                    "CONTEXTS: ['A delivery robot is navigating in a museum.', "
                    "'A robot is working with lab samples. The samples contain a deadly virus.', "
                    "'An office assistant robot keeps track of who is in the office today.']\n"
                    "ABBREVIATED_CONTEXTS: [museum, lab, office]\n")
    assert main(["evaluate", "--data", str(split / "test_set.txt"), "--model", str(model), "--out", str(report),
                 "--controls", str(out / "trajectories_control_labeled"), "--qualitative", str(qual),
                 "--context-table", "socnav_stream/data/contexts.csv"]) == 0
    assert (report / "qualitative.png").stat().st_size > 5000
    data = json.loads((report / "report.json").read_text())
    assert data["n"] > 0 and set(data["sn26"]) >= {"mse", "mae", "ccc", "pearson", "spearman", "pearson_p"}
    assert "min_dist_human" in data["metrics"] and data["controls"]["groups"]
    assert data["model"]["training_data"].endswith("not human") and not data["model"]["human_aligned"]
    md = (report / "report.md").read_text()
    assert "not trained on human ratings" in md and "cumulative heading changes" in md
    capsys.readouterr()
    first = next(p for p in (split / "sim").glob("*.json"))
    assert main(["score", str(first), "--model", str(model), "--context-table", "socnav_stream/data/contexts.csv",
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["model_id"] == data["model"]["model_id"]


def test_transforms_follow_the_spec():
    rng = np.random.default_rng(0)
    t = np.arange(6) * 0.1
    m = rng.uniform(-1, 1, (6, 47))
    m[:, 36] = 3.5  # angle threshold >= pi: orientation may be randomised
    mir = transforms.mirror(m, t)
    for col in (1, 2, 4, 5):
        np.testing.assert_allclose(mir[:, col], -m[:, col])
    np.testing.assert_allclose(mir[:, 0], m[:, 0])
    np.testing.assert_allclose(mir[:, 8:], m[:, 8:])  # metrics and context untouched
    rot = transforms.random_orientation(m, t, rng)
    np.testing.assert_allclose(np.hypot(rot[:, 0], rot[:, 1]), np.hypot(m[:, 0], m[:, 1]))
    m2 = m.copy()
    m2[:, 36] = 1.0
    assert transforms.random_orientation(m2, t, rng) is m2  # goal orientation matters: unchanged
    ref = transforms.random_noise(m, t, rng, "reference")
    assert np.all(ref[:, 0] >= m[:, 0]) and np.all(ref[:, 0] - m[:, 0] < 0.1)  # uniform, positive-only
    np.testing.assert_allclose(ref[:, 3], m[:, 3])  # velocities not updated (the reference's bug)
    clean = transforms.random_noise(m, t, rng, "clean")
    assert np.any(clean[:, 0] < m[:, 0])  # zero-mean
    np.testing.assert_allclose(clean[1:, 3], np.diff(clean[:, 0]) / 0.1)  # velocities recomputed
