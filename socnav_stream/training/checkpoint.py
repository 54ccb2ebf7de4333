"""Reading SN26-GRU checkpoints: the reference training layout (SN26_SPEC §C.3) or a bare state_dict.

The reference checkpoint is a dict with `model_state_dict` plus architecture keys; its loader defaults
missing keys (rnn_type → GRU, frame_threshold → 0.1, linear_layers → [], activation → linear,
context_features → 0). The final Linear appears twice (`fc.*` and `fc_layers.<last>.*`); the forward
pass uses `fc_layers`, so that copy wins if they ever differ.
"""

from __future__ import annotations

import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from socnav_stream.sn26.metadata import ModelError
from socnav_stream.training.model import Architecture

REF_DEFAULTS = {"rnn_type": "GRU", "frame_threshold": 0.1, "linear_layers": [], "activation": "linear",
                "context_features": 0}


@dataclass
class LoadedCheckpoint:
    state: dict[str, np.ndarray]
    arch: Architecture
    frame_threshold: float
    extra: dict[str, Any]
    notes: list[str]


def _to_numpy(state: dict[str, Any]) -> dict[str, np.ndarray]:
    out = {}
    for k, v in state.items():
        if hasattr(v, "detach"):
            v = v.detach().cpu().numpy()
        out[str(k).removeprefix("module.")] = np.asarray(v, dtype=np.float32)
    return out


