"""Model commands: score (runtime, no torch), and train / export-onnx / import-checkpoint (train extra)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from socnav_stream._argtypes import non_negative_int, positive_int
from socnav_stream.cli._core import add_context_args
from socnav_stream.errors import SocnavError


def _require_train_extra() -> None:
    import importlib.util

    for name in ("torch", "onnx"):
        if importlib.util.find_spec(name) is None:
            raise SocnavError(f"this command needs the train extra ({name} is missing): "
                              "pip install 'socnav-stream[train]'")


# ---------------------------------------------------------------- score

def make_scorer(args: argparse.Namespace) -> Any:
    from socnav_stream.context.table import demo_table, load_table
    from socnav_stream.sn26 import Scorer

    quantiser = None
    if getattr(args, "llm_model", None) or getattr(args, "llm_base_url", None):
        from socnav_stream.context.llm import LLMQuantiser

        quantiser = LLMQuantiser(base_url=args.llm_base_url, model=args.llm_model)
    if args.context_table:
        table = load_table(args.context_table)
    elif args.model is None:
        table = demo_table()  # the bundled model was trained with the bundled table
    else:
        table = None
    scorer = Scorer(args.model, threads=args.threads, context_table=table, quantiser=quantiser)
    if table is None:  # a trained or imported model records the table its contexts were quantised with
        scorer.context_table = scorer.info.table()
    return scorer


SCORE_CHUNK = 512  # files read, scored and printed at a time: memory stays bounded for any number of files


def cmd_score(args: argparse.Namespace) -> int:
    from socnav_stream.cli._archive import load_episode_input

    scorer = make_scorer(args)
    info = scorer.info
    context: Any = args.context_values if args.context_values is not None else args.context
    note = "" if info.human_aligned else "; its scores are NOT a human-aligned metric"
    if args.json and note:  # the table's last line says it otherwise: once either way
        print(f"socnav: note: model {info.model_id} was trained on {info.training_data}{note}", file=sys.stderr)
    width = max([len(p) for p in args.files] + [4])
    if not args.json:
        print(f"{'file':<{width}}  {'steps':>5}  {'SN26':>6}  context")
    failures, bad = [], 0
    # in chunks: each is read, batched by length, scored and printed before the next is read (a chunk of
    # 512 files still fills length buckets of 32 with little padding)
    for start in range(0, len(args.files), SCORE_CHUNK):
        items, names = [], []
        for path in args.files[start:start + SCORE_CHUNK]:
            try:  # the fast reader: bytes -> arrays, same rules and messages as read_trajectory
                items.append((load_episode_input(path), context))
                names.append(path)
            except SocnavError as exc:
                failures.append((path, str(exc)))
        results = scorer.score_many(items, names=names)
        bad += sum(1 for r in results if r.error)
        for r in results:
            if args.json:
                print(json.dumps(r.as_dict()))
                continue
            val = f"{r.value:6.3f}" if r.value is not None else "     -"
            ctx = r.context.source if r.context else "-"
            print(f"{r.name:<{width}}  {r.steps:>5}  {val}  {ctx}" + (f"  error: {r.error}" if r.error else ""))
    for path, msg in failures:
        if args.json:
            print(json.dumps({"name": path, "score": None, "model_id": info.model_id, "error": msg}))
        else:
            print(f"{path:<{width}}  {'-':>5}  {'-':>6}  error: {msg}")
    if not args.json:
        print(f"model: {info.model_id} ({info.flavour}, {info.feature_mode} features; trained on "
              f"{info.training_data}{note})")
    bad += len(failures)
    if bad:  # each error is printed once, in its row (or JSON object); this only sums up
        print(f"socnav: error: {bad} of {len(args.files)} file(s) could not be scored", file=sys.stderr)
    return 1 if bad else 0


# ---------------------------------------------------------------- export / import

def _export(args: argparse.Namespace, default_training: str, source: str) -> int:
    _require_train_extra()
    from socnav_stream.sn26.metadata import ModelInfo
    from socnav_stream.training.checkpoint import build_module, load_checkpoint
    from socnav_stream.training.onnx_export import export

    ckpt = load_checkpoint(args.checkpoint, activation=getattr(args, "activation", None))
    for note in ckpt.notes:
        print(f"socnav: note: {note}", file=sys.stderr)
    module = build_module(ckpt)
    training_data = args.training_data or str(ckpt.extra.get("socnav_training_data", default_training))
    mode = args.feature_mode or str(ckpt.extra.get("socnav_feature_mode", "reference"))
    if args.context_table:
        from socnav_stream.context.table import load_table

        table = ModelInfo.record_table(load_table(args.context_table))
    else:
        table = str(ckpt.extra.get("socnav_context_table") or "")
    info = ModelInfo(frame_threshold=ckpt.frame_threshold, feature_mode=mode, training_data=training_data,
                     source=f"{source} {Path(args.checkpoint).name}", architecture=ckpt.arch.as_dict(),
                     context_table=table)
    mid, report = export(ckpt.state, ckpt.arch, info, args.out, module)
    worst = max(report.values())
    print(f"{args.out}: {mid} (verified against torch: max |Δ| {worst:.2g} over {', '.join(report)})")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    return _export(args, "unspecified", "exported from")


def cmd_import(args: argparse.Namespace) -> int:
    return _export(args, "unknown (imported checkpoint; state it with --training-data)", "imported from")


# ---------------------------------------------------------------- train

def _bundled_configs() -> dict[str, Path]:
    """Name -> path of the configs shipped in socnav_stream/training/configs/."""
    root = Path(__file__).resolve().parent.parent / "training" / "configs"
    return {p.stem: p for p in sorted(root.glob("*.toml"))}


def cmd_train(args: argparse.Namespace) -> int:
    _require_train_extra()
    from socnav_stream.training.config import TrainConfig
    from socnav_stream.training.train import train

    config = args.config
    if config is not None and not Path(config).exists() and config in _bundled_configs():
        config = str(_bundled_configs()[config])
    cfg = TrainConfig.load(config, max_epochs=args.epochs, seed=args.seed, training_data=args.training_data,
                           context_table=args.context_table)
    result = train(Path(args.data), Path(args.out), cfg, Path(args.split_dir) if args.split_dir else None,
                   quiet=args.quiet)
    test = f", test MSE {result.test_loss:.4f}" if result.test_loss is not None else ""
    print(f"{result.run_dir}: best epoch {result.best_epoch} of {result.epochs}, "
          f"val MSE {result.best_val_loss:.4f}{test}; checkpoint {result.checkpoint}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("score", help="SN26 scores of trajectory files (onnxruntime; bundled model by default)")
    p.add_argument("files", nargs="+", metavar="FILE", help="SocNav trajectory .json or episode .mcap file(s)")
    p.add_argument("--model", help="SN26 ONNX model (default: the bundled demo model)")
    add_context_args(p)
    p.add_argument("--llm-base-url", help="OpenAI-compatible endpoint for contexts missing from the table")
    p.add_argument("--llm-model", help="model name for --llm-base-url (API key from SOCNAV_LLM_API_KEY)")
    p.add_argument("--threads", type=positive_int, default=1, help="onnxruntime intra-op threads (1)")
    p.add_argument("--json", action="store_true", help="one JSON object per file")
    p.set_defaults(run=cmd_score)

    for name, fn, helptext in (
        ("export-onnx", cmd_export, "export a socnav training checkpoint to a verified ONNX model"),
        ("import-checkpoint", cmd_import, "convert a reference SN26 checkpoint (.pytorch) to a verified ONNX model"),
    ):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("checkpoint", metavar="CHECKPOINT", help="a torch.save file (.pytorch / .pt)")
        p.add_argument("--out", required=True, metavar="MODEL.onnx", help="the ONNX model to write")
        p.add_argument("--training-data", help="what the model was trained on (shown with every score)")
        p.add_argument("--feature-mode", choices=("reference", "clean"), help="feature mode it was trained with")
        p.add_argument("--context-table", metavar="CSV|JSON",
                       help="context table to record in the model (default: the one the checkpoint records; "
                            "socnav train records its table)")
        if name == "import-checkpoint":
            p.add_argument("--activation", choices=("sigmoid", "tanh", "linear"),
                           help="output activation when the checkpoint does not say (bare state_dict)")
        p.set_defaults(run=fn)

    p = sub.add_parser("train", help="train an SN26-GRU (needs the train extra)")
    p.add_argument("--data", required=True, help="labelled dataset directory (data root for split files)")
    p.add_argument("--split-dir", help="directory with train_set.txt / val_set.txt / test_set.txt")
    p.add_argument("--out", required=True, metavar="RUN_DIR",
                   help="run directory: best.pytorch, losses.csv, config.json, plots, splits/")
    p.add_argument("--config", metavar="FILE|demo",
                   help="TOML or YAML file overriding the paper's defaults (lr 1e-5, up to 10000 epochs); "
                        "'demo' = the bundled socnav_stream/training/configs/demo.toml (lr 5e-4, 14 epochs)")
    p.add_argument("--epochs", type=positive_int, help="maximum epochs (overrides the config)")
    p.add_argument("--seed", type=non_negative_int, help="seed (overrides the config)")
    p.add_argument("--context-table", help="context table (default: the bundled demo table)")
    p.add_argument("--training-data", help="description of the labels, carried into the exported model")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=cmd_train)
