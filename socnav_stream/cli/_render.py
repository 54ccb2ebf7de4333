"""Seeing episodes: `socnav render` (top-down PNG/GIF/MP4 of a `.json` or `.mcap` episode) and `socnav view`
(a live Foxglove WebSocket view of the fleet)."""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path
from typing import Any

from socnav_stream.errors import SceneError, SocnavError


def _size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d{2,5})x(\d{2,5})", text.strip())
    if not m:
        raise argparse.ArgumentTypeError(f"{text!r} is not WIDTHxHEIGHT, e.g. 800x640")
    return int(m.group(1)), int(m.group(2))


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0:
        raise argparse.ArgumentTypeError("must be positive")
    return value


def load_episode(path: str) -> dict[str, Any]:
    """The trajectory dict of a `.json` file or an `.mcap` episode (attachment, else the raw channels)."""
    from socnav_stream.cli._archive import is_mcap, mcap_trajectory
    from socnav_stream.spec.reading import load_json

    raw = mcap_trajectory(path) if is_mcap(path) else load_json(path)
    if not isinstance(raw, dict):
        raise SceneError(f"{path}: not a SocNav trajectory (a JSON object)")
    return raw


def archived_score(path: str) -> tuple[float, str] | None:
    """The latest successful score record of an archived episode file (`.mcap` or `.json`), if any."""
    from socnav_stream.archive import Layout, ScoreStore

    p = Path(path).resolve()
    if len(p.parents) < 4:
        return None
    layout = Layout(p.parents[3])  # <root>/<fleet>/<robot>/<day>/<episode>.mcap
    try:
        ref = layout.parse(p)
        records = ScoreStore(layout).get(ref) if ref is not None else {}
    except (SocnavError, OSError):
        return None
    scored = [r for r in records.values() if isinstance(r.get("score"), int | float)]
    if not scored:
        return None
    best = max(scored, key=lambda r: r.get("scored_at") or 0.0)
    return float(best["score"]), str(best.get("model_id", ""))


def cmd_render(args: argparse.Namespace) -> int:
    from socnav_stream.scene import describe
    from socnav_stream.scene.render import frame_indices, render

    traj = load_episode(args.file)
    scene = describe(traj)
    score, model = args.score, args.model
    if score is None:
        found = archived_score(args.file)
        if found is not None:
            score, model = found[0], model or found[1]
    out = render(scene, args.output, frame=args.frame, fps=args.fps, size=args.size, score=score, model=model,
                 caption=args.caption)
    if out.suffix.lower() == ".png":
        what = f"frame {args.frame if args.frame is not None else len(scene.frames) - 1}"
    else:
        what = f"{len(frame_indices(scene, args.fps))} frames at {args.fps:g} fps"
    print(f"{out}: {what}, {args.size[0]}x{args.size[1]}", file=sys.stderr)
    return 0


def __getattr__(name: str) -> Any:
    """`ViewService` lives in `cli._view` (it needs `bus.service`, imported only when used)."""
    if name == "ViewService":
        from socnav_stream.cli._view import ViewService

        return ViewService
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def cmd_view(args: argparse.Namespace) -> int:
    from socnav_stream.bus.cli import open_bus, wait_for_signal
    from socnav_stream.cli._view import ViewService

    session = open_bus(args)
    try:
        service = ViewService(session, key_expr=args.keys, host=args.host, port=args.port, rate=args.rate)
        service.start()
        try:
            print(json.dumps({"view": f"ws://{args.host}:{service.port}", "keys": args.keys,
                              "layout": os.fspath(Path(__file__).resolve().parents[2] / "deploy"
                                                  / "foxglove-layout.json")}), flush=True)
            wait_for_signal()
        finally:
            service.stop()
    finally:
        session.close()
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("render", help="draw an episode (.json or .mcap) top-down as PNG, GIF or MP4",
                       description="A top-down picture (.png: one frame, default the last) or animation (.gif, "
                                   ".mp4: every frame at --fps, in episode time) in the style of the rating "
                                   "videos. Needs the `render` extra: pip install 'socnav-stream[render]'.")
    p.add_argument("file", metavar="FILE", help="trajectory .json or episode .mcap")
    p.add_argument("-o", "--output", required=True, metavar="OUT.png|.gif|.mp4",
                   help="picture or animation to write; the suffix chooses the format")
    p.add_argument("--frame", type=int, help="frame to draw for .png (default: the last; negative: from the end)")
    p.add_argument("--fps", type=_positive, default=10.0, help="animation frames per second of episode time (10)")
    p.add_argument("--size", type=_size, default=(800, 640), metavar="WxH", help="pixels (800x640)")
    p.add_argument("--score", type=float, help="SN26 score for the caption (default: the archived score record)")
    p.add_argument("--model", help="model id for the caption")
    p.add_argument("--caption", help="caption text instead of the episode's context")
    p.set_defaults(run=cmd_render)

    from socnav_stream.bus.cli import add_bus_args

    p = sub.add_parser("view", help="live Foxglove view of the fleet (WebSocket server)",
                       description="Runs a Foxglove WebSocket server streaming the live scene of every robot "
                                   "under --keys (one entity namespace per robot), the latest score and "
                                   "provisional score per robot, and episode events. In Foxglove: Open "
                                   "connection -> Foxglove WebSocket -> ws://HOST:PORT; layout: "
                                   "deploy/foxglove-layout.json. Needs foxglove-sdk: pip install "
                                   "'socnav-stream[view]'.")
    p.add_argument("--keys", default="socnav/**", metavar="KEYEXPR", help="what to show (socnav/**)")
    p.add_argument("--port", type=int, default=8765, help="WebSocket port (8765; 0: any free port)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (127.0.0.1)")
    p.add_argument("--rate", type=_positive, default=10.0, help="scene updates per second (10)")
    add_bus_args(p)
    p.set_defaults(run=cmd_view)
