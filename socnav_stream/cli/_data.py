"""Dataset commands: synth-dataset (simulated episodes + scripted raters) and evaluate."""

from __future__ import annotations

import argparse
import json
import sys

from socnav_stream._argtypes import non_negative_int, positive_int
from socnav_stream.errors import SocnavError


def cmd_synth(args: argparse.Namespace) -> int:
    from socnav_stream.context.table import load_table
    from socnav_stream.synth.dataset import LABEL, build_dataset

    table = load_table(args.context_table) if args.context_table else None
    s = build_dataset(args.out, args.episodes, raters=args.raters, answers=args.answers, seed=args.seed,
                      table=table, variants=not args.no_variants, label=not args.no_label, workers=args.workers,
                      overwrite=args.overwrite, progress=True)
    print(f"{s.out}: {s.episodes} episodes ({s.files} files with wall variants), {s.raters} scripted raters, "
          f"{s.ratings} ratings" + (f"; {s.selected_raters} raters kept by QC, {s.labelled} labelled files"
                                    if not args.no_label else ""))
    print(f"controllers: {json.dumps(s.controllers)}")
    print(f"labels: {LABEL}", file=sys.stderr)
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from socnav_stream.context.table import demo_table, load_table
    from socnav_stream.evaluation.report import evaluate

    try:
        import matplotlib  # noqa: F401
        import scipy  # noqa: F401
    except ImportError as exc:
        raise SocnavError(f"evaluate needs scipy and matplotlib ({exc.name} missing): "
                          "pip install 'socnav-stream[train]'") from None
    if args.context_table:
        table = load_table(args.context_table)
    elif args.model is None:
        table = demo_table()
    else:  # the table recorded in the model file (socnav train / --context-table at export), if any
        from socnav_stream.sn26 import Scorer

        table = Scorer(args.model).info.table()
    ev = evaluate(args.data, args.out, model=args.model, table=table, control_dir=args.controls, root=args.root,
                  threads=args.threads, qualitative=args.qualitative)
    s = ev.sn26
    print(f"{args.out}/report.md: {ev.n} samples, MSE {s['mse']:.4f}, MAE {s['mae']:.4f}, CCC {s['ccc']:.3f}, "
          f"Pearson {s['pearson']:.3f}, Spearman {s['spearman']:.3f} (model {ev.model['model_id']}, trained on "
          f"{ev.model['training_data']})")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth-dataset", help="simulated episodes rated by scripted (NOT human) raters")
    p.add_argument("--out", required=True, metavar="DIR", help="dataset directory (must be empty or new)")
    p.add_argument("--episodes", type=positive_int, required=True,
                   help="simulated episodes, at least 20 (each also gets 2 wall variants)")
    p.add_argument("--raters", type=positive_int, default=16, help="scripted raters in the panel")
    p.add_argument("--answers", type=positive_int, default=100,
                   help="answers per rater (>= 84 to reach every control)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="seed of the simulation and the raters")
    p.add_argument("--context-table", help="contexts to draw (default: the bundled demo table)")
    p.add_argument("--no-variants", action="store_true", help="no no-walls / some-walls variants")
    p.add_argument("--no-label", action="store_true", help="stop after writing trajectories and ratings")
    p.add_argument("--workers", type=positive_int, default=2, help="simulation processes")
    p.add_argument("--overwrite", action="store_true", help="reuse a non-empty --out directory")
    p.set_defaults(run=cmd_synth)

    p = sub.add_parser("evaluate", help="SN26 and the analytic metrics against labels (report + plots)")
    p.add_argument("--data", required=True, help="a split file (e.g. test_set.txt) or a labelled directory")
    p.add_argument("--model", help="SN26 ONNX model (default: the bundled demo model)")
    p.add_argument("--out", default="evaluation", help="report directory (./evaluation)")
    p.add_argument("--controls", metavar="DIR", help="control-labelled directory for the §G.2 comparison")
    p.add_argument("--root", help="data root for relative paths in a split file (default: its grandparent)")
    p.add_argument("--context-table", help="context table (default: the demo table for the bundled model)")
    p.add_argument("--threads", type=positive_int, default=1, help="onnxruntime intra-op threads")
    p.add_argument("--qualitative", metavar="CONFIG", help="YAML/JSON config of the §G.5 qualitative panels")
    p.set_defaults(run=cmd_evaluate)
