"""The per-frame baseline as a whole process: `python bench/_baseline_score.py --state S.pt FILE...`.

What a user of the original pipeline runs to score files: for each file, `json.load`, the per-frame
Python + shapely features (`bench/_loop_features.py`) and the torch SN26-GRU at batch 1 under
`torch.no_grad()`, one JSON line {"name", "score"} per file on stdout. One thread (torch, BLAS).
It prints its start-up CPU seconds (`startup-cpu-s S`) on stderr before the first file.
`--state` is a `torch.save`d {"arch": Architecture.as_dict(), "state": state_dict} (written by
bench/scoring.py); `--context-values` are the 10 context values.
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"
os.environ["OPENBLAS_NUM_THREADS"] = "1"
os.environ["MKL_NUM_THREADS"] = "1"

import argparse
import json
import sys
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent
for p in (BENCH, BENCH.parent):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

import torch  # noqa: E402
from _loop_features import loop_features  # noqa: E402

from socnav_stream.training.model import SN26GRU, Architecture  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--state", required=True)
    parser.add_argument("--context-values", nargs=10, type=float, required=True)
    parser.add_argument("files", nargs="+")
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.set_num_interop_threads(1)
    saved = torch.load(args.state)
    arch = saved["arch"]
    arch["linear_layers"] = tuple(arch["linear_layers"])
    module = SN26GRU(Architecture(**arch)).eval()
    module.load_state_dict(saved["state"])
    out = sys.stdout
    # start-up CPU (interpreter, imports, model): bench/scoring.py subtracts it for all but one chunk
    print(f"startup-cpu-s {time.process_time():.6f}", file=sys.stderr)
    for path in args.files:
        with open(path, encoding="utf-8") as fh:
            episode = json.load(fh)
        feats = loop_features(episode, args.context_values)
        with torch.no_grad():
            score = float(module(torch.from_numpy(feats)[None], torch.tensor([len(feats)]))[0])
        out.write(json.dumps({"name": path, "score": score}) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
