"""The SN26-GRU training loop (SN26_SPEC §C.4): MSE, Adam, batch 32, early stopping, best checkpoint.

A run directory receives `config.json`, `losses.csv` (one row per epoch), `best.pytorch` (the reference
checkpoint layout plus socnav keys), `loss_curve.png`, `expected_vs_predicted.png` and `splits/`.
Same seed and data give the same validation losses on CPU.
"""

from __future__ import annotations

import csv
import json
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from socnav_stream.context.table import ContextTable, demo_table, load_table
from socnav_stream.errors import SocnavError
from socnav_stream.training.config import TrainConfig
from socnav_stream.training.dataset import (
    SPLIT_FILES,
    Sample,
    auto_split,
    labelled_files,
    load_sample,
    pad_batch,
    read_split,
    with_mirrors,
)
from socnav_stream.training.model import SN26GRU, Architecture
from socnav_stream.training.transforms import random_noise, random_orientation


@dataclass
class TrainResult:
    run_dir: Path
    best_epoch: int
    best_val_loss: float
    test_loss: float | None
    epochs: int
    checkpoint: Path


def _seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _load_all(paths: list[Path], table: ContextTable, cfg: TrainConfig) -> list[Sample]:
    samples, failed = [], []
    for p in paths:
        try:
            samples.append(load_sample(p, table, cfg.feature_mode, cfg.frame_threshold))
        except SocnavError as exc:
            failed.append(str(exc))
    for msg in failed[:10]:
        print(f"socnav: warning: skipped {msg}", file=sys.stderr)
    if len(failed) > 10:
        print(f"socnav: warning: ... and {len(failed) - 10} more skipped files", file=sys.stderr)
    return samples


def _batches(samples: list[Sample], batch: int, shuffle: bool, drop_last: bool, rng: np.random.Generator):
    """Shuffled batches of similar length: sort by length with random tie-breaking, cut into batches,
    shuffle the batches. Random batches would pad every sequence to the longest (about 2x the work)."""
    if shuffle:
        lengths = np.asarray([len(s.t) for s in samples], dtype=float)
        order = np.lexsort((rng.random(len(samples)), lengths + rng.uniform(0, 10, len(samples))))
    else:
        order = np.arange(len(samples))
    stop = len(order) - (len(order) % batch if drop_last and len(order) >= batch else 0)
    starts = list(range(0, stop, batch))
    if shuffle:
        starts = [starts[i] for i in rng.permutation(len(starts))]
    for i in starts:
        yield [samples[j] for j in order[i:i + batch]]


def _evaluate(model: nn.Module, samples: list[Sample], batch: int) -> tuple[float, np.ndarray, np.ndarray]:
    model.eval()
    preds, labels = [], []
    with torch.no_grad():
        for i in range(0, len(samples), batch):
            chunk = samples[i:i + batch]
            x, lens = pad_batch([s.matrix() for s in chunk])
            preds.append(model(torch.from_numpy(x), torch.from_numpy(lens)).numpy())
            labels.append(np.asarray([s.label for s in chunk], dtype=np.float32))
    p = np.concatenate(preds) if preds else np.zeros(0)
    y = np.concatenate(labels) if labels else np.zeros(0)
    return (float(np.mean((p - y) ** 2)) if len(y) else float("nan")), p, y


