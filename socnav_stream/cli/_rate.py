"""`socnav rate serve|invite|export|status|queue` (the rating app, SN26_SPEC §H) and `socnav rescore`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from socnav_stream._argtypes import positive_int
from socnav_stream.cli._archive import _layout, _open_catalogue, parse_time
from socnav_stream.errors import RatingAppError, UsageError

DEFAULT_PORT = 8421
CAT_HELP = "catalogue URL (default: the SQLite catalogue in the archive), e.g. postgresql://user@host/db"


def _store(args: argparse.Namespace, sync: bool = False) -> Any:
    from socnav_stream.rating.store import RatingStore

    if not args.archive and not args.catalogue:
        raise UsageError("give --archive DIR (and/or --catalogue URL)")
    cat = _open_catalogue(args.archive, args.catalogue)
    if sync and args.archive:
        cat.sync(_layout(args.archive))
    return RatingStore(cat)


def _config(args: argparse.Namespace) -> Any:
    from socnav_stream.rating.service import ServeConfig, read_contexts
    from socnav_stream.ratings.controls import load_design

    return ServeConfig(
        count=args.count, milestone=args.milestone, design=load_design(args.design),
        contexts=read_contexts(args.contexts) if args.contexts else (), fleet=args.fleet,
        since=parse_time(args.since) if args.since else None, until=parse_time(args.until) if args.until else None,
        score_below=args.score_below, score_above=args.score_above, model=args.model, use_queue=args.queue,
        speed=args.speed, seed=args.seed, ethics=args.ethics,
        archive_root=str(Path(args.archive).resolve()) if args.archive and not args.catalogue else None)


def cmd_serve(args: argparse.Namespace) -> int:
    try:
        import uvicorn

        from socnav_stream.rating.app import create_app
    except ImportError as exc:
        raise RatingAppError(f"`socnav rate serve` needs the rate extra ({exc.name} is missing): "
                             "pip install 'socnav-stream[rate]'") from None
    from socnav_stream.rating.service import RatingService

    store = _store(args, sync=not args.no_sync)
    service = RatingService(store, _config(args))
    n = len(service.pool())
    print(f"socnav rate: {n} episode(s) to rate, {args.count} position(s) per rater; serving on "
          f"http://{args.host}:{args.port}/ (links: `socnav rate invite`)", file=sys.stderr, flush=True)
    uvicorn.run(create_app(service), host=args.host, port=args.port, log_level="warning", access_log=False)
    store.cat.close()
    return 0


def cmd_invite(args: argparse.Namespace) -> int:
    store = _store(args)
    base = args.base_url.rstrip("/")
    for rater, token in store.invite(args.count, args.note or ""):
        link = f"{base}/r/{token}"
        print(json.dumps({"rater": rater, "link": link}) if args.json else link)
    store.cat.close()
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from socnav_stream.rating.export import export

    store = _store(args)
    rep = export(store, args.out, finished_only=args.finished_only)
    store.cat.close()
    for m in rep.missing:
        print(f"socnav: warning: trajectory missing: {m}", file=sys.stderr)
    if args.json:
        print(json.dumps(rep.to_dict()))
    else:
        print(f"{len(rep.raters)} rater file(s), {rep.answers} answer(s), {rep.trajectories} trajectory file(s) "
              f"-> {rep.out}\nnext: socnav raters quality {rep.out / 'ratings'} --design {rep.out / 'design.json'}")
    return 0


def _f(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"


def cmd_status(args: argparse.Namespace) -> int:
    from socnav_stream.rating.export import status

    store = _store(args)
    st = status(store)
    store.cat.close()
    if args.json:
        print(json.dumps(st))
        return 0
    print(f"{st['invited']} rater(s) invited, {st['answers']} answer(s), {st['valid']} with all "
          f"{st['controls']} controls and {st['repeat_count']} repeats answered; mean inter-rater κ "
          f"{_f(st['kappa_inter_mean'])}" + ("" if st["kappa_available"] else " (κ needs scikit-learn)"))
    for r in st["raters"]:
        page = "finished" if r["finished"] else ("rating" if r["demographics"] else
                                                 ("consented" if r["consent"] else "invited"))
        print(f"  {r['rater']}  {page:<9} answers {r['answers']:>3}/{r['positions'] or '-'}  controls "
              f"{r['controls']}/{st['controls']}  repeats {r['repeats']}/{st['repeat_count']}  "
              f"κ_intra {_f(r['kappa_intra'])}{'  valid' if r['valid'] else ''}")
    return 0


def cmd_queue(args: argparse.Namespace) -> int:
    from socnav_stream.rating.queue import plan

    store = _store(args, sync=not args.no_sync)
    rows = store.cat.query(fleet=args.fleet, since=parse_time(args.since) if args.since else None,
                           until=parse_time(args.until) if args.until else None)
    entries = plan(rows, args.strategy, args.size, rated=store.answer_counts(), model=args.model,
                   other_model=args.other_model, threshold=args.threshold)
    if not entries:
        store.cat.close()
        raise RatingAppError(f"no episode qualifies for the {args.strategy} strategy (no scores yet?)")
    store.replace_queue(entries)
    store.cat.close()
    for e in entries:
        name = "/".join(e.episode)
        print(json.dumps({"rank": e.rank, "episode": name, "value": e.value, "why": e.why}) if args.json
              else f"{e.rank:>4}  {name}  {e.why}")
    if not args.json:
        print(f"{len(entries)} episode(s) queued ({args.strategy}); `socnav rate serve --queue` draws from them",
              file=sys.stderr)
    return 0


def cmd_rescore(args: argparse.Namespace) -> int:
    from socnav_stream.rating.rescore import make_scorer, rescore

    if not Path(args.model).is_file():
        raise UsageError(f"--model: {args.model}: no such file")
    scorer = make_scorer(args.model, context_table=args.context_table, threads=args.threads)
    layout = _layout(args.archive)
    cat = _open_catalogue(args.archive, args.catalogue)
    try:
        cat.sync(layout)
        rep = rescore(cat, layout, scorer, since=parse_time(args.since) if args.since else None, fleet=args.fleet,
                      batch=args.batch, retry_failed=args.retry_failed, dry_run=args.dry_run)
    finally:
        cat.close()
    for u in rep.unreadable:
        print(f"socnav: warning: {u}", file=sys.stderr)
    if args.json:
        print(json.dumps(rep.to_dict()))
    else:
        verb = "would score" if args.dry_run else "scored"
        n = rep.candidates - rep.skipped if args.dry_run else rep.scored
        print(f"{rep.model_id}: {verb} {n} episode(s), {rep.failed} failed, {rep.skipped} already scored by it "
              f"({rep.seconds:.1f} s); compare: socnav ls {args.archive} --model {rep.model_id}")
    return 0


def _common(p: argparse.ArgumentParser, archive_required: bool = False) -> None:
    p.add_argument("--archive", metavar="DIR", required=archive_required, help="the episode archive")
    p.add_argument("--catalogue", metavar="URL", help=CAT_HELP)


def _unit(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError("expected a number") from None
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError("must be in 0..1")
    return v


def _speed(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError("expected a number") from None
    if not 0.05 <= v <= 100.0:
        raise argparse.ArgumentTypeError("must be in 0.05..100")
    return v


def register(sub: Any) -> None:
    """Add `rate` (serve, invite, export, status, queue) and `rescore`."""
    rate = sub.add_parser("rate", help="rate archived episodes in the browser (survey app, §H)",
                          description="The rating loop's front: serve the survey app, invite raters, export their "
                                      "answers as rater files, choose what to rate next.")
    rsub = rate.add_subparsers(dest="rate_command", metavar="COMMAND", required=True)

    p = rsub.add_parser("serve", help="serve the rating web app (needs the rate extra)",
                        description="Raters open an invitation link (`socnav rate invite`): welcome, consent, "
                                    "instructions, demographics, then the rating loop. Assignment is on the "
                                    "server (§H.2): --count positions per rater, the control design's controls and "
                                    "repeats at their fixed positions, contexts balanced by category.")
    _common(p, archive_required=True)
    p.add_argument("--host", default="127.0.0.1", help="listen address")
    p.add_argument("--port", type=positive_int, default=DEFAULT_PORT, help="listen port")
    p.add_argument("--count", type=positive_int, default=300, help="positions per rater (the paper: 300)")
    p.add_argument("--milestone", type=positive_int, default=50, help="the counter's step: 'q/50 (up to 300)'")
    p.add_argument("--design", metavar="JSON", help="control design file (default: the paper's 15 controls, 5 repeats)")
    p.add_argument("--contexts", metavar="FILE", help="context pool: a context table CSV or one sentence a line "
                                                      "(default: the bundled context table)")
    p.add_argument("--fleet", help="only episodes of this fleet")
    p.add_argument("--since", metavar="T", help="only episodes started at or after T (YYYY-MM-DD, epoch, 3d)")
    p.add_argument("--until", metavar="T", help="only episodes started before T")
    p.add_argument("--score-below", type=float, metavar="X", help="only episodes scored below X (by --model)")
    p.add_argument("--score-above", type=float, metavar="X", help="only episodes scored above X (by --model)")
    p.add_argument("--model", metavar="ID", help="model id for the score band")
    p.add_argument("--queue", action="store_true", help="draw episodes from the rating queue (`socnav rate queue`)")
    p.add_argument("--speed", type=_speed, default=1.0, help="animation playback speed factor")
    p.add_argument("--seed", type=int, default=0, help="base seed of the assignment (per rater: seed and rater id)")
    p.add_argument("--ethics", default="Ethics approval reference: (not set; use --ethics)",
                   help="ethics reference shown on the consent page")
    p.add_argument("--no-sync", action="store_true", help="do not first index new files of the archive")
    p.set_defaults(run=cmd_serve)

    p = rsub.add_parser("invite", help="create raters and print their invitation links")
    _common(p)
    p.add_argument("--count", type=positive_int, default=1, help="how many links")
    p.add_argument("--base-url", default=f"http://127.0.0.1:{DEFAULT_PORT}", help="where `rate serve` is reachable")
    p.add_argument("--note", help="free text stored with the raters (e.g. the group invited)")
    p.add_argument("--json", action="store_true", help="one JSON object per rater (rater id and link)")
    p.set_defaults(run=cmd_invite)

    p = rsub.add_parser("export", help="write the answers as rater files (§A.9) plus trajectories and design",
                        description="OUT/ratings/*.json (rater files), OUT/design.json, OUT/trajectories/ (for "
                                    "`socnav label --trajectories`), OUT/episodes.json (id -> episode).")
    _common(p)
    p.add_argument("--out", metavar="DIR", required=True, help="output directory (new, empty or an earlier export)")
    p.add_argument("--finished-only", action="store_true", help="only raters who pressed send")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(run=cmd_export)

    p = rsub.add_parser("status", help="raters, answers, controls answered and κ so far")
    _common(p)
    p.add_argument("--json", action="store_true", help="print the status as one JSON object")
    p.set_defaults(run=cmd_status)

    p = rsub.add_parser("queue", help="choose which archived episodes to rate next",
                        description="uncertain: score closest to --threshold; low-score: lowest first; "
                                    "disagreement: largest spread between models (--model/--other-model, default "
                                    "all); coverage: even over context category and close reason. Replaces the "
                                    "stored queue; `rate serve --queue` draws from it.")
    _common(p, archive_required=True)
    p.add_argument("--strategy", choices=("uncertain", "low-score", "disagreement", "coverage"), default="uncertain",
                   help="how to choose (see above)")
    p.add_argument("--size", type=positive_int, default=100, help="queue length")
    p.add_argument("--model", metavar="ID", help="model whose scores count (default: the latest per episode)")
    p.add_argument("--other-model", metavar="ID", help="second model for --strategy disagreement")
    p.add_argument("--threshold", type=_unit, default=0.5, help="decision threshold for --strategy uncertain")
    p.add_argument("--fleet", help="only episodes of this fleet")
    p.add_argument("--since", metavar="T", help="only episodes started at or after T")
    p.add_argument("--until", metavar="T", help="only episodes started before T")
    p.add_argument("--no-sync", action="store_true", help="do not first index new files of the archive")
    p.add_argument("--json", action="store_true", help="one JSON object per queued episode")
    p.set_defaults(run=cmd_queue)

    p = sub.add_parser("rescore", help="score the archived backlog with a new model, beside the old scores",
                       description="Every catalogued episode without a result by the new model's id is scored; "
                                   "results go to the archive's score records and the catalogue (per model id). "
                                   "Re-running scores nothing twice.")
    p.add_argument("--model", metavar="NEW.onnx", required=True, help="the new SN26 ONNX model")
    p.add_argument("--archive", metavar="DIR", required=True, help="the episode archive")
    p.add_argument("--catalogue", metavar="URL", help=CAT_HELP)
    p.add_argument("--since", metavar="T", help="only episodes started at or after T (YYYY-MM-DD, epoch, 3d)")
    p.add_argument("--fleet", help="only episodes of this fleet")
    p.add_argument("--context-table", metavar="CSV|JSON", help="context table (default: the model's, else bundled)")
    p.add_argument("--batch", type=positive_int, default=32, help="episodes per onnxruntime run")
    p.add_argument("--threads", type=positive_int, default=1, help="onnxruntime intra-op threads")
    p.add_argument("--retry-failed", action="store_true", help="score again episodes whose result by it failed")
    p.add_argument("--dry-run", action="store_true", help="only count what would be scored")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(run=cmd_rescore)
