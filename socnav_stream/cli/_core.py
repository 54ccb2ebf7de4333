"""Core commands: validate, features, metrics, schemas."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from socnav_stream._argtypes import non_negative_int, output_file_problem, positive_float, writable_dir_problem
from socnav_stream._paths import safe_component
from socnav_stream._progress import Progress
from socnav_stream.cli._archive import read_input, validate_input
from socnav_stream.errors import SocnavError, TrajectoryError

# heavy modules (numpy, pydantic models, features) are imported inside the commands: start-up stays short

MODES: tuple[str, ...] = ("reference", "clean")  # == features.MODES (tests/test_cli_mistakes.py checks)


def _warn(msg: str) -> None:
    print(f"socnav: warning: {msg}", file=sys.stderr)


def add_context_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--context", help="context text, looked up exactly (after right-trim) in the table")
    p.add_argument("--context-table", metavar="CSV|JSON", help="context quantisation table")
    p.add_argument("--context-values", nargs=10, type=float, metavar="V",
                   help="the 10 context values (0-100) in the order urgency ... predictability")


def add_mode_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mode", choices=MODES, default="reference",
                   help="reference: parity with the original pipeline (default); clean: the documented fixes")
    p.add_argument("--frame-threshold", type=positive_float, default=0.1, help="sub-sampling threshold in s (0.1)")


def _json_number(v: float) -> float | str | None:
    if math.isnan(v):
        return None
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return v


def _load(path: str) -> Any:
    return read_input(path, on_warning=lambda i: print(f"socnav: {i.format(path)}", file=sys.stderr))


# ---------------------------------------------------------------- validate

def cmd_validate(args: argparse.Namespace) -> int:
    from socnav_stream.spec import write_trajectory
    from socnav_stream.spec.validate import EXIT_CODES

    worst = 0
    out_dir = Path(args.fix) if args.fix else None
    if out_dir:
        problem = writable_dir_problem(out_dir, "--fix directory")
        if problem:
            raise SocnavError(problem)
    counts: dict[str, int] = {}
    bar = Progress("validate", total=len(args.files), unit="files", enabled=len(args.files) > 1 and not args.json)
    for path in args.files:
        bar.advance()
        report = validate_input(path, strict=args.strict)
        status = report.strict_status() if args.strict else report.status
        worst = max(worst, EXIT_CODES[status])
        if args.json:
            print(json.dumps(report.as_dict(strict=args.strict)))
        else:
            for issue in report.issues[: args.max_issues]:
                print(issue.format(path))
            hidden = len(report.issues) - args.max_issues
            if hidden > 0:
                print(f"{path}: ... and {hidden} more problem(s) (use --max-issues or --json)")
            frames = f", {len(report.trajectory.sequence)} frames" if report.trajectory else ""
            print(f"{path}: {status}{frames}, {len(report.errors)} error(s), {len(report.warnings)} warning(s)")
        if out_dir and report.trajectory is not None:
            name = safe_component(Path(path).name, default="trajectory.json")
            write_trajectory(report.trajectory, out_dir / name)
        counts[status] = counts.get(status, 0) + 1
    bar.close()
    if len(args.files) > 1 and not args.json:
        print(f"{len(args.files)} files: " + ", ".join(f"{n} {s}" for s, n in sorted(counts.items())))
    return worst


# ---------------------------------------------------------------- features

def cmd_features(args: argparse.Namespace) -> int:
    import numpy as np

    from socnav_stream.context import load_table, resolve_context
    from socnav_stream.features import FEATURE_NAMES, compute_steps, episode_arrays
    from socnav_stream.features.matrix import normalise, raw_matrix

    if not args.output and not args.json:
        raise SocnavError("give --output OUT.npy or --json")
    if args.output:
        problem = output_file_problem(args.output)
        if problem:
            raise SocnavError(problem)
    traj = _load(args.file)
    table = load_table(args.context_table) if args.context_table else None
    ctx = resolve_context(values=args.context_values, text=args.context,
                          file_context=traj.context_description, table=table, warn=_warn)
    steps = compute_steps(episode_arrays(traj), args.mode, args.frame_threshold)
    raw = raw_matrix(steps, ctx.values)
    mat = normalise(raw).astype(np.float32)
    for flag in steps.flags:
        _warn(f"{args.file}: {flag} (NaN in the features, as in the reference pipeline)")
    if args.output:
        np.save(args.output, mat)
        print(f"{args.output}: {mat.shape[0]} steps x {mat.shape[1]} features ({args.mode} mode, "
              f"context from {ctx.source})", file=sys.stderr)
    if args.json:
        src = raw if args.raw else mat
        for k in range(steps.n):
            row = {"step": k, "frame": int(steps.index[k]), "timestamp": float(steps.t[k])}
            row.update({n: _json_number(float(v)) for n, v in zip(FEATURE_NAMES, src[k], strict=True)})
            print(json.dumps(row))
    return 0


# ---------------------------------------------------------------- metrics

def cmd_metrics(args: argparse.Namespace) -> int:
    from socnav_stream.features import compute_steps, episode_arrays
    from socnav_stream.features.analytic import metrics_from_steps
    from socnav_stream.sim import example_trajectory
    from socnav_stream.spec import read_trajectory

    sources: list[tuple[str, Any]] = []
    if args.example:
        sources.append(("<bundled example>", read_trajectory(example_trajectory())))
    sources += [(p, None) for p in args.files]
    if not sources:
        raise SocnavError("give trajectory FILE(s), or --example for the bundled example")
    failed = 0
    rows = []
    for name, traj in sources:
        try:
            traj = traj if traj is not None else _load(name)
            steps = compute_steps(episode_arrays(traj), args.mode, args.frame_threshold)
        except SocnavError as exc:
            failed += 1
            msg = str(exc)
            print(f"socnav: error: {msg if isinstance(exc, TrajectoryError) else f'{name}: {msg}'}",
                  file=sys.stderr)
            continue
        rows.append((name, metrics_from_steps(steps)))
    if args.json:
        for name, m in rows:
            print(json.dumps({"file": name, "mode": args.mode, **{k: _json_number(v) for k, v in m.items()}}))
    else:
        for name, m in rows:
            print(f"{name} ({args.mode} mode)")
            width = max(len(k) for k in m)
            for k, v in m.items():
                print(f"  {k:<{width}}  {v:.4g}")
    return 1 if failed else 0


# ---------------------------------------------------------------- schemas

def cmd_schemas(args: argparse.Namespace) -> int:
    from socnav_stream.schemas import check_all, default_dir, write_all

    directory = Path(args.dir) if args.dir else default_dir()
    if args.check:
        stale = check_all(directory)
        if stale:
            raise SocnavError(f"stale or missing schema(s) in {directory}: {', '.join(stale)} "
                              "(run `socnav schemas` and commit the result)")
        print(f"{directory}: schemas up to date")
        return 0
    for path in write_all(directory):
        print(path)
    return 0


def _metrics_description() -> str:
    """`socnav metrics --help` text (a callable: `cli.Parser` calls it only when help is shown)."""
    from socnav_stream.features import METRICS

    return "Metrics and their aggregation rules:\n" + "\n".join(f"  {m.name}: {m.rule}" for m in METRICS)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("validate", help="check trajectory files against the SocNav format",
                       description="Exit status: 0 valid, 1 invalid (or warnings with --strict), 2 unreadable.")
    p.add_argument("files", nargs="+", metavar="FILE", help="SocNav trajectory .json or episode .mcap file(s)")
    p.add_argument("--strict", action="store_true", help="treat warnings as errors")
    p.add_argument("--json", action="store_true", help="one JSON report per file")
    p.add_argument("--fix", metavar="OUT_DIR", help="write the canonical form of every readable file here")
    p.add_argument("--max-issues", type=non_negative_int, default=50, help="problems printed per file (50)")
    p.set_defaults(run=cmd_validate)

    p = sub.add_parser("features", help="compute the (steps x 47) SN26 feature matrix of one file")
    p.add_argument("file", metavar="FILE", help="SocNav trajectory .json or episode .mcap file")
    add_context_args(p)
    add_mode_args(p)
    p.add_argument("--output", "-o", metavar="OUT.npy", help="write the float32 matrix here")
    p.add_argument("--json", action="store_true", help="print one JSON object of named values per step")
    p.add_argument("--raw", action="store_true", help="with --json: unnormalised values")
    p.set_defaults(run=cmd_features)

    p = sub.add_parser("metrics", help="analytic trajectory-level metrics (SN26_SPEC G.3)",
                       formatter_class=argparse.RawDescriptionHelpFormatter, description=_metrics_description)
    p.add_argument("files", nargs="*", metavar="FILE", help="SocNav trajectory .json or episode .mcap file(s)")
    p.add_argument("--example", action="store_true", help="include the bundled example episode")
    p.add_argument("--json", action="store_true", help="one JSON object per file")
    add_mode_args(p)
    p.set_defaults(run=cmd_metrics)

    p = sub.add_parser("schemas", help="write (or --check) the JSON Schemas in schemas/")
    p.add_argument("--check", action="store_true", help="fail if the checked-in schemas are stale")
    p.add_argument("--dir", help="schema directory (default: the repository's schemas/)")
    p.set_defaults(run=cmd_schemas)
