"""Benchmark: SN26 scoring throughput on one thread (run as `python bench/scoring.py [--quick] [--profile]`).

In one run, on ONE thread (BLAS/OpenMP variables set to 1 before numpy is imported, threadpoolctl limits,
onnxruntime intra_op_num_threads=1 through `Scorer(threads=1)`, torch.set_num_threads(1)):
  * the machine's fp32 matmul peak: numpy 2048 x 2048 float32 matmul (the reference), plus onnxruntime
    MatMul and torch.mm of the same size for context;
  * the paper-size SN26-GRU (`Architecture()`: 47 -> GRU 4 x 256 -> 266 -> 256 -> 1, sigmoid) with random
    weights: torch `SN26GRU` -> `training.onnx_export.export` (verified against torch) -> temp ONNX file;
  * 64 simulator episodes (`sim.scenario.run_episode(Scenario.from_seed(seed))`, seeds 0..63);
  * ours: `Scorer.score` per episode (batch 1) and `Scorer.score_many` (length-bucketed batches of <= 32),
    both from parsed `Trajectory` objects; `read_trajectory` (dict -> Trajectory) timed separately;
  * inference only: `Scorer.infer` on the prepared matrices with max_batch 1, 8 and 32;
  * baseline: `bench/_loop_features.py` (per-frame Python + shapely geometry) + torch `SN26GRU.forward`
    at batch 1 under `torch.no_grad()`, per episode, from the raw dict.
GRU FLOPs are counted analytically (see `FLOP_FORMULA`). Every figure is the median of repeated passes
over all episodes after one warm-up pass (time.perf_counter); the rows of the main table are timed in
interleaved rounds, so background load on a shared machine hits every pipeline alike.
"""

from __future__ import annotations

import os

# one thread everywhere, set before numpy / onnxruntime / torch are imported
os.environ["OMP_NUM_THREADS"] = "1"
os.environ["OPENBLAS_NUM_THREADS"] = "1"
os.environ["MKL_NUM_THREADS"] = "1"

import argparse
import cProfile
import io
import pstats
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
from _common import interleaved, machine, median_time, table  # noqa: E402
from _episodes import CONTEXT  # noqa: E402
from _loop_features import COLUMNS, loop_features  # noqa: E402
from onnx import TensorProto, helper  # noqa: E402

from socnav_stream.features import compute_steps, episode_arrays, feature_matrix, metrics_from_steps  # noqa: E402
from socnav_stream.sim.scenario import Scenario, run_episode  # noqa: E402
from socnav_stream.sn26 import ModelInfo, Scorer  # noqa: E402
from socnav_stream.sn26.batching import buckets  # noqa: E402
from socnav_stream.spec import read_trajectory  # noqa: E402
from socnav_stream.training.model import SN26GRU, Architecture  # noqa: E402
from socnav_stream.training.onnx_export import export  # noqa: E402

try:
    from threadpoolctl import threadpool_info, threadpool_limits
except ImportError:  # the environment variables above still hold BLAS to one thread
    threadpool_info = threadpool_limits = None  # type: ignore[assignment]

torch.set_num_threads(1)
torch.set_num_interop_threads(1)

SEED = 123456
N_EPISODES, N_EPISODES_QUICK = 64, 16
PEAK_N = 2048
RATIO_TARGET = 16.0
PEAK_TARGET = 60.0
TOLERANCE = 1e-5
DIST_WALL = [c[0] for c in COLUMNS].index("dist_wall")
FLOP_FORMULA = ("GRU FLOPs per step = sum over layers of 2 * 3H * (F_in + H)  (W_i x and W_h h, 1 multiply-add "
                "= 2 FLOPs; F_in = 47 for layer 0, H = 256 above; gate nonlinearities and the elementwise "
                "update, ~14H per layer, are not counted); MLP per episode = 2 * (266*256 + 256*1)")


def gru_flops_per_step(arch: Architecture) -> int:
    h = arch.hidden_size
    return sum(2 * 3 * h * ((arch.input_size if k == 0 else h) + h) for k in range(arch.num_layers))


def mlp_flops(arch: Architecture) -> int:
    width, total = arch.hidden_size + arch.context_features, 0
    for size in (*arch.linear_layers, 1):
        total += 2 * width * size
        width = size
    return total


# ----------------------------------------------------------------------------- matmul peak

def numpy_peak(n: int, budget: float) -> tuple[float, int]:
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((n, n), dtype=np.float32), rng.standard_normal((n, n), dtype=np.float32)
    out = np.empty((n, n), np.float32)
    t, reps = median_time(lambda: np.matmul(a, b, out=out), budget, 5, 200)
    return 2 * n**3 / t / 1e9, reps


