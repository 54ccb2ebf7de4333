"""Benchmark: SN26 feature extraction vs SN26-GRU inference (run as `python bench/features.py`).

For three deterministic synthetic episodes (~150, 600 and 3000 raw frames at 10 Hz) it times
  * the vectorised reference-mode features, `socnav_stream.features.compute_features` (from a parsed
    `Trajectory`; parsing with `read_trajectory` is reported separately),
  * the obvious per-frame Python loop (`bench/_loop_features.py`, math + shapely) on the same dict,
    after asserting that both give the same normalised (T, 47) matrix to 1e-5,
  * an SN26-GRU (4 x GRU-256, linear_before_reset=1, context concat, MLP 266-256-1, sigmoid) with random
    weights, built with `onnx.helper` (no torch) and run by onnxruntime on one thread, batch 1.
Every figure is the median of repeated runs after one warm-up run (time.perf_counter).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse
import cProfile
import dataclasses
import datetime
import io
import platform
import pstats
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import shapely
from onnx import TensorProto, helper, numpy_helper

BENCH = Path(__file__).resolve().parent
for p in (BENCH, BENCH.parent):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from _episodes import CONTEXT, episodes  # noqa: E402
from _loop_features import loop_features  # noqa: E402

from socnav_stream.features import compute_features, compute_steps, episode_arrays, feature_matrix  # noqa: E402
from socnav_stream.spec import read_trajectory  # noqa: E402

N_IN, HIDDEN, LAYERS, N_CONTEXT, MLP = 47, 256, 4, 10, 256
TOLERANCE = 1e-5
TARGET_PERCENT = 10.0
SEED = 123456


# ----------------------------------------------------------------------------- SN26-GRU as ONNX

def random_weights(seed: int = SEED) -> dict[str, np.ndarray]:
    """torch-layout random weights (gate order r|z|n), uniform(±1/sqrt(H)) like torch's default init."""
    rng = np.random.default_rng(seed)
    k = 1.0 / np.sqrt(HIDDEN)
    w: dict[str, np.ndarray] = {}
    for layer in range(LAYERS):
        f_in = N_IN if layer == 0 else HIDDEN
        w[f"weight_ih_l{layer}"] = rng.uniform(-k, k, (3 * HIDDEN, f_in))
        w[f"weight_hh_l{layer}"] = rng.uniform(-k, k, (3 * HIDDEN, HIDDEN))
        w[f"bias_ih_l{layer}"] = rng.uniform(-k, k, 3 * HIDDEN)
        w[f"bias_hh_l{layer}"] = rng.uniform(-k, k, 3 * HIDDEN)
    k1, k2 = 1.0 / np.sqrt(HIDDEN + N_CONTEXT), 1.0 / np.sqrt(MLP)
    w["fc0.weight"] = rng.uniform(-k1, k1, (MLP, HIDDEN + N_CONTEXT))
    w["fc0.bias"] = rng.uniform(-k1, k1, MLP)
    w["fc2.weight"] = rng.uniform(-k2, k2, (1, MLP))
    w["fc2.bias"] = rng.uniform(-k2, k2, 1)
    return {name: a.astype(np.float32) for name, a in w.items()}


def _zrn(a: np.ndarray) -> np.ndarray:
    """torch gate order [r | z | n] -> ONNX order [z | r | h] along axis 0."""
    r, z, n = np.split(a, 3, axis=0)
    return np.concatenate([z, r, n], axis=0)


def build_gru_onnx(w: dict[str, np.ndarray]) -> onnx.ModelProto:
    """x (N, T, 47) float32 -> score (N, 1); batch-first via Transpose, the top layer's last step."""
    init = []
    nodes = []

    def const(name: str, value: np.ndarray) -> str:
        init.append(numpy_helper.from_array(value, name))
        return name

    sq_axis = const("axis1", np.array([1], dtype=np.int64))
    nodes.append(helper.make_node("Transpose", ["x"], ["x_tnf"], perm=[1, 0, 2]))
    seq = "x_tnf"
    for layer in range(LAYERS):
        W = const(f"W{layer}", _zrn(w[f"weight_ih_l{layer}"])[None])
        R = const(f"R{layer}", _zrn(w[f"weight_hh_l{layer}"])[None])
        B = const(f"B{layer}", np.concatenate([_zrn(w[f"bias_ih_l{layer}"]), _zrn(w[f"bias_hh_l{layer}"])])[None])
        nodes.append(helper.make_node("GRU", [seq, W, R, B], [f"y{layer}"], hidden_size=HIDDEN,
                                      linear_before_reset=1, name=f"gru{layer}"))
        nodes.append(helper.make_node("Squeeze", [f"y{layer}", sq_axis], [f"h{layer}"]))  # (T, N, H)
        seq = f"h{layer}"
    last = const("last", np.array(-1, dtype=np.int64))
    nodes.append(helper.make_node("Gather", [seq, last], ["out_last"], axis=0))  # (N, H)
    nodes.append(helper.make_node(
        "Slice", ["x", const("c_start", np.array([0, N_IN - N_CONTEXT], dtype=np.int64)),
                  const("c_end", np.array([1, N_IN], dtype=np.int64)),
                  const("c_axes", np.array([1, 2], dtype=np.int64))], ["ctx3"]))  # step 0's context
    nodes.append(helper.make_node("Reshape", ["ctx3", const("c_shape", np.array([-1, N_CONTEXT], dtype=np.int64))],
                                  ["ctx"]))
    nodes.append(helper.make_node("Concat", ["out_last", "ctx"], ["joined"], axis=1))  # (N, 266)
    nodes.append(helper.make_node("Gemm", ["joined", const("fc0_w", w["fc0.weight"]), const("fc0_b", w["fc0.bias"])],
                                  ["fc0"], transB=1))
    nodes.append(helper.make_node("LeakyRelu", ["fc0"], ["act"], alpha=0.01))
    nodes.append(helper.make_node("Gemm", ["act", const("fc2_w", w["fc2.weight"]), const("fc2_b", w["fc2.bias"])],
                                  ["logit"], transB=1))
    nodes.append(helper.make_node("Sigmoid", ["logit"], ["score"]))
    graph = helper.make_graph(
        nodes, "sn26_gru",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", "T", N_IN])],
        [helper.make_tensor_value_info("score", TensorProto.FLOAT, ["N", 1])],
        init,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)],
                              producer_name="socnav_stream bench/features.py")
    model.ir_version = 9
    onnx.checker.check_model(model)
    return model


