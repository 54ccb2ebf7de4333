"""Benchmark: archive write cost per sample, one thread (run as `python bench/archive_write.py [--n N]`).

Compares `EpisodeWriter.add` (lean unchunked MCAP records, checks inline) with the generic
`mcap.writer.Writer(use_chunking=False)` the first archive version used, on the same alternating robot
(~120 B) and humans (5 people, ~300 B) payloads, flushed to the OS every second; plus the close (summary,
two fsyncs: MCAP and trajectory JSON).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent
if str(BENCH.parent) not in sys.path:
    sys.path.insert(0, str(BENCH.parent))

from mcap.writer import CompressionType, Writer  # noqa: E402

from socnav_stream.archive import EpisodeWriter, Layout  # noqa: E402

ROBOT = json.dumps({"v": 1, "t": 1.7e9, "seq": 12, "x": 1.2345, "y": 2.3456, "angle": 0.5, "speed_x": 0.3,
                    "speed_y": 0.0, "speed_a": 0.1}).encode()
HUMANS = json.dumps({"v": 1, "t": 1.7e9, "people": [{"id": i, "x": 1.0 + i, "y": 2.0, "angle": 0.1}
                                                   for i in range(5)]}).encode()


def generic(root: str, n: int) -> tuple[float, float]:
    fh = open(Path(root) / "generic.mcap", "wb")
    w = Writer(fh, use_chunking=False, compression=CompressionType.NONE)
    w.start(profile="socnav", library="bench")
    ids = {}
    for stream in ("robot", "humans"):
        sid = w.register_schema(f"socnav.{stream}", "jsonschema", b"{}")
        ids[stream] = w.register_channel(f"/{stream}", "json", sid)
    last = time.monotonic()
    ns = time.time_ns()
    t = time.perf_counter()
    for i in range(n):
        stream, payload = ("robot", ROBOT) if i % 2 else ("humans", HUMANS)
        w.add_message(ids[stream], ns + i, payload, ns + i, i)
        now = time.monotonic()
        if now - last >= 1.0:
            fh.flush()
            last = now
    mid = time.perf_counter()
    w.finish()
    fh.flush()
    os.fsync(fh.fileno())
    fh.close()
    return (mid - t) / n * 1e6, (time.perf_counter() - mid) * 1e3


def archive(root: str, n: int) -> tuple[float, float]:
    layout = Layout(root)
    w = EpisodeWriter(layout, layout.claim("f", "r", f"e{time.monotonic_ns()}", time.time()), flush_interval=1.0)
    ns = time.time_ns()
    t = time.perf_counter()
    for i in range(n):
        w.add("robot" if i % 2 else "humans", ROBOT if i % 2 else HUMANS, ns + i, ns + i)
    mid = time.perf_counter()
    w.close(b"{}", {"reason": "end"})
    return (mid - t) / n * 1e6, (time.perf_counter() - mid) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200_000, help="samples per run (200000)")
    parser.add_argument("--runs", type=int, default=3, help="runs per writer; the best is reported (3)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="socnav-archive-bench-") as root:
        rows = []
        for name, fn in (("mcap.writer.Writer, unchunked (first archive)", generic),
                         ("archive.EpisodeWriter.add", archive)):
            best = min((fn(root, args.n) for _ in range(args.runs)), key=lambda r: r[0])
            rows.append((name, *best))
    print(f"{'writer':<48} {'us/sample':>10} {'close ms':>9}")
    for name, us, ms in rows:
        print(f"{name:<48} {us:>10.2f} {ms:>9.1f}")


if __name__ == "__main__":
    main()
