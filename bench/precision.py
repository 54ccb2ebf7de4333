"""Reduced-precision SN26-GRU on onnxruntime vs fp32 (issue 11.6): `python bench/precision.py [--quick]`.

One thread. The paper-size SN26-GRU with random weights (as in bench/scoring.py) is exported to fp32 ONNX,
then `onnxruntime.quantization.quantize_dynamic` (int8 weights, dynamic uint8 activations; the path that
uses the CPU's VNNI/AMX int8 kernels) makes the int8 variant. onnxruntime's CPU provider has no bf16 (or
int8) GRU kernel and its bf16 fast-math GEMM switch (`mlas.enable_gemm_fastmath_arm64_bfloat16`) is
ARM64-only, so there is no bf16 variant behind the same `Scorer` API. Both score the same files as bench/
scoring.py (N_SIM simulated episodes, copies time-shifted to reach N_FILES >= 1,000) through `Scorer`
(length-bucketed batches of <= 32); reported: which nodes were quantised, time per pass (median),
speed-up, and max / p99 |Δscore| against fp32. Ship rule: opt-in only if |Δscore| <= 2e-3 on all files
and >= 1.5x faster.
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"
os.environ["OPENBLAS_NUM_THREADS"] = "1"
os.environ["MKL_NUM_THREADS"] = "1"

import argparse
import collections
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve().parent
for p in (BENCH, BENCH.parent):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

import onnx  # noqa: E402
import onnxruntime as ort  # noqa: E402
import torch  # noqa: E402
from _common import machine  # noqa: E402
from _episodes import CONTEXT  # noqa: E402
from onnxruntime.quantization import QuantType, quantize_dynamic  # noqa: E402

from socnav_stream.features import compute_steps, feature_matrix  # noqa: E402
from socnav_stream.features.fast import parse_episode  # noqa: E402
from socnav_stream.sim.scenario import Scenario, run_episode  # noqa: E402
from socnav_stream.sn26 import ModelInfo, Scorer  # noqa: E402
from socnav_stream.training.model import SN26GRU, Architecture  # noqa: E402
from socnav_stream.training.onnx_export import export  # noqa: E402

torch.set_num_threads(1)
SEED = 123456
DRIFT_LIMIT, SPEED_TARGET = 2e-3, 1.5


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="16 episodes, 128 files")
    args = parser.parse_args()
    n_sim, n_files = (16, 128) if args.quick else (64, 1024)
    for line in machine([("onnxruntime", ort.__version__), ("onnx", onnx.__version__)]):
        print(line)
    flags = Path("/proc/cpuinfo").read_text().split("flags")[1].split("\n")[0].split()
    print("cpu int8/bf16 flags:", " ".join(f for f in flags if f.startswith(("amx", "avx512_vnni", "avx512_bf16",
                                                                                "avx_vnni"))))
    work = Path(tempfile.mkdtemp(prefix="socnav-precision-"))
    arch = Architecture()
    torch.manual_seed(SEED)
    module = SN26GRU(arch).eval()
    state = {k: v.detach().numpy() for k, v in module.state_dict().items()}
    fp32 = work / "fp32.onnx"
    export(state, arch, ModelInfo(training_data="random weights (benchmark)", architecture=arch.as_dict()), fp32,
           module)
    int8 = work / "int8.onnx"
    quantize_dynamic(str(fp32), str(int8), weight_type=QuantType.QInt8)
    q = onnx.load(str(int8))
    if not q.metadata_props:  # keep the SN26 metadata so `Scorer` accepts the model
        q.metadata_props.extend(onnx.load(str(fp32)).metadata_props)
        onnx.save(q, str(int8))
    before = collections.Counter(n.op_type for n in onnx.load(str(fp32)).graph.node)
    after = collections.Counter(n.op_type for n in q.graph.node)
    print(f"fp32 graph nodes: {dict(before)}")
    print(f"int8 (quantize_dynamic, QInt8 weights) graph nodes: {dict(after)}")

    episodes = [run_episode(Scenario.from_seed(s)) for s in range(n_sim)]
    import json

    mats = []
    for j in range(n_files):
        ep, c = episodes[j % n_sim], j // n_sim
        if c:
            ep = dict(ep, sequence=[dict(f, timestamp=f["timestamp"] + 100.0 * c) for f in ep["sequence"]])
        mats.append(feature_matrix(compute_steps(parse_episode(json.dumps(ep).encode()).arrays), CONTEXT))
    steps = sum(m.shape[0] for m in mats)
    s_fp32, s_int8 = Scorer(fp32, threads=1), Scorer(int8, threads=1)
    ref = s_fp32.infer(mats)
    low = s_int8.infer(mats)
    drift = np.abs(low - ref)
    # CPU time (time.process_time), fp32 and int8 interleaved, so load on the shared machine hits both alike
    cpu: dict[str, list[float]] = {"fp32": [], "int8": []}
    rounds = 3 if args.quick else 5
    for _ in range(rounds):
        for name, s in (("fp32", s_fp32), ("int8", s_int8)):
            c0 = time.process_time()
            s.infer(mats)
            cpu[name].append(time.process_time() - c0)
    t_fp32, t_int8 = statistics.median(cpu["fp32"]), statistics.median(cpu["int8"])
    r1 = r2 = rounds
    print(f"files: {n_files} ({n_sim} simulated episodes, time-shifted copies), {steps} kept steps")
    print("| variant | CPU s per pass | ms per file | speed-up | max abs dscore | p99 abs dscore | repeats |")
    print("|---|---|---|---|---|---|---|")
    print(f"| fp32 | {t_fp32:.3f} | {1e3 * t_fp32 / n_files:.2f} | 1.00x | 0 | 0 | {r1} |")
    print(f"| int8 dynamic (quantize_dynamic) | {t_int8:.3f} | {1e3 * t_int8 / n_files:.2f} | "
          f"{t_fp32 / t_int8:.2f}x | {drift.max():.2e} | {np.percentile(drift, 99):.2e} | {r2} |")
    print("bf16: onnxruntime's CPU execution provider has no bf16 GRU kernel (and its bf16 fast-math GEMM "
          "switch is ARM64-only), so there is no bf16 variant to run behind the same Scorer API")
    ok = drift.max() <= DRIFT_LIMIT and t_fp32 / t_int8 >= SPEED_TARGET
    print(f"verdict: int8 {'meets' if ok else 'does NOT meet'} the ship rule (|dscore| <= {DRIFT_LIMIT:g} on all "
          f"and >= {SPEED_TARGET:g}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