def ort_peak(n: int, budget: float) -> tuple[float, int]:
    rng = np.random.default_rng(1)
    w = onnx.numpy_helper.from_array(rng.standard_normal((n, n), dtype=np.float32), "w")
    node = helper.make_node("MatMul", ["a", "w"], ["c"])
    graph = helper.make_graph([node], "mm", [helper.make_tensor_value_info("a", TensorProto.FLOAT, [n, n])],
                              [helper.make_tensor_value_info("c", TensorProto.FLOAT, [n, n])], [w])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    sess = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    a = rng.standard_normal((n, n), dtype=np.float32)
    t, reps = median_time(lambda: sess.run(None, {"a": a}), budget, 5, 200)
    return 2 * n**3 / t / 1e9, reps


def torch_peak(n: int, budget: float) -> tuple[float, int]:
    g = torch.Generator().manual_seed(2)
    a, b = torch.randn(n, n, generator=g), torch.randn(n, n, generator=g)
    out = torch.empty(n, n)
    t, reps = median_time(lambda: torch.mm(a, b, out=out), budget, 5, 200)
    return 2 * n**3 / t / 1e9, reps


# ----------------------------------------------------------------------------- pipelines

def baseline_one(module: SN26GRU, episode: dict) -> float:
    feats = loop_features(episode, CONTEXT)
    with torch.no_grad():
        return float(module(torch.from_numpy(feats)[None], torch.tensor([len(feats)]))[0])


def torch_gru_one(module: SN26GRU, feats: np.ndarray) -> float:
    with torch.no_grad():
        return float(module(torch.from_numpy(feats)[None], torch.tensor([len(feats)]))[0])


def ort_node_profile(model_path: Path, x: np.ndarray, workdir: Path) -> list[tuple[str, float]]:
    """Share of kernel time per graph node over 3 onnxruntime runs (its built-in profiler), largest first."""
    import json

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.enable_profiling = True
    so.profile_file_prefix = str(workdir / "ort-profile")
    sess = ort.InferenceSession(str(model_path), so, providers=["CPUExecutionProvider"])
    lens = np.full(len(x), x.shape[1], np.int64)
    for _ in range(3):
        sess.run(["score"], {"features": x, "lengths": lens})
    events = json.loads(Path(sess.end_profiling()).read_text())
    per: dict[str, float] = {}
    for ev in events:
        name = ev.get("name", "")
        if ev.get("cat") == "Node" and name.endswith("_kernel_time"):
            node = name.removesuffix("_kernel_time")
            per[node] = per.get(node, 0.0) + ev["dur"]
    total = sum(per.values())
    return sorted(((k, v / total) for k, v in per.items()), key=lambda kv: -kv[1])


