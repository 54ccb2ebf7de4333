"""The SN26-GRU of SN26_SPEC §C.1 as a torch module whose state_dict matches the reference checkpoints.

The reference registers `layer` (the GRU), then `fc`, an alias of the *last* Linear, then `fc_layers`;
a state_dict does not deduplicate shared modules, so the final Linear appears twice (`fc.*` and
`fc_layers.<last>.*`). Keeping that layout lets `load_state_dict(strict=True)` accept real checkpoints.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from torch import nn

ACTIVATIONS = ("sigmoid", "tanh", "linear")


@dataclass(frozen=True)
class Architecture:
    input_size: int = 47
    hidden_size: int = 256
    num_layers: int = 4
    linear_layers: tuple[int, ...] = field(default=(256,))
    activation: str = "sigmoid"
    context_features: int = 10
    dropout: float = 0.15
    rnn_type: str = "GRU"

    def as_dict(self) -> dict[str, object]:
        d = asdict(self)
        d["linear_layers"] = list(self.linear_layers)
        return d


class SN26GRU(nn.Module):
    """47 → GRU(4×256) → last valid step ⊕ step-0 context → MLP (LeakyReLU 0.01) → sigmoid."""

    def __init__(self, arch: Architecture = Architecture()) -> None:
        super().__init__()
        if arch.rnn_type != "GRU":
            raise ValueError(f"only GRU is supported, not {arch.rnn_type!r}")
        if arch.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {ACTIVATIONS}")
        self.arch = arch
        self.layer = nn.GRU(arch.input_size, arch.hidden_size, arch.num_layers, batch_first=True,
                            dropout=arch.dropout if arch.num_layers > 1 else 0.0)
        width = arch.hidden_size + arch.context_features
        if arch.linear_layers:
            mods: list[nn.Module] = []
            for size in arch.linear_layers:
                mods += [nn.Linear(width, size), nn.LeakyReLU(0.01)]
                width = size
            last = nn.Linear(width, 1)
            self.fc = last
            self.fc_layers = nn.Sequential(*mods, last)
        else:
            self.fc = nn.Linear(width, 1)
            self.fc_layers = None

    def forward(self, x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """x: (B, T, 47) zero-padded on the right; lengths: (B,) valid steps. Returns (B,) scores."""
        out, _ = self.layer(x)
        idx = (lengths.long() - 1).clamp(min=0)
        last = out[torch.arange(out.shape[0]), idx]
        if self.arch.context_features:
            last = torch.cat([last, x[:, 0, -self.arch.context_features:]], dim=1)
        y = (self.fc_layers if self.fc_layers is not None else self.fc)(last).squeeze(-1)
        if self.arch.activation == "sigmoid":
            return torch.sigmoid(y)
        if self.arch.activation == "tanh":
            return (torch.tanh(y) + 1.0) / 2.0
        return y
