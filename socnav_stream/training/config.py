"""Training configuration: the paper's defaults (SN26_SPEC §C.4), overridable from a TOML or YAML file."""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from socnav_stream.errors import SocnavError


@dataclass
class TrainConfig:
    lr: float = 1e-5
    batch_size: int = 32
    patience: int = 20
    max_epochs: int = 10_000
    seed: int = 123456
    loss: str = "mse"  # or "bce"
    hidden_size: int = 256
    num_layers: int = 4
    linear_layers: list[int] = field(default_factory=lambda: [256])
    dropout: float = 0.15
    activation: str = "sigmoid"
    feature_mode: str = "reference"
    frame_threshold: float = 0.1
    mirror: bool = True  # load-time mirroring of the training set (§E.2)
    mirror_val: bool = True  # the reference also mirrors the validation set (§I 11); False to fix
    random_orientation: bool = False
    random_noise: bool = False
    context_table: str | None = None  # CSV/JSON; None: the bundled demo table
    training_data: str = "unspecified"  # shown with every score of the exported model
    threads: int = 2
    val_fraction: float = 0.05
    test_fraction: float = 0.05

    @classmethod
    def load(cls, path: str | Path | None, **overrides: Any) -> TrainConfig:
        data: dict[str, Any] = {}
        if path is not None:
            p = Path(path)
            try:
                text = p.read_text(encoding="utf-8")
            except OSError as exc:
                raise SocnavError(f"{p}: cannot read config: {exc.strerror}") from None
            if p.suffix.lower() in (".yaml", ".yml"):
                try:
                    import yaml
                except ImportError:
                    raise SocnavError("YAML configs need pyyaml (pip install 'socnav-stream[train]')") from None
                data = yaml.safe_load(text) or {}
            else:
                try:
                    data = tomllib.loads(text)
                except tomllib.TOMLDecodeError as exc:
                    raise SocnavError(f"{p}: invalid TOML: {exc}") from None
            if not isinstance(data, dict):
                raise SocnavError(f"{p}: expected a mapping of option -> value")
        data.update({k: v for k, v in overrides.items() if v is not None})
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise SocnavError(f"unknown training option(s): {', '.join(unknown)} (known: {', '.join(sorted(names))})")
        cfg = cls(**data)
        if cfg.loss not in ("mse", "bce"):
            raise SocnavError(f"loss must be 'mse' or 'bce', not {cfg.loss!r}")
        if cfg.feature_mode not in ("reference", "clean"):
            raise SocnavError(f"feature_mode must be 'reference' or 'clean', not {cfg.feature_mode!r}")
        return cfg

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)
