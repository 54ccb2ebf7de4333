"""A plain numpy SN26-GRU (SN26_SPEC §C.2): the reference the exported models are checked against, without torch.

Slow (a Python loop over steps) and used only by the tests; the scorer runs onnxruntime.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def gru_forward(state: Mapping[str, np.ndarray], x: np.ndarray, num_layers: int) -> np.ndarray:
    """Top-layer outputs (T, H) of torch's stacked GRU for one sequence x (T, F), float64."""
    h_seq = np.asarray(x, dtype=np.float64)
    for k in range(num_layers):
        w_ih = np.asarray(state[f"layer.weight_ih_l{k}"], np.float64)
        w_hh = np.asarray(state[f"layer.weight_hh_l{k}"], np.float64)
        b_ih = np.asarray(state[f"layer.bias_ih_l{k}"], np.float64)
        b_hh = np.asarray(state[f"layer.bias_hh_l{k}"], np.float64)
        H = w_hh.shape[1]
        gi = h_seq @ w_ih.T + b_ih  # all steps at once: (T, 3H) in gate order r | z | n
        h = np.zeros(H)
        out = np.empty((len(h_seq), H))
        for t in range(len(h_seq)):
            gh = w_hh @ h + b_hh
            r = _sigmoid(gi[t, :H] + gh[:H])
            z = _sigmoid(gi[t, H:2 * H] + gh[H:2 * H])
            n = np.tanh(gi[t, 2 * H:] + r * gh[2 * H:])  # reset applied after the recurrent matmul
            h = (1.0 - z) * n + z * h
            out[t] = h
        h_seq = out
    return h_seq


def sn26_forward(state: Mapping[str, np.ndarray], x: np.ndarray, num_layers: int, linear_layers: int,
                 context_features: int = 10, activation: str = "sigmoid") -> float:
    """Score of one (T, 47) episode: GRU → last step ⊕ step-0 context → MLP (LeakyReLU 0.01) → activation."""
    h = gru_forward(state, x, num_layers)[-1]
    if context_features:
        h = np.concatenate([h, np.asarray(x[0, -context_features:], np.float64)])
    prefix = "fc_layers" if linear_layers else "fc"
    idx = [2 * i for i in range(linear_layers + 1)] if linear_layers else [None]
    for n, i in enumerate(idx):
        key = f"{prefix}.{i}" if i is not None else prefix
        h = np.asarray(state[f"{key}.weight"], np.float64) @ h + np.asarray(state[f"{key}.bias"], np.float64)
        if n < len(idx) - 1:
            h = np.where(h > 0, h, 0.01 * h)
    y = float(h[0])
    if activation == "sigmoid":
        return float(_sigmoid(np.float64(y)))
    if activation == "tanh":
        return (float(np.tanh(y)) + 1.0) / 2.0
    return y
