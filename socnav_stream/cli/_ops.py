"""`socnav status`: who is alive, open episodes, queue depths, scoring lag, unscored archived episodes."""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path
from typing import Any

from socnav_stream.cli._stream import add_bus_args, open_bus


def collect_status(session: Any, wait: float = 1.5) -> dict[str, Any]:
    from socnav_stream.wire import keys
    from socnav_stream.wire.codec import Rejection, decode
    from socnav_stream.wire.messages import ServiceStatus

    statuses: dict[str, dict[str, Any]] = {}
    lock = threading.Lock()

    def on_status(sample: Any) -> None:
        try:
            st = decode(ServiceStatus, sample.payload.to_bytes())
        except Rejection:
            return
        with lock:
            statuses[f"{st.role}/{st.id}"] = st.model_dump(mode="json")

    sub = session.declare_subscriber(keys.ALL_STATUS, on_status)
    alive: dict[str, list[str]] = {}
    for reply in session.liveliness().get(keys.alive("**"), timeout=wait):
        if reply.ok is not None:
            parts = str(reply.ok.key_expr).split("/")[2:]
            if parts:
                alive.setdefault(parts[0], []).append("/".join(parts[1:]))
    deadline = time.monotonic() + wait
    while time.monotonic() < deadline:
        time.sleep(0.1)
    sub.undeclare()
    with lock:
        services = dict(statuses)
    open_eps: dict[str, str] = {}
    for st in services.values():
        open_eps.update(st.get("open_episodes") or {})
    return {"alive": {k: sorted(v) for k, v in sorted(alive.items())}, "services": services,
            "open_episodes": open_eps}


def unscored(archive: Path, model_id: str | None) -> list[str]:
    from socnav_stream.archive import iter_episodes

    out = []
    for path in iter_episodes(archive):
        scores = list(path.parent.glob(f"{path.stem}.score.*.json"))
        if model_id:
            scores = [p for p in scores if p.name == f"{path.stem}.score.{model_id}.json"]
        if not scores:
            out.append(str(path.relative_to(archive).with_suffix("")))
    return out


def cmd_status(args: argparse.Namespace) -> int:
    session = open_bus(args)
    try:
        report = collect_status(session, args.wait)
    finally:
        session.close()
    if args.archive:
        report["unscored"] = unscored(Path(args.archive), args.model_id)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    alive = report["alive"]
    print("alive:")
    for role in ("robot", "aggregator", "worker", "exporter"):
        ids = alive.get(role, [])
        print(f"  {role + 's':<12} {len(ids):>4}  {', '.join(ids[:12])}{' ...' if len(ids) > 12 else ''}")
    print("services:")
    for name, st in sorted(report["services"].items()):
        lag = f"  lag {st['lag_s']:.3f} s" if st.get("lag_s") is not None else ""
        c = st.get("counters") or {}
        extra = ", ".join(f"{k} {v}" for k, v in c.items() if v)
        print(f"  {name:<28} queue {st['queue_depth']}/{st['queue_capacity']}{lag}  {extra}")
    print(f"open episodes: {len(report['open_episodes'])}")
    for robot, ep in sorted(report["open_episodes"].items()):
        print(f"  {robot:<28} {ep}")
    if "unscored" in report:
        print(f"unscored archived episodes: {len(report['unscored'])}")
        for ep in report["unscored"][:20]:
            print(f"  {ep}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("status", help="who is alive, open episodes, queue depths, scoring lag, unscored episodes")
    p.add_argument("--json", action="store_true")
    p.add_argument("--wait", type=float, default=1.5, help="seconds to listen for status messages (1.5)")
    p.add_argument("--archive", metavar="DIR", help="also list archived episodes without a score")
    p.add_argument("--model-id", help="with --archive: unscored for this model id (default: no score at all)")
    add_bus_args(p)
    p.set_defaults(run=cmd_status)