def numpy_sn26(w: dict[str, np.ndarray], x: np.ndarray) -> float:
    """SN26_SPEC §C.1–C.2 in float64 numpy, to check the ONNX graph (gate order, reset-after)."""
    sig = lambda v: 1.0 / (1.0 + np.exp(-v))  # noqa: E731
    seq = x.astype(np.float64)
    for layer in range(LAYERS):
        wi, wh = w[f"weight_ih_l{layer}"].astype(np.float64), w[f"weight_hh_l{layer}"].astype(np.float64)
        bi, bh = w[f"bias_ih_l{layer}"].astype(np.float64), w[f"bias_hh_l{layer}"].astype(np.float64)
        gi = seq @ wi.T + bi
        h = np.zeros(HIDDEN)
        out = np.empty((len(seq), HIDDEN))
        for t in range(len(seq)):
            gh = wh @ h + bh
            r = sig(gi[t, :HIDDEN] + gh[:HIDDEN])
            z = sig(gi[t, HIDDEN:2 * HIDDEN] + gh[HIDDEN:2 * HIDDEN])
            n = np.tanh(gi[t, 2 * HIDDEN:] + r * gh[2 * HIDDEN:])
            h = (1.0 - z) * n + z * h
            out[t] = h
        seq = out
    joined = np.concatenate([seq[-1], x[0, -N_CONTEXT:].astype(np.float64)])
    hid = w["fc0.weight"].astype(np.float64) @ joined + w["fc0.bias"]
    hid = np.where(hid > 0, hid, 0.01 * hid)
    return float(sig(w["fc2.weight"].astype(np.float64) @ hid + w["fc2.bias"])[0])


def gru_session(model: onnx.ModelProto) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])


# ----------------------------------------------------------------------------- timing

def median_time(fn: Callable[[], object], budget_s: float, min_reps: int, max_reps: int) -> tuple[float, int]:
    """Median seconds of `fn` over repeats sized to ~budget_s, after one untimed warm-up run."""
    t0 = time.perf_counter()
    fn()
    warm = time.perf_counter() - t0
    reps = int(min(max(budget_s / max(warm, 1e-9), min_reps), max_reps))
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), reps


def machine() -> list[str]:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return [
        f"date: {datetime.datetime.now().astimezone().isoformat(timespec='seconds')}",
        f"machine: nproc={os.cpu_count()}, CPU: {cpu}, {platform.system()} {platform.machine()}",
        f"python {platform.python_version()}, numpy {np.__version__}, onnxruntime {ort.__version__}, "
        f"onnx {onnx.__version__}, shapely {shapely.__version__}",
    ]


