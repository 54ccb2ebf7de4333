"""ONNX export of the SN26-GRU, built op by op from the weights, then verified against torch.

Why not `torch.onnx.export`: since torch 2.9 its default (dynamo) path has emitted GRUs with
`linear_before_reset=0`, silently wrong for torch semantics, and the legacy path is deprecated. Building
the graph directly is short and leaves nothing to chance: torch gate order [r|z|n] is reordered to
ONNX [z|r|h], every GRU gets `linear_before_reset=1`, batch and sequence axes are symbolic, and
`lengths` drives each GRU's `sequence_lens` so the top layer's `Y_h` is the last valid step.

Nothing is written until the model has been checked against the torch module: GRU attributes, output
equality (≤ 1e-5) for lengths 1, 2, 37, 600, 3000 and a padded mixed-length batch, and dynamic shapes.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from socnav_stream.sn26.metadata import PREFIX, ModelError, ModelInfo
from socnav_stream.training.model import Architecture

OPSET = 17
VERIFY_LENGTHS = (1, 2, 37, 600, 3000)
TOLERANCE = 1e-5


def _zrh(w: np.ndarray, h: int) -> np.ndarray:
    """torch [r|z|n] → ONNX [z|r|h] along axis 0."""
    return np.concatenate([w[h:2 * h], w[:h], w[2 * h:3 * h]], axis=0)


def build_model(state: Mapping[str, np.ndarray], arch: Architecture, info: ModelInfo) -> onnx.ModelProto:
    """An ONNX graph equivalent to `SN26GRU.forward(features, lengths)`, with metadata (no model id yet)."""
    H = arch.hidden_size
    inits: list[onnx.TensorProto] = []
    nodes: list[onnx.NodeProto] = []

    def const(name: str, array: np.ndarray) -> str:
        inits.append(numpy_helper.from_array(np.ascontiguousarray(array), name))
        return name

    nodes.append(helper.make_node("Transpose", ["features"], ["x_tbf"], perm=[1, 0, 2]))
    nodes.append(helper.make_node("Cast", ["lengths"], ["seq_lens"], to=TensorProto.INT32))
    x = "x_tbf"
    for k in range(arch.num_layers):
        w = _zrh(np.asarray(state[f"layer.weight_ih_l{k}"], np.float32), H)[None]
        r = _zrh(np.asarray(state[f"layer.weight_hh_l{k}"], np.float32), H)[None]
        b = np.concatenate([_zrh(np.asarray(state[f"layer.bias_ih_l{k}"], np.float32), H),
                            _zrh(np.asarray(state[f"layer.bias_hh_l{k}"], np.float32), H)])[None]
        nodes.append(helper.make_node(
            "GRU", [x, const(f"W{k}", w), const(f"R{k}", r), const(f"B{k}", b), "seq_lens"],
            [f"Y{k}", f"Yh{k}"], name=f"gru{k}", hidden_size=H, linear_before_reset=1,
        ))
        if k < arch.num_layers - 1:
            nodes.append(helper.make_node("Squeeze", [f"Y{k}", const(f"ax1_{k}", np.array([1], np.int64))],
                                          [f"X{k + 1}"]))
            x = f"X{k + 1}"
    nodes.append(helper.make_node("Squeeze", [f"Yh{arch.num_layers - 1}", const("ax0", np.array([0], np.int64))],
                                  ["last"]))
    h = "last"
    if arch.context_features:
        c = arch.context_features
        nodes.append(helper.make_node(
            "Slice", ["features", const("ctx_start", np.array([0, arch.input_size - c], np.int64)),
                      const("ctx_end", np.array([1, arch.input_size], np.int64)),
                      const("ctx_axes", np.array([1, 2], np.int64))], ["ctx3"]))
        nodes.append(helper.make_node("Squeeze", ["ctx3", const("ax1c", np.array([1], np.int64))], ["ctx"]))
        nodes.append(helper.make_node("Concat", ["last", "ctx"], ["joined"], axis=1))
        h = "joined"
    prefix = "fc_layers" if arch.linear_layers else "fc"
    linear_ids = [2 * i for i in range(len(arch.linear_layers) + 1)] if arch.linear_layers else [None]
    for n, idx in enumerate(linear_ids):
        key = f"{prefix}.{idx}" if idx is not None else prefix
        out = f"lin{n}"
        nodes.append(helper.make_node(
            "Gemm", [h, const(f"{key}.weight", np.asarray(state[f"{key}.weight"], np.float32)),
                     const(f"{key}.bias", np.asarray(state[f"{key}.bias"], np.float32))], [out], transB=1))
        h = out
        if n < len(linear_ids) - 1:
            nodes.append(helper.make_node("LeakyRelu", [h], [f"act{n}"], alpha=0.01))
            h = f"act{n}"
    nodes.append(helper.make_node("Squeeze", [h, const("ax_last", np.array([1], np.int64))], ["raw_score"]))
    if arch.activation == "sigmoid":
        nodes.append(helper.make_node("Sigmoid", ["raw_score"], ["score"]))
    elif arch.activation == "tanh":
        nodes.append(helper.make_node("Tanh", ["raw_score"], ["tanh_score"]))
        nodes.append(helper.make_node("Add", ["tanh_score", const("one", np.array(1.0, np.float32))], ["t1"]))
        nodes.append(helper.make_node("Mul", ["t1", const("half", np.array(0.5, np.float32))], ["score"]))
    else:
        nodes.append(helper.make_node("Identity", ["raw_score"], ["score"]))

    graph = helper.make_graph(
        nodes, "sn26_gru",
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["batch", "steps", arch.input_size]),
         helper.make_tensor_value_info("lengths", TensorProto.INT64, ["batch"])],
        [helper.make_tensor_value_info("score", TensorProto.FLOAT, ["batch"])],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="socnav-stream", ir_version=8)
    model.doc_string = "SN26-GRU social navigation metric. training data: " + info.training_data
    for key, value in info.to_props().items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=key, value=value))
    onnx.checker.check_model(model)
    return model


def content_id(model: onnx.ModelProto) -> str:
    """Stable id from the graph, weights and metadata (the id entry itself excluded)."""
    clone = onnx.ModelProto()
    clone.CopyFrom(model)
    keep = [p for p in clone.metadata_props if p.key != PREFIX + "model_id"]
    del clone.metadata_props[:]
    clone.metadata_props.extend(keep)
    digest = hashlib.sha256(clone.SerializeToString(deterministic=True)).hexdigest()
    return f"sn26-gru-{digest[:12]}"


def set_model_id(model: onnx.ModelProto) -> str:
    mid = content_id(model)
    keep = [p for p in model.metadata_props if p.key != PREFIX + "model_id"]
    del model.metadata_props[:]
    model.metadata_props.extend(keep)
    model.metadata_props.append(onnx.StringStringEntryProto(key=PREFIX + "model_id", value=mid))
    return mid


def verify(model_bytes: bytes, module: object, arch: Architecture, seed: int = 0) -> dict[str, float]:
    """Compare onnxruntime against the torch module; raise ModelError on any mismatch."""
    import onnxruntime as ort
    import torch

    proto = onnx.load_from_string(model_bytes)
    for node in proto.graph.node:
        if node.op_type == "GRU":
            lbr = next((a.i for a in node.attribute if a.name == "linear_before_reset"), 0)
            if lbr != 1:
                raise ModelError(f"GRU node {node.name!r} has linear_before_reset={lbr} (must be 1)")
    dims = [[d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim] for i in proto.graph.input]
    if dims[0][:2] != ["batch", "steps"] or dims[1] != ["batch"]:
        raise ModelError(f"model inputs are not dynamic in batch and steps: {dims}")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 2
    sess = ort.InferenceSession(model_bytes, opts, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(seed)
    module.eval()  # type: ignore[attr-defined]
    report: dict[str, float] = {}

    def check(name: str, x: np.ndarray, lengths: np.ndarray) -> None:
        got = sess.run(["score"], {"features": x, "lengths": lengths})[0]
        with torch.no_grad():
            want = module(torch.from_numpy(x), torch.from_numpy(lengths)).numpy()  # type: ignore[operator]
        err = float(np.max(np.abs(got - want)))
        report[name] = err
        if not np.all(np.isfinite(got)) or err > TOLERANCE:
            raise ModelError(f"ONNX output differs from torch for {name}: max |Δ| = {err:.3g} > {TOLERANCE}")

    for n in VERIFY_LENGTHS:
        x = rng.uniform(-1, 1, (1, n, arch.input_size)).astype(np.float32)
        check(f"length {n}", x, np.array([n], np.int64))
    lens = np.array([5, 37, 600, 1], np.int64)
    x = np.zeros((len(lens), int(lens.max()), arch.input_size), np.float32)
    for b, n in enumerate(lens):
        x[b, :n] = rng.uniform(-1, 1, (n, arch.input_size))
    check("padded batch 5/37/600/1", x, lens)
    # padding must not leak: the same episode alone and padded must agree
    alone = sess.run(["score"], {"features": x[1:2, :37], "lengths": lens[1:2]})[0]
    padded = sess.run(["score"], {"features": x, "lengths": lens})[0][1]
    if abs(float(alone[0]) - float(padded)) > TOLERANCE:
        raise ModelError("padding changes the score of a shorter episode")
    return report


def export(state: Mapping[str, np.ndarray], arch: Architecture, info: ModelInfo, out: str | os.PathLike[str],
           module: object) -> tuple[str, dict[str, float]]:
    """Build, verify against `module`, then atomically write `out`. Returns (model id, max errors)."""
    model = build_model(state, arch, info)
    mid = set_model_id(model)
    data = model.SerializeToString()
    report = verify(data, module, arch)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=out.name, suffix=".tmp")
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    os.chmod(tmp, 0o644)  # mkstemp makes it private; a model is meant to be read by services
    os.replace(tmp, out)
    return mid, report
