"""Archive commands: ls, info, catalogue rebuild, archive prune; and `.mcap` input for every file command."""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import re
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

from socnav_stream.errors import CatalogueError, SocnavError, TrajectoryError, UnreadableFileError

MCAP_MAGIC = b"\x89MCAP"


# ---------------------------------------------------------------- .mcap as input of file commands

def is_mcap(path: str | os.PathLike[str]) -> bool:
    """Whether `path` is an MCAP file (by name, `.mcap` / `.mcap.active`, or by its magic bytes)."""
    name = os.fspath(path)
    if name.endswith((".mcap", ".mcap.active", ".mcap.active.recovering")):
        return True
    try:
        with open(name, "rb") as fh:
            return fh.read(5) == MCAP_MAGIC
    except OSError:
        return False


def _builder(fleet: str, robot: str, episode: str) -> Any:
    from socnav_stream.aggregator.assembly import EpisodeBuilder, Rules

    return EpisodeBuilder(fleet or "fleet", robot or "robot", episode or "episode", Rules())


def mcap_trajectory(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The SocNav trajectory of an episode MCAP: its attachment, else rebuilt from the raw channels with
    the aggregator's own assembly rules. Raises UnreadableFileError (one line) if neither works."""
    from socnav_stream.archive import trajectory_from_mcap

    try:
        return trajectory_from_mcap(path, builder=_builder)
    except SocnavError as exc:
        msg = str(exc)
        raise UnreadableFileError(msg if os.fspath(path) in msg else f"{os.fspath(path)}: {msg}") from None


def trajectory_input(path: str | os.PathLike[str]) -> str | dict[str, Any]:
    """What `read_trajectory` should read for a file argument: the path itself, or for an `.mcap`
    episode its trajectory dict (see `mcap_trajectory`)."""
    return mcap_trajectory(path) if is_mcap(path) else os.fspath(path)


def read_input(path: str | os.PathLike[str], on_warning: Any = None) -> Any:
    """`spec.read_trajectory` for a `.json` or `.mcap` file argument (errors name the file)."""
    from socnav_stream.spec.reading import read_trajectory

    src = trajectory_input(path)
    if isinstance(src, str):
        return read_trajectory(src, on_warning=on_warning)
    try:
        return read_trajectory(src, on_warning=on_warning)
    except TrajectoryError as exc:
        raise TrajectoryError(str(exc).replace("<dict>", os.fspath(path), 1)) from None


def validate_input(path: str | os.PathLike[str], strict: bool = False) -> Any:
    """`spec.validate.validate_file` for a `.json` or `.mcap` file (an MCAP's trajectory is validated)."""
    from socnav_stream.spec.issues import Issue
    from socnav_stream.spec.validate import FileReport, validate_file

    if not is_mcap(path):
        return validate_file(path, strict=strict)
    name = os.fspath(path)
    try:
        raw = mcap_trajectory(path)
    except UnreadableFileError as exc:
        return FileReport(name, "unreadable", [Issue("error", "(file)", str(exc).removeprefix(f"{name}: "))])
    return validate_file(path, strict=strict, data=raw)


def load_episode_input(path: str | os.PathLike[str]) -> Any:
    """`features.fast.load_episode` (what `socnav score` reads) for a `.json` or `.mcap` file."""
    from socnav_stream.features.fast import parse_episode, read_episode_bytes

    name = os.fspath(path)
    if not name.endswith((".mcap", ".mcap.active", ".mcap.active.recovering")):
        data = read_episode_bytes(path)  # one read: the MCAP magic is checked on the bytes (as `is_mcap` does)
        if data[:5] != MCAP_MAGIC:
            return parse_episode(data, name)
    return parse_episode(json.dumps(mcap_trajectory(path)).encode(), name)


# ---------------------------------------------------------------- parsing helpers

_REL = re.compile(r"^\s*(\d+(?:\.\d*)?)\s*([smhdw])(?:\s*ago)?\s*$")
_UNIT_S = {"s": 1, "m": 60, "h": 3600, "d": 86400, "w": 604800}


def parse_time(text: str, now: float | None = None) -> float:
    """Wall-clock seconds since the epoch from `2026-12-16`, `2026-12-16T14:00` (UTC unless an offset is
    given), an epoch number, or a relative age `90m`, `2h`, `3d`, `1w` (that long ago)."""
    now = time.time() if now is None else now
    m = _REL.match(text)
    if m:
        return now - float(m.group(1)) * _UNIT_S[m.group(2)]
    try:
        return float(text)
    except ValueError:
        pass
    try:
        when = _dt.datetime.fromisoformat(text.strip().replace("Z", "+00:00"))
    except ValueError:
        raise CatalogueError(f"bad time {text!r}: use YYYY-MM-DD[THH:MM[:SS]][+HH:MM], epoch seconds, "
                             "or an age like 2h, 3d") from None
    if when.tzinfo is None:
        when = when.replace(tzinfo=_dt.UTC)
    return when.timestamp()


def _iso(t: float | None) -> str:
    if t is None:
        return "-"
    return _dt.datetime.fromtimestamp(t, tz=_dt.UTC).strftime("%Y-%m-%d %H:%M:%S")


def _open_catalogue(archive: str | None, url: str | None) -> Any:
    from socnav_stream.catalogue import Catalogue

    if url:
        root = archive if archive and Path(archive).is_dir() else None
        return Catalogue.open(url, archive_root=root)
    if not archive or not Path(archive).is_dir():
        raise CatalogueError(f"{archive}: no such archive directory")
    return Catalogue.open(archive)


def _layout(archive: str) -> Any:
    from socnav_stream.archive import Layout

    if not Path(archive).is_dir():
        raise CatalogueError(f"{archive}: no such archive directory")
    return Layout(archive)


# ---------------------------------------------------------------- ls

def cmd_ls(args: argparse.Namespace) -> int:
    now = time.time()
    cat = _open_catalogue(args.archive, args.catalogue)
    try:
        if not args.no_sync and Path(args.archive).is_dir():
            cat.sync(_layout(args.archive))
        rows = cat.query(fleet=args.fleet, robot=args.robot,
                         since=parse_time(args.since, now) if args.since else None,
                         until=parse_time(args.until, now) if args.until else None,
                         score_below=args.score_below, score_above=args.score_above, reason=args.reason,
                         model=args.model, tag=args.tag, state=args.state, limit=args.limit)
    finally:
        cat.close()
    if args.json:
        for r in rows:
            print(json.dumps(r.as_dict(), sort_keys=True))
        return 0
    if not rows:
        print("no matching episodes", file=sys.stderr)
        return 0
    names = [r.name for r in rows]
    width = max(len(n) for n in [*names, "episode"])
    print(f"{'episode':<{width}}  {'started (UTC)':<19}  {'dur s':>7}  {'frames':>6}  {'lost':>4}  {'late':>4}  "
          f"{'score':>6}  {'state':<9}  reason")
    for r in rows:
        sc = r.score(args.model)
        score = f"{sc:6.3f}" if sc is not None else "     -"
        dur = f"{r.duration:7.1f}" if r.duration is not None else "      -"
        print(f"{r.name:<{width}}  {_iso(r.started_at):<19}  {dur}  {r.frames:>6}  {r.lost_samples:>4}  "
              f"{r.late_samples:>4}  {score}  {_state(r, args.model):<9}  {r.reason}")
    print(f"{len(rows)} episode(s)", file=sys.stderr)
    return 0


def _state(row: Any, model: str | None) -> str:
    state = row.state_for(model)
    results = [row.scores[model]] if model in row.scores else list(row.scores.values())
    if state == "scored" and all(r.get("score") is None for r in results):
        return "failed"  # a result without a score (e.g. too few steps)
    return state


# ---------------------------------------------------------------- info

def _infer_root(path: Path) -> Path | None:
    """The archive root of a file at <root>/<fleet>/<robot>/<day>/<file>, if it looks like one."""
    parts = path.resolve().parents
    if len(parts) >= 4 and re.fullmatch(r"\d{4}-\d{2}-\d{2}", path.resolve().parent.name):
        return parts[3]
    return None


def _resolve_episode(ident: str, archive: str | None, url: str | None) -> Path:
    if not archive:
        raise CatalogueError(f"{ident}: no such file; to look up an episode id give --archive DIR")
    layout = _layout(archive)
    parts = ident.strip("/").split("/")
    if len(parts) in (3, 4):
        ref = layout.find(parts[0], parts[1], parts[-1])
        mcap = layout.closed_mcap(ref) if ref is not None else None  # the journal while it is being finished
        if mcap is None:
            raise CatalogueError(f"{ident}: no closed episode with this id in {archive}")
        return Path(mcap)
    if len(parts) != 1:
        raise CatalogueError(f"{ident}: give an MCAP file, EPISODE, FLEET/ROBOT/EPISODE or FLEET/ROBOT/DAY/EPISODE")
    cat = _open_catalogue(archive, url)
    try:
        rows = cat.find(ident)
        if not rows:
            cat.sync(layout)
            rows = cat.find(ident)
    finally:
        cat.close()
    if not rows:
        raise CatalogueError(f"{ident}: no episode with this id in {archive}")
    if len(rows) > 1:
        raise CatalogueError(f"{ident} is ambiguous: {', '.join(r.name for r in rows[:10])} (give FLEET/ROBOT/{ident})")
    ref = layout.find(rows[0].fleet, rows[0].robot, rows[0].episode)
    mcap = layout.closed_mcap(ref) if ref is not None else None
    if mcap is None:
        raise CatalogueError(f"{rows[0].name} is catalogued but its MCAP is gone (run `socnav catalogue rebuild`)")
    return Path(mcap)


def episode_summary(path: Path, archive: str | None = None) -> dict[str, Any]:
    """Everything `socnav info` shows about one episode MCAP (see `cmd_info`)."""
    from socnav_stream.archive import Layout, ScoreStore, read_episode
    from socnav_stream.catalogue import sha256_file
    from socnav_stream.catalogue.files import info_from_read

    read = read_episode(path)
    info = info_from_read(read)
    topics: Counter[str] = Counter()
    for s in read.samples:
        topics["/" + s.stream] += 1
        if s.stream == "rejected":
            topics["/rejected/info"] += 1
    for topic, _ns, _data in read.foreign:
        topics["/" + topic] += 1
    times = [s.receive_ns for s in read.samples] + [ns for _t, ns, _d in read.foreign]
    out: dict[str, Any] = {"file": str(path), "size": path.stat().st_size, "sha256": sha256_file(path),
                           "complete": not read.truncated, **info}
    if read.truncated:
        out["error"] = read.error
    out["duration"] = (info["t_end"] - info["t_start"]) if info.get("t_start") is not None and \
        info.get("t_end") is not None else None
    out["received_span"] = (max(times) - min(times)) / 1e9 if times else None
    out["messages"] = sum(topics.values())
    out["topics"] = dict(sorted(topics.items()))
    out["trajectory_attached"] = read.trajectory is not None
    root = Path(archive) if archive else _infer_root(path)
    out["scores"] = {}
    if root is not None:
        layout = Layout(root)
        ref = layout.parse(path)
        if ref is not None:
            traj = layout.trajectory_path(ref)
            out["trajectory_file"] = {"path": str(traj), "size": traj.stat().st_size} if traj.is_file() else None
            if path.name != layout.mcap_path(ref).name and traj.is_file():  # committed, MCAP being finished
                out["finishing"] = True
                out["error"] = "closed; its MCAP is being finished (this is the journal; trajectory: the JSON)"
            out["scores"] = ScoreStore(layout).get(ref)
    return out


def cmd_info(args: argparse.Namespace) -> int:
    target = Path(args.target)
    if target.is_file():
        if not is_mcap(target):
            raise SocnavError(f"{target}: not an MCAP episode file (give FILE.mcap or an episode id)")
        path = target
    elif target.exists():
        raise SocnavError(f"{target}: not a file")
    else:
        path = _resolve_episode(args.target, args.archive, args.catalogue)
    summary = episode_summary(path, args.archive)
    if args.json:
        print(json.dumps(summary, sort_keys=True, default=str))
        return 0
    s = summary
    dur = f"{s['duration']:.2f} s" if s["duration"] is not None else "-"
    rows = [
        ("file", f"{s['file']} ({s['size']} bytes{'' if s['complete'] else ', TRUNCATED: ' + s.get('error', '')})"),
        ("sha256", s["sha256"]),
        ("episode", f"{s['fleet']}/{s['robot']}/{s['episode']}"),
        ("started", f"{_iso(s['started_at'])} UTC"), ("closed", f"{_iso(s['closed_at'])} UTC"),
        ("duration", f"{dur} (producer clock)"),
        ("frames", str(s["frames"])), ("close reason", s["reason"] or "-"),
        ("context", s["context"] or "-"),
        ("task", json.dumps({k: v for k, v in s["task"].items() if v is not None and k != "v"})
         if s["task"] else "-"),
        ("lost/late/rejected", f"{s['lost_samples']} / {s['late_samples']} / {s['rejected_samples']}"),
        ("trajectory", ("attached" if s["trajectory_attached"] else "not attached")
         + (f"; {s['trajectory_file']['path']} ({s['trajectory_file']['size']} bytes)"
            if s.get("trajectory_file") else "")),
        ("messages", str(s["messages"])),
    ]
    for k, v in rows:
        print(f"{k + ':':<20}{v}")
    width = max([len(t) for t in s["topics"]] + [5])
    for topic, n in s["topics"].items():
        print(f"  {topic:<{width}}  {n:>7} msgs")
    if s["scores"]:
        print(f"{'scores:':<20}")
        for mid, res in sorted(s["scores"].items()):
            val = res.get("score")
            print(f"  {mid}: {f'{val:.4f}' if isinstance(val, (int, float)) else '-'}"
                  + (f"  error: {res['error']}" if res.get("error") else "")
                  + (f"  ({res.get('flavour')}, {res.get('steps')} steps)" if res.get("flavour") else ""))
    else:
        print(f"{'scores:':<20}none")
    return 0


# ---------------------------------------------------------------- catalogue rebuild

def cmd_catalogue_rebuild(args: argparse.Namespace) -> int:
    layout = _layout(args.archive)
    cat = _open_catalogue(args.archive, args.catalogue)
    try:
        rep = cat.rebuild(layout, full=not args.incremental, hash_files=not args.no_hash)
        url = cat.url
    finally:
        cat.close()
    print(f"{url}: {rep.episodes} episode(s) ({rep.added} added, {rep.updated} refreshed, {rep.removed} removed), "
          f"{rep.scores} score record(s)")
    for bad in rep.unreadable:
        print(f"socnav: warning: {bad}: unreadable, not catalogued", file=sys.stderr)
    return 0


# ---------------------------------------------------------------- archive prune

def cmd_prune(args: argparse.Namespace) -> int:
    from socnav_stream.catalogue import parse_size
    from socnav_stream.catalogue.prune import human_size

    max_size = parse_size(args.max_size) if args.max_size is not None else None
    layout = _layout(args.archive)
    cat = _open_catalogue(args.archive, args.catalogue)
    try:
        plan = cat.prune(layout, older_than_days=args.older_than, max_size=max_size, keep_rated=args.keep_rated,
                         include_unscored=args.include_unscored, model=args.model, dry_run=args.dry_run)
    finally:
        cat.close()
    verb = "would delete" if args.dry_run else "deleted"
    if args.json:
        for item in plan.delete:
            print(json.dumps({"episode": item.ref.name, "why": item.why, "bytes": item.size,
                              "files": [str(p) for p in item.files], "dry_run": args.dry_run}))
    else:
        for item in plan.delete:
            print(f"{verb} {item.ref.name} ({item.why}, {human_size(item.size)})")
    kept = ", ".join(f"{n} {k}" for k, n in sorted(plan.protected.items()) if n) or "none"
    print(f"{verb} {len(plan.delete)} episode(s), {human_size(plan.freed)}; archive {human_size(plan.total_before)}"
          f" -> {human_size(plan.total_after)}; protected: {kept}", file=sys.stderr)
    if plan.size_unreachable:
        print(f"socnav: warning: the archive stays above --max-size {args.max_size}: the rest is protected "
              "(unscored, open or rated; see --include-unscored)", file=sys.stderr)
    for p in plan.problems:
        print(f"socnav: error: {p}", file=sys.stderr)
    return 1 if plan.problems else 0


def _days(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError("DAYS must be a number") from None
    if v < 0:
        raise argparse.ArgumentTypeError("DAYS must be >= 0")
    return v


def register(sub: argparse._SubParsersAction) -> None:
    cat_help = "catalogue URL (default: the SQLite catalogue in ARCHIVE), e.g. postgresql://user@host/db"
    p = sub.add_parser("ls", help="list archived episodes (queries the catalogue)",
                       description="Times: YYYY-MM-DD[THH:MM] (UTC), epoch seconds, or an age like 2h, 3d. "
                                   "--since/--until select by episode start.")
    p.add_argument("archive", metavar="ARCHIVE", help="archive root directory (as given to the aggregator's --archive)")
    p.add_argument("--fleet", action="append", help="only this fleet (repeatable)")
    p.add_argument("--robot", action="append", help="only this robot (repeatable)")
    p.add_argument("--since", metavar="T", help="started at or after T")
    p.add_argument("--until", metavar="T", help="started before T")
    p.add_argument("--score-below", type=float, metavar="X", help="a score (by --model, else any model) below X")
    p.add_argument("--score-above", type=float, metavar="X", help="a score (by --model, else any model) above X")
    p.add_argument("--reason", metavar="TEXT", help="close reason, exact or a glob (e.g. 'idle*')")
    p.add_argument("--model", metavar="ID", help="only episodes with a result by this model; show its score")
    p.add_argument("--tag", help="only episodes with this tag")
    p.add_argument("--state", choices=("closed", "announced", "scored", "unscored"),
                   help="scored / unscored (by --model, else by any model); closed, announced: that state and "
                        "not scored yet")
    p.add_argument("--limit", type=int, metavar="N", help="at most N episodes, the earliest started first")
    p.add_argument("--json", action="store_true", help="one JSON object per episode")
    p.add_argument("--catalogue", metavar="URL", help=cat_help)
    p.add_argument("--no-sync", action="store_true", help="do not first index new files of ARCHIVE")
    p.set_defaults(run=cmd_ls)

    p = sub.add_parser("info", help="what one archived episode holds (like `mcap info`)")
    p.add_argument("target", metavar="FILE.mcap|EPISODE_ID",
                   help="an episode MCAP, or EPISODE / FLEET/ROBOT/EPISODE with --archive")
    p.add_argument("--archive", metavar="DIR", help="archive to look the episode (and its scores) up in")
    p.add_argument("--catalogue", metavar="URL", help=cat_help)
    p.add_argument("--json", action="store_true", help="the summary as one JSON object")
    p.set_defaults(run=cmd_info)

    p = sub.add_parser("catalogue", help="the episode catalogue (SQLite in the archive, or PostgreSQL)")
    csub = p.add_subparsers(dest="catalogue_command", metavar="SUBCOMMAND", required=True)
    q = csub.add_parser("rebuild", help="recreate the catalogue from the archive's files")
    q.add_argument("archive", metavar="ARCHIVE", help="archive root directory to index")
    q.add_argument("--catalogue", metavar="URL", help=cat_help)
    q.add_argument("--incremental", action="store_true", help="only new or changed episodes")
    q.add_argument("--no-hash", action="store_true", help="skip sha256 of the files (faster)")
    q.set_defaults(run=cmd_catalogue_rebuild)

    p = sub.add_parser("archive", help="archive maintenance")
    asub = p.add_subparsers(dest="archive_command", metavar="SUBCOMMAND", required=True)
    q = asub.add_parser("prune", help="delete old episodes by age and/or total size",
                        description="Never deletes open (.active) or unscored episodes (unless "
                                    "--include-unscored). Age first, then oldest first down to --max-size.")
    q.add_argument("archive", metavar="ARCHIVE", help="archive root directory to prune")
    q.add_argument("--older-than", type=_days, metavar="DAYS", help="delete episodes closed more than DAYS ago")
    q.add_argument("--max-size", metavar="SIZE", help="then delete oldest until the archive fits, e.g. 50G, 500M")
    q.add_argument("--keep-rated", action="store_true", help="never delete rated episodes")
    q.add_argument("--include-unscored", action="store_true", help="unscored episodes may be deleted too")
    q.add_argument("--model", metavar="ID", help="'scored' means scored by this model (default: any)")
    q.add_argument("--dry-run", action="store_true", help="only list what would be deleted")
    q.add_argument("--json", action="store_true", help="one JSON object per deleted episode")
    q.add_argument("--catalogue", metavar="URL", help=cat_help)
    q.set_defaults(run=cmd_prune)