def profile_text(fn, what: str, n: int = 12) -> str:
    prof = cProfile.Profile()
    prof.enable()
    fn()
    prof.disable()
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(n)
    text = out.getvalue()
    body = text[text.find("ncalls"):].rstrip().replace(str(BENCH.parent) + "/", "")
    site = str(Path(np.__file__).resolve().parent.parent) + "/"
    return f"cProfile of {what}, top {n} by own time:\n" + body.replace(site, "site-packages/")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help=f"{N_EPISODES_QUICK} episodes, short budgets (< 60 s)")
    parser.add_argument("--profile", action="store_true", help="also cProfile score_many and the baseline")
    args = parser.parse_args()
    start = time.perf_counter()
    budget = 0.6 if args.quick else 3.0
    limits = threadpool_limits(1) if threadpool_limits is not None else None

    for line in machine([("numpy", np.__version__), ("onnxruntime", ort.__version__), ("onnx", onnx.__version__),
                         ("torch", torch.__version__)]):
        print(line)
    blas = ""
    if threadpool_info is not None:
        info = [f"{d['internal_api']} {d.get('version')} ({d.get('architecture')}, {d['num_threads']} thread)"
                for d in threadpool_info() if d["user_api"] == "blas"]
        blas = ", ".join(info)
    print(f"threads: onnxruntime intra_op 1 / inter_op 1, torch {torch.get_num_threads()} / "
          f"{torch.get_num_interop_threads()}, BLAS {blas or 'env vars = 1'}")

    # -- peak
    np_gf, np_reps = numpy_peak(PEAK_N, budget)
    ort_gf, ort_reps = ort_peak(PEAK_N, budget)
    th_gf, th_reps = torch_peak(PEAK_N, budget)
    peak = np_gf
    print()
    print(f"fp32 matmul {PEAK_N}x{PEAK_N}x{PEAK_N}, one thread (median): numpy {np_gf:.1f} GFLOP/s (reference "
          f"peak, {np_reps} reps); onnxruntime MatMul {ort_gf:.1f} ({ort_reps}); torch.mm {th_gf:.1f} ({th_reps})")

    # -- model
    arch = Architecture()
    torch.manual_seed(SEED)
    module = SN26GRU(arch).eval()
    state = {k: v.detach().numpy() for k, v in module.state_dict().items()}
    tmp = tempfile.TemporaryDirectory(prefix="socnav-bench-")
    model_path = Path(tmp.name) / "sn26-random.onnx"
    t0 = time.perf_counter()
    model_id, verify = export(state, arch, ModelInfo(training_data="random weights (benchmark)",
                                                     architecture=arch.as_dict()), model_path, module)
    t_export = time.perf_counter() - t0
    f_step, f_mlp = gru_flops_per_step(arch), mlp_flops(arch)
    print(f"model: {model_id}, paper size {arch.input_size} -> GRU {arch.num_layers}x{arch.hidden_size} -> "
          f"{arch.hidden_size + arch.context_features} -> {arch.linear_layers[0]} -> 1, random weights "
          f"(torch seed {SEED}); export + verify {t_export:.1f} s, max |onnx - torch| {max(verify.values()):.1e}")
    print(f"FLOPs: {FLOP_FORMULA}")
    print(f"     = {f_step:,} FLOP per step + {f_mlp:,} per episode")

    # -- episodes
    n_ep = N_EPISODES_QUICK if args.quick else N_EPISODES
    t0 = time.perf_counter()
    episodes = [run_episode(Scenario.from_seed(s)) for s in range(n_ep)]
    t_sim = time.perf_counter() - t0
    trajs = [read_trajectory(e) for e in episodes]
    scorer = Scorer(model_path, threads=1)
    prepared = [scorer.prepare(t, CONTEXT) for t in trajs]
    assert all(p.matrix is not None for p in prepared), [p.score.error for p in prepared if p.matrix is None]
    mats = [p.matrix for p in prepared]
    steps = [m.shape[0] for m in mats]
    frames = [len(e["sequence"]) for e in episodes]
    people = [max(len(f["people"]) for f in e["sequence"]) for e in episodes]
    flops = sum(steps) * f_step + len(steps) * f_mlp
    print(f"episodes: {n_ep} simulator episodes (seeds 0..{n_ep - 1}, {t_sim:.1f} s to simulate); raw frames "
          f"min/median/max {min(frames)}/{int(statistics.median(frames))}/{max(frames)}, kept steps "
          f"{min(steps)}/{int(statistics.median(steps))}/{max(steps)} (total {sum(steps)}), people per frame "
          f"up to {max(people)}; context = bench/_episodes.CONTEXT; {flops / 1e9:.2f} GFLOP per pass")

    # -- correctness: loop features == vectorised, onnxruntime == torch
    worst, wall_steps = 0.0, 0
    for e, m in zip(episodes, mats, strict=True):
        ref = loop_features(e, CONTEXT)
        assert ref.shape == m.shape
        diff = np.abs(ref.astype(np.float64) - m.astype(np.float64))
        wall = diff[:, DIST_WALL]
        # dist_wall is rounded to 0.01 m before /10: a rounding tie may land one quantum (1e-3) apart
        assert np.all((wall <= TOLERANCE) | (np.abs(wall - 1e-3) <= TOLERANCE)), float(wall.max())
        wall_steps += int((wall > TOLERANCE).sum())
        diff[:, DIST_WALL] = 0.0
        worst = max(worst, float(diff.max()))
    assert worst <= TOLERANCE, worst
    ours = np.array([s.value for s in scorer.score_many([(t, CONTEXT) for t in trajs])])
    theirs = np.array([torch_gru_one(module, m) for m in mats])
    score_diff = float(np.abs(ours - theirs).max())
    assert score_diff <= TOLERANCE, score_diff
    print(f"checks: loop == vectorised features to {worst:.1e} (dist_wall: {wall_steps} of {sum(steps)} steps one "
          f"0.01 m rounding quantum apart, shapely vs analytic at a .xx5 tie); onnxruntime == torch scores "
          f"to {score_diff:.1e}")

    # -- timings (median seconds per pass over all episodes)
    items = [(t, CONTEXT) for t in trajs]
    s32 = Scorer(model_path, threads=1, max_batch=32)
    main_fns = {
        "b1": lambda: [scorer.score(t, CONTEXT) for t in trajs],
        "many": lambda: scorer.score_many(items),
        "prep": lambda: [scorer.prepare(t, CONTEXT) for t in trajs],
        "infer32": lambda: s32.infer(mats),
        "parse": lambda: [read_trajectory(e) for e in episodes],
        "base": lambda: [baseline_one(module, e) for e in episodes],
        "loop": lambda: [loop_features(e, CONTEXT) for e in episodes],
        "torch": lambda: [torch_gru_one(module, m) for m in mats],
    }
    timed = interleaved(main_fns, 10.0 if args.quick else 60.0, 3 if args.quick else 5, 50)
    (t_b1, r_b1), (t_many, r_many), (t_prep, r_prep) = timed["b1"], timed["many"], timed["prep"]
    (t_parse, r_parse), (t_base, r_base) = timed["parse"], timed["base"]
    (t_loop, r_loop), (t_torch, r_torch) = timed["loop"], timed["torch"]
    infer: dict[int, tuple[float, int, int, int]] = {}
    for b in (1, 8, 32):
        s_b = Scorer(model_path, threads=1, max_batch=b)
        padded = sum(len(g) * max(steps[i] for i in g) for g in buckets(steps, b))
        t_inf, r_inf = median_time(lambda s_b=s_b: s_b.infer(mats), budget, 3, 50)
        infer[b] = (t_inf, r_inf, padded, len(buckets(steps, b)))
    t_infer32_interleaved = timed["infer32"][0]
    # Scorer.prepare split into its stages
    arrays = [episode_arrays(t) for t in trajs]
    stp = [compute_steps(a, "reference") for a in arrays]
    t_arr, _ = median_time(lambda: [episode_arrays(t) for t in trajs], budget / 2, 3, 50)
    t_steps, _ = median_time(lambda: [compute_steps(a, "reference") for a in arrays], budget / 2, 3, 50)
    t_metrics, _ = median_time(lambda: [metrics_from_steps(x) for x in stp], budget / 2, 3, 50)
    t_matrix, _ = median_time(lambda: [feature_matrix(x, CONTEXT) for x in stp], budget / 2, 3, 50)

    def eps(t: float) -> str:
        return f"{n_ep / t:.1f}"

    print()
    print(f"throughput over {n_ep} episodes, {sum(steps)} kept steps (median s per pass; all rows timed in "
          f"interleaved rounds after 1 warm-up round):")
    print()
    rows = [
        ("ours, batch 1: Scorer.score per episode (Trajectory in)", t_b1, r_b1),
        ("ours, batched: Scorer.score_many, buckets <= 32 (Trajectory in)", t_many, r_many),
        ("  of which features: Scorer.prepare per episode", t_prep, r_prep),
        ("  of which inference: Scorer.infer, max_batch 32", t_infer32_interleaved, timed["infer32"][1]),
        ("read_trajectory (dict -> Trajectory), not in the rows above", t_parse, r_parse),
        ("ours, batch 1 incl. read_trajectory (dict in)", t_b1 + t_parse, 0),
        ("ours, batched incl. read_trajectory (dict in)", t_many + t_parse, 0),
        ("baseline: loop features + torch GRU, batch 1 (dict in)", t_base, r_base),
        ("  of which loop features (bench/_loop_features.py)", t_loop, r_loop),
        ("  of which torch SN26GRU forward, batch 1, no_grad", t_torch, r_torch),
    ]
    print(table(("pipeline", "s per pass", "episodes/s", "ms per episode", "ours/baseline", "repeats"),
                [(name, f"{t:.3f}", eps(t), f"{1e3 * t / n_ep:.2f}",
                  f"{t_base / t:.1f}x" if name.startswith("ours") else "", reps or "sum")
                 for name, t, reps in rows]))
    print()
    print(f"Scorer.prepare by stage (ms per pass): episode_arrays {1e3 * t_arr:.1f}, compute_steps "
          f"{1e3 * t_steps:.1f}, metrics_from_steps {1e3 * t_metrics:.1f}, feature_matrix {1e3 * t_matrix:.1f} "
          f"(sum {1e3 * (t_arr + t_steps + t_metrics + t_matrix):.1f} of {1e3 * t_prep:.1f})")
    sizes = sorted((len(g) for g in buckets(steps, 32)), reverse=True)
    print(f"score_many buckets (max_batch 32, longest <= 1.25 x shortest): {len(sizes)} batches of sizes "
          f"{sizes}")
    print()
    print("inference only, Scorer.infer on the prepared matrices (length-bucketed as in score_many):")
    print()
    irows = []
    for b, (t_inf, r_inf, padded, groups) in infer.items():
        useful = flops / t_inf / 1e9
        irows.append((b, groups, f"{padded / sum(steps):.3f}", f"{1e3 * t_inf:.1f}", eps(t_inf),
                      f"{sum(steps) / t_inf / 1e3:.1f}", f"{useful:.1f}", f"{100 * useful / peak:.1f} %",
                      f"{(padded * f_step + n_ep * f_mlp) / t_inf / 1e9:.1f}", r_inf))
    print(table(("max_batch", "batches", "padded/real steps", "ms per pass", "episodes/s", "k steps/s",
                 "GFLOP/s (real steps)", "% of numpy peak", "GFLOP/s incl. padding", "repeats"), irows))
    # the same kernel on equal-length batches: what batching itself buys
    rng = np.random.default_rng(3)
    eq_t, eq_n = 150, 32
    eq = [rng.uniform(-1, 1, (eq_t, arch.input_size)).astype(np.float32) for _ in range(eq_n)]
    eq_flops = eq_n * (eq_t * f_step + f_mlp)
    erows = []
    for b in (1, 8, 32):
        s_b = Scorer(model_path, threads=1, max_batch=b)
        t_eq, r_eq = median_time(lambda s_b=s_b: s_b.infer(eq), budget / 2, 3, 50)
        gf = eq_flops / t_eq / 1e9
        erows.append((b, eq_n // b, f"{1e3 * t_eq:.1f}", f"{eq_n / t_eq:.1f}", f"{gf:.1f}",
                      f"{100 * gf / peak:.1f} %", r_eq))
    print()
    print(f"inference only, {eq_n} equal-length episodes of {eq_t} steps (no padding), by batch size:")
    print()
    print(table(("batch", "runs", "ms per pass", "episodes/s", "GFLOP/s", "% of numpy peak", "repeats"), erows))
    shares = ort_node_profile(model_path, np.stack(eq), Path(tmp.name))
    print()
    print(f"onnxruntime profiler, batch {eq_n} x {eq_t} steps, share of kernel time: "
          + ", ".join(f"{name} {100 * v:.1f} %" for name, v in shares if v >= 0.001))
    print()
    ratio_b1, ratio_many = t_base / t_b1, t_base / t_many
    gf_batched = flops / infer[32][0] / 1e9
    gf_end = flops / t_many / 1e9
    print(f"peak (numpy fp32 {PEAK_N}^3, 1 thread): {peak:.1f} GFLOP/s")
    print(f"batched GRU (inference only, max_batch 32): {gf_batched:.1f} GFLOP/s = {100 * gf_batched / peak:.1f} % "
          f"of peak; end to end (score_many, features included): {gf_end:.1f} GFLOP/s = "
          f"{100 * gf_end / peak:.1f} %")
    share_feat = t_prep / t_many
    print(f"score_many time: features (prepare) {100 * share_feat:.0f} %, inference "
          f"{100 * t_infer32_interleaved / t_many:.0f} %; baseline time: loop features {100 * t_loop / t_base:.0f} %, "
          f"torch GRU {100 * t_torch / t_base:.0f} %")
    verdict = "meets" if ratio_many >= RATIO_TARGET else "does NOT meet"
    print(f"ours/baseline: batch 1 {ratio_b1:.1f}x, batched {ratio_many:.1f}x (dict in, incl. read_trajectory: "
          f"{t_base / (t_b1 + t_parse):.1f}x / {t_base / (t_many + t_parse):.1f}x): {verdict} the >= "
          f"{RATIO_TARGET:g}x target")
    verdict = "meets" if 100 * gf_batched / peak >= PEAK_TARGET else "does NOT meet"
    print(f"batched GRU {100 * gf_batched / peak:.1f} % of peak: {verdict} the >= {PEAK_TARGET:g} % target")

    if args.profile:
        print()
        print(profile_text(lambda: [scorer.score_many(items) for _ in range(3)], "3 x Scorer.score_many"))
        print()
        print(profile_text(lambda: [baseline_one(module, e) for e in episodes[:16]],
                           "the baseline on the first 16 episodes"))
    if limits is not None:
        limits.restore_original_limits()
    tmp.cleanup()
    print(f"total wall time {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