def _plots(run_dir: Path, history: list[dict[str, float]], preds: np.ndarray, labels: np.ndarray, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([h["epoch"] for h in history], [h["train_loss"] for h in history], label="train")
    ax.plot([h["epoch"] for h in history], [h["val_loss"] for h in history], label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE")
    ax.set_title("SN26-GRU training")
    ax.legend()
    fig.tight_layout()
    fig.savefig(run_dir / "loss_curve.png", dpi=100)
    plt.close(fig)
    if len(labels):
        order = np.argsort(labels)
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(np.arange(len(order)), labels[order], color="black", label="expected (label)")
        ax.scatter(np.arange(len(order)), preds[order], s=8, color="tab:orange", label="predicted")
        ax.set_ylim(0, 1.05)
        ax.set_xlabel("sample (sorted by label)")
        ax.set_title(title)
        ax.legend()
        fig.tight_layout()
        fig.savefig(run_dir / "expected_vs_predicted.png", dpi=100)
        plt.close(fig)


def train(data: Path, out: Path, cfg: TrainConfig, split_dir: Path | None = None, quiet: bool = False) -> TrainResult:
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    _seed_all(cfg.seed)
    table = load_table(cfg.context_table) if cfg.context_table else demo_table()
    if split_dir is not None:
        missing = [n for n in SPLIT_FILES[:2] if not (split_dir / n).is_file()]
        if missing:
            raise SocnavError(f"{split_dir}: missing split file(s) {', '.join(missing)}")
        parts = [read_split(split_dir / n, data) if (split_dir / n).is_file() else [] for n in SPLIT_FILES]
    else:
        files = labelled_files(data)
        if not files:
            raise SocnavError(f"{data}: no labelled trajectory files found")
        parts = list(auto_split(files, cfg.seed, cfg.val_fraction, cfg.test_fraction))
    (out / "splits").mkdir(exist_ok=True)
    for name, part in zip(SPLIT_FILES, parts, strict=True):
        (out / "splits" / name).write_text("".join(f"{p}\n" for p in part), encoding="utf-8")
    train_s, val_s, test_s = (_load_all(p, table, cfg) for p in parts)
    if not train_s or not val_s:
        raise SocnavError(f"need training and validation samples (got {len(train_s)} and {len(val_s)})")
    if cfg.mirror:
        train_s = with_mirrors(train_s)
    if cfg.mirror_val:
        val_s = with_mirrors(val_s)
    arch = Architecture(hidden_size=cfg.hidden_size, num_layers=cfg.num_layers,
                        linear_layers=tuple(cfg.linear_layers), activation=cfg.activation, dropout=cfg.dropout)
    model = SN26GRU(arch)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    loss_fn = nn.MSELoss() if cfg.loss == "mse" else nn.BCELoss()
    rng = np.random.default_rng(cfg.seed)
    aug_rng = np.random.default_rng(cfg.seed + 1)
    (out / "config.json").write_text(json.dumps(cfg.as_dict(), indent=2), encoding="utf-8")
    history: list[dict[str, float]] = []
    best, best_epoch, stale = float("inf"), 0, 0
    ckpt_path = out / "best.pytorch"
    log = open(out / "losses.csv", "w", newline="", encoding="utf-8")
    writer = csv.writer(log)
    writer.writerow(["epoch", "train_loss", "val_loss", "best_val_loss", "seconds"])
    n_batches = max(1, len(train_s) // cfg.batch_size) if len(train_s) >= cfg.batch_size else 1
    epoch = 0
    from socnav_stream._progress import Progress, format_duration

    bar = Progress("train", total=cfg.max_epochs * n_batches, unit="batches", enabled=not quiet)
    t_run = time.perf_counter()
    try:
        for epoch in range(1, cfg.max_epochs + 1):
            start = time.perf_counter()
            model.train()
            total, seen = 0.0, 0
            for chunk in _batches(train_s, cfg.batch_size, True, True, rng):
                mats = []
                for s in chunk:
                    raw = s.raw
                    if cfg.random_orientation:
                        raw = random_orientation(raw, s.t, aug_rng)
                    if cfg.random_noise:
                        raw = random_noise(raw, s.t, aug_rng, cfg.feature_mode, path_length=s.path_length)
                    mats.append(Sample(s.path, raw, s.t, s.label).matrix() if raw is not s.raw else s.matrix())
                x, lens = pad_batch(mats)
                y = torch.tensor([s.label for s in chunk], dtype=torch.float32)
                opt.zero_grad()
                loss = loss_fn(model(torch.from_numpy(x), torch.from_numpy(lens)), y)
                loss.backward()
                opt.step()
                total += float(loss.detach()) * len(chunk)
                seen += len(chunk)
                bar.advance(note=f"epoch {epoch}/{cfg.max_epochs}, loss {total / max(seen, 1):.4f}")
            train_loss = total / len(train_s)
            val_loss, _, _ = _evaluate(model, val_s, cfg.batch_size)
            improved = val_loss < best
            if improved:
                best, best_epoch, stale = val_loss, epoch, 0
                _save(ckpt_path, model, opt, arch, cfg, epoch, val_loss, train_loss)
            else:
                stale += 1
            secs = time.perf_counter() - start
            writer.writerow([epoch, f"{train_loss:.6f}", f"{val_loss:.6f}", f"{best:.6f}", f"{secs:.2f}"])
            log.flush()
            history.append({"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss})
            if not quiet:
                left = (time.perf_counter() - t_run) / epoch * (cfg.max_epochs - epoch)
                msg = (f"socnav: train: epoch {epoch}/{cfg.max_epochs}: train {train_loss:.4f}, val {val_loss:.4f}"
                       f"{' (best)' if improved else ''}, {secs:.1f} s; at most {format_duration(left)} left "
                       f"(early stop after {cfg.patience - stale} more epoch(s) without improvement)")
                bar.message(msg)
            if stale >= cfg.patience:
                break
    finally:
        bar.close()
        log.close()
    state = torch.load(ckpt_path, map_location="cpu", weights_only=True)
    model.load_state_dict(state["model_state_dict"])
    eval_set = test_s or val_s
    test_loss, preds, labels = _evaluate(model, eval_set, cfg.batch_size)
    _plots(out, history, preds, labels, f"{'test' if test_s else 'validation'} set, best epoch {best_epoch}")
    return TrainResult(out, best_epoch, best, test_loss if test_s else None, epoch, ckpt_path)


def _save(path: Path, model: nn.Module, opt: torch.optim.Optimizer, arch: Architecture, cfg: TrainConfig,
          epoch: int, val_loss: float, train_loss: float) -> None:
    """The reference checkpoint layout (§C.3), plus socnav keys that the ONNX export carries along."""
    torch.save({
        "epoch": epoch,
        "model_state_dict": model.state_dict(),
        "optimizer_state_dict": opt.state_dict(),
        "loss": val_loss,
        "train_loss": train_loss,
        "rnn_type": "GRU",
        "input_size": arch.input_size,
        "hidden_size": arch.hidden_size,
        "num_layers": arch.num_layers,
        "linear_layers": list(arch.linear_layers),
        "frame_threshold": cfg.frame_threshold,
        "activation": arch.activation,
        "context_features": arch.context_features,
        "socnav_feature_mode": cfg.feature_mode,
        "socnav_training_data": cfg.training_data,
        # the table the labels' contexts were quantised with: the exported model records it (ModelInfo)
        "socnav_context_table": _table_record(cfg),
    }, path)


def _table_record(cfg: TrainConfig) -> str:
    from socnav_stream.sn26.metadata import ModelInfo

    return ModelInfo.record_table(load_table(cfg.context_table) if cfg.context_table else demo_table())
