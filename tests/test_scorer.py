"""The onnxruntime scorer on real models and real files (a small model is exported once per session)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import CONTEXT_CSV, EXAMPLE, MUSEUM

from socnav_stream import load_table, read_trajectory
from socnav_stream.cli import main
from socnav_stream.errors import SocnavError
from socnav_stream.sim import example_trajectory
from socnav_stream.sn26 import ModelError, ModelInfo, Scorer
from socnav_stream.sn26.batching import buckets


@pytest.fixture(scope="module")
def table(shared_data):
    return load_table(CONTEXT_CSV)


def _episode(n=40, start=(0.0, 0.0), goal=(3.0, 0.0)):
    frames = []
    for k in range(n):
        x = start[0] + (goal[0] - start[0]) * k / (n - 1)
        frames.append({
            "timestamp": round(0.1 * k, 3),
            "robot": {"x": x, "y": start[1], "angle": 0.0, "shape": {"type": "circle", "width": 0.5, "length": 0.5}},
            "goal": {"type": "go-to", "human": None, "x": goal[0], "y": goal[1], "angle": 0.0,
                     "pos_threshold": 0.3, "angle_threshold": 3.2},
            "people": [{"id": 1, "x": 1.5, "y": 1.0, "angle": 0.0}], "objects": [],
        })
    return read_trajectory({"sequence": frames, "walls": [], "context_description": MUSEUM})


def test_score_example_with_metadata(small_model, table):
    path, _ = small_model
    scorer = Scorer(path, context_table=table)
    s = scorer.score(read_trajectory(EXAMPLE), MUSEUM, name="ex")
    assert 0.0 < s.value < 1.0
    assert s.model_id == scorer.info.model_id and s.model_id.startswith("sn26-gru-")
    assert s.flavour == "sn26-gru" and s.feature_mode == "reference" and s.steps == 84
    assert s.context.values == table.lookup(MUSEUM) and "table" in s.context.source
    assert s.training_data == "random weights (test)"
    assert s.metrics["steps"] == 84 and "min_dist_human" in s.metrics
    d = s.as_dict()
    json.dumps(d)  # serialisable, no NaN
    assert d["score"] == s.value


def test_score_matches_torch_module(small_model, table):
    torch = pytest.importorskip("torch")
    from socnav_stream.features import compute_features

    path, module = small_model
    traj = read_trajectory(EXAMPLE)
    x = compute_features(traj, table.lookup(MUSEUM))
    with torch.no_grad():
        want = float(module(torch.from_numpy(x[None]), torch.tensor([len(x)]))[0])
    assert abs(Scorer(path, context_table=table).score(traj, MUSEUM).value - want) <= 1e-5


def test_batched_equals_one_by_one(small_model):
    path, _ = small_model
    scorer = Scorer(path)
    trajs = [_episode(n) for n in (12, 40, 41, 45, 90, 200)]
    ctx = [50.0] * 10
    batched = scorer.score_many([(t, ctx) for t in trajs])
    single = [scorer.score(t, ctx).value for t in trajs]
    assert np.allclose([b.value for b in batched], single, atol=1e-6)


def test_bucketing_limits_padding():
    groups = buckets([10, 100, 11, 12, 200, 101, 13], max_batch=3)
    assert sorted(i for g in groups for i in g) == list(range(7))
    assert all(len(g) <= 3 for g in groups)
    lengths = [10, 100, 11, 12, 200, 101, 13]
    assert all(max(lengths[i] for i in g) <= 1.25 * min(lengths[i] for i in g) for g in groups)


def test_one_bad_episode_does_not_spoil_the_batch(small_model, table):
    path, _ = small_model
    scorer = Scorer(path, context_table=table)
    good = _episode()
    on_goal = _episode(start=(3.0, 0.0), goal=(3.0, 0.0))  # starts exactly on the goal: NaN path efficiency
    short = read_trajectory({"sequence": _episode(2).model_dump()["sequence"][:1], "walls": []})
    results = scorer.score_many([(good, None), (on_goal, None), (short, [50] * 10), (good, "no such context")],
                                names=["good", "on-goal", "short", "bad-context"])
    assert results[0].ok and results[0].value is not None
    assert results[1].value is None and "NaN in path_efficiency_ratio" in results[1].error
    assert results[2].value is None and "at least 2" in results[2].error
    assert results[3].value is None and "unknown context 'no such context'" in results[3].error
    with pytest.raises(SocnavError, match="NaN"):
        scorer.score(on_goal)


def test_models_with_wrong_metadata_are_refused(small_model, tmp_path):
    torch = pytest.importorskip("torch")  # noqa: F841
    import onnx

    from socnav_stream.training.model import SN26GRU, Architecture
    from socnav_stream.training.onnx_export import build_model, set_model_id

    arch = Architecture(hidden_size=8, num_layers=1, linear_layers=())
    state = {k: v.detach().numpy() for k, v in SN26GRU(arch).state_dict().items()}
    bad_names = ModelInfo(feature_names=("a",) * 47, training_data="x")
    proto = build_model(state, arch, bad_names)
    set_model_id(proto)
    onnx.save(proto, tmp_path / "names.onnx")
    with pytest.raises(ModelError, match="feature list differs"):
        Scorer(tmp_path / "names.onnx")
    flavour = build_model(state, arch, ModelInfo(flavour="sn26-gnn", training_data="x"))
    set_model_id(flavour)
    onnx.save(flavour, tmp_path / "gnn.onnx")
    with pytest.raises(ModelError, match="flavour 'sn26-gnn'"):
        Scorer(tmp_path / "gnn.onnx")
    plain = build_model(state, arch, ModelInfo(training_data="x"))
    del plain.metadata_props[:]
    onnx.save(plain, tmp_path / "plain.onnx")
    with pytest.raises(ModelError, match="no socnav metadata"):
        Scorer(tmp_path / "plain.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"junk")
    with pytest.raises(ModelError, match="not a loadable ONNX model"):
        Scorer(tmp_path / "junk.onnx")
    with pytest.raises(ModelError, match="no such model file"):
        Scorer(tmp_path / "missing.onnx")


def test_wrong_input_width_is_refused(tmp_path):
    pytest.importorskip("torch")
    import onnx
    from onnx import TensorProto, helper

    info = ModelInfo(training_data="x", model_id="sn26-gru-000000000000")
    graph = helper.make_graph(
        [helper.make_node("ReduceMean", ["features"], ["m"], axes=[1, 2], keepdims=0),
         helper.make_node("Identity", ["m"], ["score"])], "w",
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["batch", "steps", 40]),
         helper.make_tensor_value_info("lengths", TensorProto.INT64, ["batch"])],
        [helper.make_tensor_value_info("score", TensorProto.FLOAT, ["batch"])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], ir_version=8)
    for k, v in info.to_props().items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    onnx.save(model, tmp_path / "w40.onnx")
    with pytest.raises(ModelError, match="input width 40"):
        Scorer(tmp_path / "w40.onnx")


def test_cli_score_table_and_json(small_model, shared_data, capsys):
    path, _ = small_model
    args = ["score", str(EXAMPLE), "--model", str(path), "--context", MUSEUM, "--context-table", str(CONTEXT_CSV)]
    assert main(args) == 0
    out = capsys.readouterr()
    assert "sn26-gru-" in out.out and "random weights (test)" in out.out
    assert "NOT a human-aligned metric" in out.out and "human-aligned" not in out.err  # said once
    assert main([*args, "--json"]) == 0
    row = json.loads(capsys.readouterr().out.splitlines()[0])
    assert row["model_id"].startswith("sn26-gru-") and 0 < row["score"] < 1 and row["steps"] == 84


def test_cli_score_reports_bad_files_and_still_scores_good(small_model, tmp_path, capsys):
    path, _ = small_model
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    good = tmp_path / "good.json"
    good.write_text(json.dumps(example_trajectory()))
    rc = main(["score", str(good), str(bad), "--model", str(path), "--context-values", *["50"] * 10])
    out = capsys.readouterr()
    assert rc == 1
    assert "good.json" in out.out and "invalid JSON" in out.out and "1 of 2 file(s)" in out.err  # each error once


def test_cli_score_in_chunks_prints_what_one_batch_prints(small_model, tmp_path, capsys, monkeypatch):
    # files are read, scored and printed a chunk at a time (bounded memory); the output must not change
    from socnav_stream.cli import _model

    path, _ = small_model
    data = json.dumps(example_trajectory())
    files = []
    for i, text in enumerate([data, "{", data, data.replace('"timestamp": 0.0', '"timestamp": 0.05', 1), "[]"]):
        files.append(tmp_path / f"f{i}.json")
        files[-1].write_text(text)
    outputs = []
    for chunk in (1000, 2, 1):
        monkeypatch.setattr(_model, "SCORE_CHUNK", chunk)
        for mode in ([], ["--json"]):
            rc = main(["score", *map(str, files), "--model", str(path), "--context-values", *["50"] * 10, *mode])
            out = capsys.readouterr()
            outputs.append((rc, out.out, out.err))
    assert all(o == outputs[0] for o in outputs[0::2]) and all(o == outputs[1] for o in outputs[1::2])
    rc, out, err = outputs[1]
    rows = [json.loads(line) for line in out.splitlines()]
    assert rc == 1 and "2 of 5 file(s)" in err
    assert [r["name"] for r in rows] == [str(files[i]) for i in (0, 2, 3, 1, 4)]  # scored ones, then failures
    assert [r["score"] is None for r in rows] == [False, False, False, True, True]


def test_runtime_scoring_never_imports_torch(small_model, shared_data):
    path, _ = small_model
    code = (
        "import sys\n"
        "from socnav_stream.sn26 import Scorer\n"
        "from socnav_stream import read_trajectory\n"
        f"s = Scorer({str(path)!r}).score(read_trajectory({str(EXAMPLE)!r}), [50.0] * 10)\n"
        "assert s.value is not None\n"
        "from socnav_stream.cli import main\n"
        f"main(['score', {str(EXAMPLE)!r}, '--model', {str(path)!r}, '--context-values'] + ['50'] * 10)\n"
        "bad = [m for m in sys.modules if m == 'torch' or m.startswith('torch.')]\n"
        "assert not bad, bad\n"
        "print('no torch')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "no torch" in proc.stdout