def _infer_arch(state: dict[str, np.ndarray], given: dict[str, Any], notes: list[str]) -> Architecture:
    try:
        w0 = state["layer.weight_ih_l0"]
    except KeyError:
        raise ModelError("checkpoint has no 'layer.weight_ih_l0': not an SN26-GRU state_dict") from None
    hidden = int(w0.shape[0] // 3)
    layers = len([k for k in state if re.fullmatch(r"layer\.weight_ih_l\d+", k)])
    lin_idx = sorted(int(m.group(1)) for k in state if (m := re.fullmatch(r"fc_layers\.(\d+)\.weight", k)))
    sizes = [int(state[f"fc_layers.{i}.weight"].shape[0]) for i in lin_idx]
    # the final Linear (1 output) may be present as fc_layers.<last>, or only as its alias fc
    linear = sizes[:-1] if sizes and sizes[-1] == 1 else sizes
    first = state[f"fc_layers.{lin_idx[0]}.weight"] if lin_idx else state.get("fc.weight")
    if first is None:
        raise ModelError("checkpoint has neither 'fc.weight' nor 'fc_layers.*.weight'")
    ctx = int(first.shape[1]) - hidden
    if "linear_layers" in given and list(given["linear_layers"]) != linear:
        raise ModelError(f"checkpoint says linear_layers={given['linear_layers']} but its weights have {linear}")
    arch = Architecture(
        input_size=int(given.get("input_size", w0.shape[1])),
        hidden_size=int(given.get("hidden_size", hidden)),
        num_layers=int(given.get("num_layers", layers)),
        linear_layers=tuple(linear),
        activation=str(given.get("activation", "sigmoid")),
        context_features=int(given.get("context_features", ctx)),
        rnn_type=str(given.get("rnn_type", "GRU")),
    )
    if (arch.input_size, arch.hidden_size, arch.num_layers, arch.context_features) != (
            int(w0.shape[1]), hidden, layers, ctx):
        raise ModelError(f"checkpoint architecture keys disagree with its weights: keys say input {arch.input_size}, "
                         f"hidden {arch.hidden_size}, layers {arch.num_layers}, context {arch.context_features}; "
                         f"weights have {int(w0.shape[1])}, {hidden}, {layers}, {ctx}")
    if arch.input_size != 47:
        raise ModelError(f"input width {arch.input_size} is not the 47 SN26 features")
    return arch


def _reconcile_fc(state: dict[str, np.ndarray], arch: Architecture, notes: list[str]) -> None:
    if not arch.linear_layers:
        return
    last = f"fc_layers.{2 * len(arch.linear_layers)}"
    for part in ("weight", "bias"):
        a, b = state.get(f"fc.{part}"), state.get(f"{last}.{part}")
        if b is None and a is not None:
            state[f"{last}.{part}"] = a
            notes.append(f"{last}.{part} missing; taken from its alias fc.{part}")
        elif a is None and b is not None:
            state[f"fc.{part}"] = b
        elif a is not None and b is not None and not np.array_equal(a, b):
            state[f"fc.{part}"] = b
            notes.append(f"fc.{part} differs from {last}.{part}; using {last}.{part} (what the forward pass uses)")


def load_checkpoint(path: str | os.PathLike[str], *, activation: str | None = None) -> LoadedCheckpoint:
    import torch
    from torch import nn  # noqa: F401  (needed by some pickled checkpoints)

    p = Path(path)
    if not p.is_file():
        raise ModelError(f"{p}: no such checkpoint file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            raw = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch's message is several lines of weights_only advice: keep one clause
        with open(p, "rb") as fh:
            head = fh.read(64).lstrip()
        if head[:1] in (b"{", b"["):
            why = "it is a JSON file (a trajectory or config?), not a torch.save file"
        elif not head.startswith((b"PK\x03\x04", b"\x80")):
            why = "the file is neither a zip archive nor a pickle"
        else:
            lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
            detail = next((ln for ln in lines if "Unpickler error" in ln), lines[0] if lines else type(exc).__name__)
            why = f"torch.load(weights_only=True) refused it ({detail[:140]})"
        raise ModelError(f"{p}: cannot load as a PyTorch checkpoint (a torch.save file): {why}") from None
    notes: list[str] = []
    if isinstance(raw, dict) and "model_state_dict" in raw:
        given = {k: raw[k] for k in ("rnn_type", "input_size", "hidden_size", "num_layers", "linear_layers",
                                     "activation", "context_features") if k in raw}
        if "activation" not in raw:
            given["activation"] = REF_DEFAULTS["activation"]
            notes.append("checkpoint lacks 'activation'; using the reference loader default 'linear'")
        for k in ("linear_layers", "context_features"):
            if k not in raw:
                notes.append(f"checkpoint lacks {k!r}; inferred from the weights")
        state = _to_numpy(raw["model_state_dict"])
        extra = {k: v for k, v in raw.items() if k not in ("model_state_dict", "optimizer_state_dict")
                 and isinstance(v, str | int | float | bool | list)}
    elif isinstance(raw, dict) and all(hasattr(v, "shape") for v in raw.values()):
        given = {}
        state = _to_numpy(raw)
        extra = {}
        notes.append("bare state_dict: architecture inferred from tensor shapes; activation assumed "
                     f"{activation or 'sigmoid'!r}")
    else:
        raise ModelError(f"{p}: neither a training checkpoint (with model_state_dict) nor a state_dict")
    if activation:
        given["activation"] = activation
    if given.get("rnn_type", "GRU") != "GRU":
        raise ModelError(f"{p}: rnn_type {given['rnn_type']!r} is not supported (SN26 is a GRU)")
    arch = _infer_arch(state, given, notes)
    _reconcile_fc(state, arch, notes)
    frame_threshold = float(raw.get("frame_threshold", 0.1)) if "model_state_dict" in raw else 0.1
    return LoadedCheckpoint(state, arch, frame_threshold, extra, notes)


def build_module(ckpt: LoadedCheckpoint) -> Any:
    """The torch module with the checkpoint loaded strictly (missing or unexpected keys are errors)."""
    import torch

    from socnav_stream.training.model import SN26GRU

    module = SN26GRU(ckpt.arch)
    expected = set(module.state_dict())
    got = set(ckpt.state)
    missing, unexpected = sorted(expected - got), sorted(got - expected)
    if missing or unexpected:
        parts = []
        if missing:
            parts.append("missing keys: " + ", ".join(missing[:8]) + (" ..." if len(missing) > 8 else ""))
        if unexpected:
            parts.append("unexpected keys: " + ", ".join(unexpected[:8]) + (" ..." if len(unexpected) > 8 else ""))
        raise ModelError("checkpoint does not match the SN26-GRU layout: " + "; ".join(parts))
    for k, v in module.state_dict().items():
        if tuple(v.shape) != ckpt.state[k].shape:
            raise ModelError(f"checkpoint tensor {k} has shape {ckpt.state[k].shape}, expected {tuple(v.shape)}")
    module.load_state_dict({k: torch.from_numpy(ckpt.state[k]) for k in expected}, strict=True)
    module.eval()
    return module
