"""`socnav raters quality|select`, `socnav label` and `socnav split`.

`register(sub)` adds the commands to an argparse sub-parsers action; each sets `run=fn(args) -> int`.
Only numpy is imported at module level: scikit-learn and matplotlib load when a command needs them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from socnav_stream._argtypes import fraction, non_negative_float, non_negative_int, positive_int
from socnav_stream.ratings.controls import load_design


def _warn(msg: str) -> None:
    print(f"socnav: warning: {msg}", file=sys.stderr)


def _emit(args: argparse.Namespace, payload: dict[str, Any], text: str) -> None:
    print(json.dumps(payload) if args.json else text)


def _add_design(p: argparse.ArgumentParser) -> None:
    p.add_argument("--design", metavar="JSON",
                   help="control design file (positions, trajectory ids, contexts, repeats); default: the paper's")


# ---------------------------------------------------------------- raters quality

def cmd_quality(args: argparse.Namespace) -> int:
    from socnav_stream.ratings.quality import PLOT_NAME, analyse_ratings, plot_consistency

    report = analyse_ratings(args.ratings_dir, load_design(args.design))
    payload = report.to_dict()
    notes = []
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "quality.json").write_text(json.dumps(payload, indent=1), encoding="utf-8")
        if report.valid:
            png = plot_consistency(report.matrix, out / PLOT_NAME, report.labels)
            notes.append(f"wrote {png}")
            payload["plot"] = str(png)
        else:
            _warn("no valid raters: consistency map not drawn")
    _emit(args, payload, "\n".join([report.format_text(), *notes]))
    return 0


# ---------------------------------------------------------------- raters select

def cmd_select(args: argparse.Namespace) -> int:
    from socnav_stream.ratings.select import Thresholds, select_ratings_dir

    thresholds = Thresholds(args.intra_high, args.intra_low, args.inter, args.tolerance)
    res = select_ratings_dir(args.ratings_dir, args.out, overwrite=args.overwrite, thresholds=thresholds,
                             design=load_design(args.design))
    for s in res.report.skipped:
        _warn(f"skipped {s.path.name}: {s.reason}")
    payload = {"valid": len(res.report.valid), "files": len(res.report.raters) + len(res.report.skipped),
               **res.selection.to_dict(), "copied": [p.name for p in res.copied]}
    lines = [f"{len(res.report.raters) + len(res.report.skipped)} file(s), {len(res.report.valid)} valid, "
             f"{len(res.selection.kept)} kept -> {args.out}"]
    for d in res.selection.decisions:
        flag = "keep" if d.kept else "drop"
        lines.append(f"{flag} {d.name}: κ_intra={d.intra:.3f} κ_consensus={d.inter:.3f}"
                     f"{' (consensus)' if d.in_consensus else ''}{'' if d.kept else ' — ' + d.reason}")
    if not res.selection.kept:
        _warn("no rater passed the selection")
    _emit(args, payload, "\n".join(lines))
    return 0


# ---------------------------------------------------------------- label

def cmd_label(args: argparse.Namespace) -> int:
    from socnav_stream.ratings.label import label_dataset

    rep = label_dataset(args.trajectories, args.ratings, args.out, control_dir=args.control_out,
                        merge_repeats=args.merge_repeats, design=load_design(args.design),
                        overwrite=args.overwrite)
    for s in rep.skipped:
        _warn(f"skipped rater file {s.path.name}: {s.reason}")
    for p in rep.problems:
        _warn(p)
    if rep.missing:
        ids = ", ".join(f"{k:09d}" for k in sorted(rep.missing)[:8])
        more = " ..." if len(rep.missing) > 8 else ""
        _warn(f"{sum(len(v) for v in rep.missing.values())} rating(s) of {len(rep.missing)} trajectory id(s) "
              f"without a trajectory file: {ids}{more}")
    text = (f"{rep.n_ratings} rating(s) -> {rep.n_samples} labelled file(s) in {rep.out_dir}, "
            f"{rep.n_control} control file(s) in {rep.control_dir}")
    _emit(args, rep.to_dict(), text)
    return 0


# ---------------------------------------------------------------- split

def cmd_split(args: argparse.Namespace) -> int:
    from socnav_stream.ratings.split import split_dataset

    res = split_dataset(args.data_dir, args.out, seed=args.seed, train=args.train, val=args.val,
                        stratify=args.stratify, bins=args.bins, root=args.root)
    for p in res.problems:
        _warn(p)
    if res.ungrouped:
        _warn(f"{res.ungrouped} trajectory id(s) are in no variant group; each was split as its own group")
    counts = ", ".join(f"{k} {len(res.files[k])} file(s)/{len(res.groups[k])} group(s)" for k in res.files)
    text = f"seed {res.seed}: {counts}; wrote " + ", ".join(str(p) for p in res.written)
    _emit(args, res.to_dict(), text)
    return 0


# ---------------------------------------------------------------- registration

def register(sub: Any) -> None:
    """Add `raters` (with `quality`, `select`), `label` and `split` to an argparse sub-parsers action."""
    raters = sub.add_parser("raters", help="rater quality analysis and selection (§F.2–§F.6)",
                            description="Rater quality analysis and selection (SN26_SPEC §F.2–§F.6).")
    rsub = raters.add_subparsers(dest="raters_command", metavar="COMMAND", required=True)

    q = rsub.add_parser("quality", help="validity filter, κ_intra, inter-rater κ matrix and consistency map",
                        description="Parse every *.json rater file (sorted), apply the validity filter and "
                                    "report κ_intra and the inter-rater quadratic-weighted κ matrix.")
    q.add_argument("ratings_dir", metavar="RATINGS_DIR", help="directory of rater *.json files")
    q.add_argument("--out", metavar="DIR", help="write consistency_matrix.png and quality.json here")
    q.add_argument("--json", action="store_true", help="print the report as one JSON object")
    _add_design(q)
    q.set_defaults(run=cmd_quality)

    s = rsub.add_parser("select", help="keep self-consistent raters who agree with the consensus",
                        description="Keep rater i iff κ_intra > 0.1 and κ(c_i, consensus) > 0.2, the consensus "
                                    "being the mean over raters with κ_intra > 0.4 (all strict; NaN fails). "
                                    "Kept files are copied unchanged.")
    s.add_argument("ratings_dir", metavar="RATINGS_DIR", help="directory of rater *.json files")
    s.add_argument("--out", metavar="DIR", required=True, help="directory for the kept rater files")
    s.add_argument("--overwrite", action="store_true",
                   help="allow a non-empty --out (its *.json files are removed first)")
    s.add_argument("--json", action="store_true", help="print the decisions as one JSON object")
    s.add_argument("--intra-high", type=float, default=0.4, help="κ_intra above which a rater forms the consensus")
    s.add_argument("--intra-low", type=float, default=0.1, help="minimum κ_intra (strict) to be kept")
    s.add_argument("--inter", type=float, default=0.2, help="minimum κ to the consensus (strict) to be kept")
    s.add_argument("--tolerance", type=non_negative_float, default=1e-9,
                   help="a κ within this of a threshold counts as equal and fails (0: bare float '>')")
    _add_design(s)
    s.set_defaults(run=cmd_select)

    lab = sub.add_parser("label", help="write one labelled trajectory per rating (§F.7)",
                         description="Copy each rated trajectory with context_description and label added, "
                                     "named {id:09d}_{rater}_{position:03d}.json; control positions go to a "
                                     "separate flat directory.")
    lab.add_argument("--trajectories", metavar="DIR", required=True,
                     help="unlabelled root: source sub-directories plus trajectory_variants.json")
    lab.add_argument("--ratings", metavar="DIR", required=True, help="rater files (normally the selected ones)")
    lab.add_argument("--out", metavar="DIR", required=True, help="labelled root")
    lab.add_argument("--control-out", metavar="DIR",
                     help="control ratings (default: X_control_labeled beside X_labeled, else OUT_control_labeled)")
    lab.add_argument("--merge-repeats", action="store_true",
                     help="one file per (trajectory, context) labelled with the mean score")
    lab.add_argument("--overwrite", action="store_true",
                     help="allow non-empty output directories (their labelled *.json files are removed first)")
    lab.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    _add_design(lab)
    lab.set_defaults(run=cmd_label)

    sp = sub.add_parser("split", help="seeded train/val/test split by variant group (§F.8)",
                        description="Split the labelled files by variant group and write train_set.txt, "
                                    "val_set.txt, test_set.txt and split.json (seed, ratios, counts).")
    sp.add_argument("data_dir", metavar="DATA_DIR", help="labelled root (with trajectory_variants.json)")
    sp.add_argument("--out", metavar="DIR", help="where to write the split files (default: DATA_DIR)")
    sp.add_argument("--root", metavar="DIR", help="paths are written relative to this (default: DATA_DIR's parent)")
    sp.add_argument("--seed", type=non_negative_int,
                    help="shuffle seed (default: a fresh random seed, recorded in split.json)")
    sp.add_argument("--train", type=fraction, default=0.9, help="fraction of groups for training (0.9)")
    sp.add_argument("--val", type=fraction, default=0.05, help="fraction of groups for validation (0.05)")
    sp.add_argument("--stratify", action="store_true", help="stratify by group mean label (NP bins)")
    sp.add_argument("--bins", type=positive_int, default=5, help="number of linspace(0, 1, bins) edges for --stratify")
    sp.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    sp.set_defaults(run=cmd_split)
