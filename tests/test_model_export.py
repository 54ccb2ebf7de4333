"""SN26-GRU module, ONNX export with verification, and reference-checkpoint import (needs torch + onnx)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from numpy_gru import sn26_forward  # noqa: E402

from socnav_stream.cli import main  # noqa: E402
from socnav_stream.sn26.metadata import PREFIX, ModelError, ModelInfo  # noqa: E402
from socnav_stream.training.checkpoint import build_module, load_checkpoint  # noqa: E402
from socnav_stream.training.model import SN26GRU, Architecture  # noqa: E402
from socnav_stream.training.onnx_export import build_model, content_id, export, set_model_id, verify  # noqa: E402

SMALL = Architecture(hidden_size=16, num_layers=2, linear_layers=(8,))
REF_KEYS = [
    *(f"layer.{w}_l{k}" for k in range(4) for w in ("weight_ih", "weight_hh", "bias_ih", "bias_hh")),
    "fc.weight", "fc.bias", "fc_layers.0.weight", "fc_layers.0.bias", "fc_layers.2.weight", "fc_layers.2.bias",
]


def _module(arch: Architecture = SMALL, seed: int = 0) -> SN26GRU:
    torch.manual_seed(seed)
    m = SN26GRU(arch)
    m.eval()
    return m


def _state(m: SN26GRU) -> dict[str, np.ndarray]:
    return {k: v.detach().numpy() for k, v in m.state_dict().items()}


def test_reference_state_dict_layout_round_trips_strictly():
    m = _module(Architecture())
    keys = list(m.state_dict())
    assert keys == REF_KEYS  # §C.3, including the duplicated final Linear
    sd = m.state_dict()
    assert sd["fc.weight"].data_ptr() == sd["fc_layers.2.weight"].data_ptr()
    assert tuple(sd["layer.weight_ih_l0"].shape) == (768, 47)
    assert tuple(sd["fc_layers.0.weight"].shape) == (256, 266)
    SN26GRU(Architecture()).load_state_dict(sd, strict=True)


def test_numpy_gru_matches_torch():
    m = _module(Architecture(hidden_size=32, num_layers=3, linear_layers=(16,)), seed=3)
    x = np.random.default_rng(0).uniform(-1, 1, (50, 47)).astype(np.float32)
    with torch.no_grad():
        want = float(m(torch.from_numpy(x[None]), torch.tensor([50]))[0])
    got = sn26_forward(_state(m), x, num_layers=3, linear_layers=1)
    assert abs(got - want) <= 1e-6


def test_last_valid_step_and_context_concat():
    m = _module()
    x = np.random.default_rng(1).uniform(-1, 1, (2, 20, 47)).astype(np.float32)
    with torch.no_grad():
        full = m(torch.from_numpy(x), torch.tensor([20, 7]))
        short = m(torch.from_numpy(x[1:, :7]), torch.tensor([7]))
    assert abs(float(full[1]) - float(short[0])) < 1e-6  # padding after the last step is ignored


def test_export_verifies_and_records_metadata(tmp_path):
    m = _module()
    info = ModelInfo(training_data="random weights (test)", architecture=SMALL.as_dict())
    out = tmp_path / "m.onnx"
    mid, report = export(_state(m), SMALL, info, out, m)
    assert out.is_file() and mid.startswith("sn26-gru-")
    assert set(report) >= {f"length {n}" for n in (1, 2, 37, 600, 3000)}
    assert max(report.values()) <= 1e-5
    proto = onnx.load(out)
    grus = [n for n in proto.graph.node if n.op_type == "GRU"]
    assert len(grus) == 2
    assert all(next(a.i for a in n.attribute if a.name == "linear_before_reset") == 1 for n in grus)
    props = {p.key: p.value for p in proto.metadata_props}
    assert props[PREFIX + "flavour"] == "sn26-gru"
    assert props[PREFIX + "model_id"] == mid == content_id(proto)
    parsed = ModelInfo.from_props(props)
    parsed.check_compatible()
    assert parsed.training_data == "random weights (test)" and not parsed.human_aligned
    # dynamic axes: two different batch and sequence sizes run on the same session
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    for b, t in ((1, 5), (3, 40)):
        y = sess.run(["score"], {"features": np.zeros((b, t, 47), np.float32), "lengths": np.full(b, t, np.int64)})
        assert y[0].shape == (b,)


def test_model_id_is_content_hash():
    m = _module()
    a = build_model(_state(m), SMALL, ModelInfo(training_data="x"))
    b = build_model(_state(m), SMALL, ModelInfo(training_data="x"))
    c = build_model(_state(_module(seed=1)), SMALL, ModelInfo(training_data="x"))
    assert set_model_id(a) == set_model_id(b) != set_model_id(c)


def test_verify_refuses_linear_before_reset_zero():
    m = _module()
    proto = build_model(_state(m), SMALL, ModelInfo(training_data="x"))
    for node in proto.graph.node:
        if node.op_type == "GRU":
            for a in node.attribute:
                if a.name == "linear_before_reset":
                    a.i = 0
    with pytest.raises(ModelError, match="linear_before_reset=0"):
        verify(proto.SerializeToString(), m, SMALL)


def test_export_refuses_mismatch_and_writes_nothing(tmp_path):
    m = _module()
    state = _state(m)
    # swap the r and z gate blocks, as an exporter that forgot the reordering would
    w = state["layer.weight_ih_l0"].copy()
    h = SMALL.hidden_size
    state["layer.weight_ih_l0"] = np.concatenate([w[h:2 * h], w[:h], w[2 * h:]])
    out = tmp_path / "bad.onnx"
    with pytest.raises(ModelError, match="differs from torch"):
        export(state, SMALL, ModelInfo(training_data="x"), out, m)
    assert not out.exists() and not list(tmp_path.iterdir())


def _ref_checkpoint(path: Path, m: SN26GRU, **keys) -> None:
    ckpt = {"epoch": 3, "model_state_dict": m.state_dict(), "optimizer_state_dict": {}, "loss": 0.05,
            "train_loss": 0.04, **keys}
    torch.save(ckpt, path)


def test_import_reference_checkpoint_layout(tmp_path, capsys):
    m = _module()
    src = tmp_path / "ALL_rm_rf_try_GRU_mse_4_1e-05_256.pytorch"
    _ref_checkpoint(src, m, rnn_type="GRU", input_size=47, hidden_size=16, num_layers=2, linear_layers=[8],
                    frame_threshold=0.1, activation="sigmoid", context_features=10)
    out = tmp_path / "ref.onnx"
    assert main(["import-checkpoint", str(src), "--out", str(out), "--training-data", "human ratings (test)"]) == 0
    assert "verified against torch" in capsys.readouterr().out
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    x = np.random.default_rng(2).uniform(-1, 1, (1, 33, 47)).astype(np.float32)
    got = sess.run(["score"], {"features": x, "lengths": np.array([33], np.int64)})[0][0]
    with torch.no_grad():
        want = float(m(torch.from_numpy(x), torch.tensor([33]))[0])
    assert abs(got - want) <= 1e-5
    info = ModelInfo.from_props(dict(sess.get_modelmeta().custom_metadata_map))
    assert info.human_aligned and "imported from" in info.source


def test_import_applies_reference_loader_defaults(tmp_path):
    m = _module(Architecture(hidden_size=16, num_layers=2, linear_layers=(8,), activation="linear"))
    src = tmp_path / "old.pytorch"
    _ref_checkpoint(src, m, input_size=47, hidden_size=16, num_layers=2)  # no activation, layers, context...
    ckpt = load_checkpoint(src)
    assert ckpt.arch.activation == "linear"  # the reference loader's default
    assert ckpt.arch.linear_layers == (8,) and ckpt.arch.context_features == 10  # inferred from weights
    assert ckpt.frame_threshold == 0.1
    assert any("activation" in n for n in ckpt.notes)


def test_import_bare_state_dict_and_fc_alias(tmp_path):
    m = _module()
    sd = {k: v.clone() for k, v in m.state_dict().items()}
    del sd["fc_layers.2.weight"], sd["fc_layers.2.bias"]  # only the alias left
    src = tmp_path / "bare.pt"
    torch.save(sd, src)
    ckpt = load_checkpoint(src)
    module = build_module(ckpt)
    x = torch.rand(1, 9, 47)
    with torch.no_grad():
        assert torch.allclose(module(x, torch.tensor([9])), m(x, torch.tensor([9])), atol=1e-7)
    assert any("alias" in n for n in ckpt.notes)


def test_differing_duplicates_use_fc_layers(tmp_path):
    m = _module()
    sd = {k: v.clone() for k, v in m.state_dict().items()}
    sd["fc.weight"] = sd["fc.weight"] + 1.0
    src = tmp_path / "dup.pt"
    torch.save(sd, src)
    ckpt = load_checkpoint(src)
    assert np.array_equal(ckpt.state["fc.weight"], m.state_dict()["fc_layers.2.weight"].numpy())
    assert any("differs" in n for n in ckpt.notes)


@pytest.mark.parametrize("mutate, message", [
    (lambda sd: sd.pop("layer.weight_hh_l1"), "missing keys: layer.weight_hh_l1"),
    (lambda sd: sd.__setitem__("extra.weight", torch.zeros(2)), "unexpected keys: extra.weight"),
    (lambda sd: sd.pop("layer.weight_ih_l0"), "not an SN26-GRU"),
])
def test_broken_checkpoints_are_clear_errors(tmp_path, mutate, message):
    sd = {k: v.clone() for k, v in _module().state_dict().items()}
    mutate(sd)
    src = tmp_path / "broken.pt"
    torch.save(sd, src)
    with pytest.raises(ModelError, match=message):
        build_module(load_checkpoint(src))


def test_wrong_input_width_and_garbage_file(tmp_path):
    torch.manual_seed(0)
    gru = torch.nn.GRU(40, 16, 2, batch_first=True)
    sd = {f"layer.{k}": v for k, v in gru.state_dict().items()}
    sd.update({"fc.weight": torch.zeros(1, 26), "fc.bias": torch.zeros(1)})
    src = tmp_path / "w40.pt"
    torch.save(sd, src)
    with pytest.raises(ModelError, match="input width 40"):
        load_checkpoint(src)
    junk = tmp_path / "junk.pytorch"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ModelError, match="cannot load"):
        load_checkpoint(junk)
    assert main(["import-checkpoint", str(junk), "--out", str(tmp_path / "x.onnx")]) == 1