def profile() -> None:
    """Where compute_features spends its time: episode_arrays vs compute_steps (objects, walls, the rest)."""
    print("compute_features split (median ms); compute_steps re-run without objects, then without walls too")
    print()
    header = ("| episode | kept steps | P/O/W | episode_arrays | compute_steps | of which objects | walls "
              "| rest | feature_matrix |")
    print(header)
    print("|" + "|".join("---" for _ in range(header.count("|") - 1)) + "|")
    long_arrays = None
    for name, ep in episodes():
        ea = episode_arrays(read_trajectory(ep))
        no_obj = dataclasses.replace(ea, objects=ea.objects[:, :0], objects_mask=ea.objects_mask[:, :0])
        bare = dataclasses.replace(no_obj, walls=ea.walls[:0])
        steps = compute_steps(ea)
        traj = read_trajectory(ep)
        t_arr, _ = median_time(lambda traj=traj: episode_arrays(traj), 2.0, 10, 300)
        t_full, _ = median_time(lambda ea=ea: compute_steps(ea), 2.0, 10, 300)
        t_no_obj, _ = median_time(lambda e=no_obj: compute_steps(e), 2.0, 10, 300)
        t_bare, _ = median_time(lambda e=bare: compute_steps(e), 2.0, 10, 300)
        t_mat, _ = median_time(lambda s=steps: feature_matrix(s, CONTEXT), 1.0, 10, 300)
        dims = f"{ea.people.shape[1]}/{ea.objects.shape[1]}/{len(ea.walls)}"
        print(f"| {name} | {steps.n} | {dims} | {t_arr * 1e3:.2f} | {t_full * 1e3:.2f} "
              f"| {(t_full - t_no_obj) * 1e3:.2f} | {(t_no_obj - t_bare) * 1e3:.2f} | {t_bare * 1e3:.2f} "
              f"| {t_mat * 1e3:.2f} |")
        long_arrays = ea
    print()
    print("cProfile of compute_steps on the long episode (5 runs), top functions by own time:")
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(5):
        compute_steps(long_arrays)
    prof.disable()
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(8)
    text = out.getvalue()
    print(text[text.find("ncalls"):].rstrip().replace(str(BENCH.parent) + "/", ""))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", action="store_true",
                        help="also break compute_features down (episode_arrays / compute_steps parts)")
    args = parser.parse_args()
    start = time.perf_counter()
    for line in machine():
        print(line)
    weights = random_weights()
    sess = gru_session(build_gru_onnx(weights))

    rows = []
    for name, ep in episodes():
        traj = read_trajectory(ep)
        vec = compute_features(traj, CONTEXT, "reference")
        loop = loop_features(ep, CONTEXT)
        assert vec.shape == loop.shape, (name, vec.shape, loop.shape)
        diff = float(np.abs(loop.astype(np.float64) - vec.astype(np.float64)).max())
        assert diff <= TOLERANCE, f"{name}: loop and vectorised features differ by {diff:.3g}"
        x = vec[None]
        score = float(sess.run(None, {"x": x})[0][0, 0])
        if name == "short":
            ref = numpy_sn26(weights, vec)
            assert abs(ref - score) <= 1e-5, f"ONNX GRU {score} != numpy GRU {ref}"

        t_parse, _ = median_time(lambda ep=ep: read_trajectory(ep), 2.0, 5, 200)
        t_vec, n_vec = median_time(lambda traj=traj: compute_features(traj, CONTEXT, "reference"), 3.0, 10, 500)
        ea = episode_arrays(traj)
        t_arr, _ = median_time(lambda traj=traj: episode_arrays(traj), 2.0, 10, 500)
        t_feat, _ = median_time(lambda ea=ea: feature_matrix(compute_steps(ea, "reference"), CONTEXT), 3.0, 10, 500)
        t_loop, n_loop = median_time(lambda ep=ep: loop_features(ep, CONTEXT), 4.0, 3, 100)
        t_gru, n_gru = median_time(lambda x=x: sess.run(None, {"x": x}), 3.0, 10, 500)
        rows.append((name, len(ep["sequence"]), vec.shape[0], t_vec, t_loop, t_gru, t_parse, diff, score,
                     (n_vec, n_loop, n_gru), t_arr, t_feat))

    print()
    print("reference-mode features (vectorised numpy) vs per-frame loop vs SN26-GRU (onnxruntime, 1 thread, batch 1)")
    print(f"median ms after 1 warm-up; loop == vectorised asserted to <= {TOLERANCE:g} before timing")
    print()
    header = ("| episode | raw frames | kept steps | features vectorised (ms) | = arrays (ms) | + features from "
              "arrays (ms) | features loop (ms) | loop/vec | GRU (ms) | features/GRU | from arrays/GRU "
              "| read_trajectory (ms) | max abs diff | repeats vec/loop/GRU |")
    print(header)
    print("|" + "|".join("---" for _ in range(header.count("|") - 1)) + "|")
    for name, n_raw, n_kept, t_vec, t_loop, t_gru, t_parse, diff, _score, reps, t_arr, t_feat in rows:
        print(f"| {name} | {n_raw} | {n_kept} | {t_vec * 1e3:.2f} | {t_arr * 1e3:.2f} | {t_feat * 1e3:.2f} "
              f"| {t_loop * 1e3:.1f} | {t_loop / t_vec:.1f}x "
              f"| {t_gru * 1e3:.2f} | {100 * t_vec / t_gru:.1f} % | {100 * t_feat / t_gru:.1f} % "
              f"| {t_parse * 1e3:.2f} | {diff:.1e} | {'/'.join(map(str, reps))} |")
    print()
    for label, col in (("features (from a parsed Trajectory)", 3), ("features from EpisodeArrays", 11)):
        worst = max(100 * r[col] / r[5] for r in rows)
        verdict = "meets" if worst <= TARGET_PERCENT else "does NOT meet"
        print(f"{label} / GRU worst case {worst:.1f} %: {verdict} the <= {TARGET_PERCENT:g} % target")
    if args.profile:
        print()
        profile()
    print(f"total wall time {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
