"""`socnav status`: who is alive, open episodes, queue depths, scoring lag, unscored archived episodes."""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

from socnav_stream._argtypes import positive_float
from socnav_stream.bus.cli import add_bus_args, open_bus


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
    from socnav_stream.archive import Layout, ScoreStore

    layout = Layout(archive)
    store = ScoreStore(layout)
    out = []
    for ref in layout.iter_closed():
        if not layout.trajectory_path(ref).is_file():
            continue
        scores = store.get(ref)
        if model_id:
            ok = store.has(ref, model_id)
        else:
            ok = any(rec.get("score") is not None for rec in scores.values())
        if not ok:
            out.append(ref.name)
    return out


def cmd_status(args: argparse.Namespace) -> int:
    session = open_bus(args)
    try:
        report = collect_status(session, args.wait)
    finally:
        session.close()
    if args.archive:
        report["unscored"] = unscored(Path(args.archive), args.model_id)
    services = {k: v for k, v in report["alive"].items() if k != "robot"}
    rc = 0
    if not any(services.values()) and not report["services"]:
        where = f"at {', '.join(args.connect)}" if args.connect else "without --connect (this process only)"
        print(f"socnav: warning: no aggregator, worker or exporter is alive {where}: is the router running, and "
              "do the services use the same --connect?", file=sys.stderr)
        rc = 1
    if args.json:
        print(json.dumps(report, indent=2))
        return rc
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
    return rc


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("status", help="who is alive, open episodes, queue depths, scoring lag, unscored episodes",
                       description="Exit status 1 when no service (aggregator, worker, exporter) is alive.")
    p.add_argument("--json", action="store_true", help="the report as one JSON object")
    p.add_argument("--wait", type=positive_float, default=1.5, help="seconds to listen for status messages (1.5)")
    p.add_argument("--archive", metavar="DIR", help="also list archived episodes without a score")
    p.add_argument("--model-id", help="with --archive: unscored for this model id (default: no score at all)")
    add_bus_args(p)
    p.set_defaults(run=cmd_status)
