"""Benchmark: SN26 scoring, files in -> scores out, on one thread (`python bench/scoring.py [--quick] [--profile]`).

In one run, on ONE thread (BLAS/OpenMP variables set to 1 before numpy is imported, threadpoolctl limits,
onnxruntime intra_op_num_threads=1 through `Scorer(threads=1)`, torch.set_num_threads(1)), side by side:
  * the machine's fp32 matmul peak: numpy 2048 x 2048 float32 matmul (the reference), plus onnxruntime
    MatMul and torch.mm of the same size for context;
  * the paper-size SN26-GRU (`Architecture()`: 47 -> GRU 4 x 256 -> 266 -> 256 -> 1, sigmoid) with random
    weights: torch `SN26GRU` -> `training.onnx_export.export` (verified against torch) -> temp ONNX file;
  * trajectory files: N_SIM simulator episodes (`sim.scenario.run_episode(Scenario.from_seed(seed))`,
    seeds 0..N_SIM-1), written as N_FILES JSON files (copy c of an episode has every timestamp shifted by
    c * 100 s, which changes the float-fragile sub-sampling a little; simulating 1,000 episodes would take
    minutes);
  * library, files in -> scores out, on the first N_LIB files: ours = `features.fast.load_episode` (bytes ->
    arrays) + `Scorer.score_many` (length-bucketed batches of <= 32), also at batch 1 (`Scorer.score` per
    file) and with the pydantic reader (`read_trajectory`) for comparison; the per-frame baseline =
    `json.load` + `bench/_loop_features.py` (per-frame Python + shapely) + torch `SN26GRU.forward` at batch
    1 under `torch.no_grad()`, per file. Rows timed in interleaved rounds (median);
  * where our time goes, per pass over the same files: parse (`load_episode`), features (`compute_steps` +
    `metrics_from_steps` + `feature_matrix`) and inference (`Scorer.infer`, max_batch 32), with parse and
    features each as a share of inference;
  * inference only: `Scorer.infer` on all N_FILES prepared matrices at max_batch 1, 8, 32, as GFLOP/s and %
    of the numpy peak (GRU FLOPs counted analytically, see `FLOP_FORMULA`); and equal-length batches;
  * whole process over all N_FILES files (>= 1,000): `socnav score FILE... --json --model M --context-values
    ... --threads 1` (wall time from spawn to exit: interpreter start-up, imports, model load, reading,
    scoring, JSON output) vs `bench/_baseline_score.py FILE...` (the baseline as a process), both with
    one-thread environment variables; every score of the two processes is compared (<= 1e-5). The two
    alternate: our process over all files, then the baseline process over one chunk of them, 3 times (2 in
    `--quick`), and the baseline's figure is its chunks' sum minus the start-up of all chunks but one (each
    chunk reports its own start-up CPU), so a slow stretch of the shared machine hits both sides.
Every figure is a median of repeated passes after one warm-up pass (at least 3 interleaved rounds in the
library comparison), except the whole-process rows (ours: median of the runs, baseline: the chunks' sum).
Times are CPU seconds of the single-threaded work (`time.process_time`; for the processes, the child's
user + system time from `getrusage`), with the wall time beside them: on a shared machine the wall clock
also counts the time other processes held the core.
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
import json
import pstats
import resource
import statistics
import subprocess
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
from _common import machine, table  # noqa: E402
from _episodes import CONTEXT  # noqa: E402
from _loop_features import COLUMNS, loop_features  # noqa: E402
from onnx import TensorProto, helper  # noqa: E402

from socnav_stream.features import compute_steps, feature_matrix, metrics_from_steps  # noqa: E402
from socnav_stream.features.fast import load_episode  # noqa: E402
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
N_SIM, N_SIM_QUICK = 64, 16  # distinct simulated episodes
N_FILES, N_FILES_QUICK = 1024, 128  # trajectory files (copies of the episodes, time-shifted)
N_LIB, N_LIB_QUICK = 256, 64  # files of the interleaved library comparison
PEAK_N = 2048
RATIO_TARGET = 12.0
PEAK_TARGET = 60.0
PARSE_TARGET = 15.0  # parse time as % of inference time
TOLERANCE = 1e-5
DIST_WALL = [c[0] for c in COLUMNS].index("dist_wall")
FLOP_FORMULA = ("GRU FLOPs per step = sum over layers of 2 * 3H * (F_in + H)  (W_i x and W_h h, 1 multiply-add "
                "= 2 FLOPs; F_in = 47 for layer 0, H = 256 above; gate nonlinearities and the elementwise "
                "update, ~14H per layer, are not counted); MLP per episode = 2 * (266*256 + 256*1)")


def median_time(fn, budget_s: float, min_reps: int, max_reps: int) -> tuple[float, int]:
    """Median CPU seconds of `fn` over repeats sized to ~budget_s CPU seconds, after one warm-up run."""
    cpu, _, reps = timed_median(fn, budget_s, min_reps, max_reps)
    return cpu, reps


def timed_median(fn, budget_s: float, min_reps: int, max_reps: int) -> tuple[float, float, int]:
    """(median CPU s, median wall s, repeats) of `fn`, after one warm-up run."""
    c0 = time.process_time()
    fn()
    warm = time.process_time() - c0
    reps = int(min(max(budget_s / max(warm, 1e-9), min_reps), max_reps))
    cpu, wall = [], []
    for _ in range(reps):
        c0, w0 = time.process_time(), time.perf_counter()
        fn()
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
    return statistics.median(cpu), statistics.median(wall), reps


def interleaved(fns: dict, budget_s: float, min_rounds: int, max_rounds: int) -> dict[str, tuple[float, float, int]]:
    """(median CPU s, median wall s, rounds) of each function, timed in interleaved rounds (A, B, C, A, ...)
    after one warm-up round, rounds sized to ~budget_s CPU seconds."""
    c0 = time.process_time()
    for fn in fns.values():
        fn()
    warm = time.process_time() - c0
    rounds = int(min(max(budget_s / max(warm, 1e-9), min_rounds), max_rounds))
    cpu: dict[str, list[float]] = {name: [] for name in fns}
    wall: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            c0, w0 = time.process_time(), time.perf_counter()
            fn()
            cpu[name].append(time.process_time() - c0)
            wall[name].append(time.perf_counter() - w0)
    return {name: (statistics.median(cpu[name]), statistics.median(wall[name]), rounds) for name in fns}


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


def baseline_file(module: SN26GRU, path: Path) -> float:
    """The per-frame baseline, file in -> score out."""
    with open(path, encoding="utf-8") as fh:
        return baseline_one(module, json.load(fh))


def write_files(episodes: list[dict], n_files: int, directory: Path) -> list[Path]:
    """n_files JSON files cycling through the episodes; copy c has all timestamps shifted by c * 100 s."""
    paths = []
    for j in range(n_files):
        ep, c = episodes[j % len(episodes)], j // len(episodes)
        if c:
            ep = dict(ep, sequence=[dict(f, timestamp=f["timestamp"] + 100.0 * c) for f in ep["sequence"]])
        path = directory / f"ep{j:05d}.json"
        path.write_bytes(json.dumps(ep).encode())
        paths.append(path)
    return paths


def run_process(cmd: list[str]) -> tuple[float, float, list[dict], str]:
    """(CPU s, wall s) from spawn to exit of a one-thread process, its JSON output lines and its stderr."""
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, env=env, check=False)
    elapsed = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    if proc.returncode != 0:
        raise RuntimeError(f"{cmd[:4]}... exited {proc.returncode}: {proc.stderr.decode()[-2000:]}")
    return cpu, elapsed, [json.loads(line) for line in proc.stdout.decode().splitlines()], proc.stderr.decode()


def startup_cpu(stderr: str) -> float:
    """The `startup-cpu-s S` that bench/_baseline_score.py prints before its first file."""
    return next(float(line.split()[1]) for line in stderr.splitlines() if line.startswith("startup-cpu-s "))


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
    parser.add_argument("--quick", action="store_true",
                        help=f"{N_SIM_QUICK} episodes, {N_FILES_QUICK} files, short budgets (~2 min)")
    parser.add_argument("--profile", action="store_true", help="also cProfile our pipeline and the baseline")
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
    work = Path(tmp.name)
    model_path = work / "sn26-random.onnx"
    t0 = time.perf_counter()
    model_id, verify = export(state, arch, ModelInfo(training_data="random weights (benchmark)",
                                                     architecture=arch.as_dict()), model_path, module)
    t_export = time.perf_counter() - t0
    state_path = work / "sn26-random.pt"
    torch.save({"arch": arch.as_dict(), "state": module.state_dict()}, state_path)
    f_step, f_mlp = gru_flops_per_step(arch), mlp_flops(arch)
    print(f"model: {model_id}, paper size {arch.input_size} -> GRU {arch.num_layers}x{arch.hidden_size} -> "
          f"{arch.hidden_size + arch.context_features} -> {arch.linear_layers[0]} -> 1, random weights "
          f"(torch seed {SEED}); export + verify {t_export:.1f} s, max |onnx - torch| {max(verify.values()):.1e}")
    print(f"FLOPs: {FLOP_FORMULA}")
    print(f"     = {f_step:,} FLOP per step + {f_mlp:,} per episode")

    # -- episodes and files
    n_sim = N_SIM_QUICK if args.quick else N_SIM
    n_files = N_FILES_QUICK if args.quick else N_FILES
    n_lib = N_LIB_QUICK if args.quick else N_LIB
    t0 = time.perf_counter()
    episodes = [run_episode(Scenario.from_seed(s)) for s in range(n_sim)]
    t_sim = time.perf_counter() - t0
    files_dir = work / "files"
    files_dir.mkdir()
    files = write_files(episodes, n_files, files_dir)
    lib_files = files[:n_lib]
    scorer = Scorer(model_path, threads=1)
    parsed = [load_episode(p) for p in files]
    assert all(e.fast for e in parsed), "a benchmark file fell back to the pydantic reader"
    steps_all = [compute_steps(e.arrays) for e in parsed]
    mats = [feature_matrix(st, CONTEXT) for st in steps_all]
    steps = [m.shape[0] for m in mats]
    lib_steps = sum(steps[:n_lib])
    frames = [len(e["sequence"]) for e in episodes]
    people = [max(len(f["people"]) for f in e["sequence"]) for e in episodes]
    size = sum(p.stat().st_size for p in files)
    flops = sum(steps) * f_step + len(steps) * f_mlp
    print(f"episodes: {n_sim} simulator episodes (seeds 0..{n_sim - 1}, {t_sim:.1f} s to simulate); raw frames "
          f"min/median/max {min(frames)}/{int(statistics.median(frames))}/{max(frames)}, people per frame up to "
          f"{max(people)}; context = bench/_episodes.CONTEXT")
    print(f"files: {n_files} JSON files ({size / n_files / 1e3:.0f} kB each on average; copy c of an episode "
          f"shifted by c * 100 s), kept steps {min(steps)}/{int(statistics.median(steps))}/{max(steps)} "
          f"(total {sum(steps)}; {lib_steps} in the first {n_lib}); {flops / 1e9:.2f} GFLOP for all files")

    # -- correctness: loop features == vectorised, onnxruntime == torch
    worst, wall_steps = 0.0, 0
    for e, m in zip(episodes, mats[:n_sim], strict=True):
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
    ours_lib = np.array([s.value for s in scorer.score_many([(e, CONTEXT) for e in parsed[:n_sim]])])
    theirs = np.array([torch_gru_one(module, m) for m in mats[:n_sim]])
    score_diff = float(np.abs(ours_lib - theirs).max())
    assert score_diff <= TOLERANCE, score_diff
    print(f"checks: loop == vectorised features to {worst:.1e} (dist_wall: {wall_steps} steps one 0.01 m rounding "
          f"quantum apart, shapely vs analytic at a .xx5 tie); onnxruntime == torch scores to {score_diff:.1e}")

    # -- library: files in -> scores out (median s per pass over the first n_lib files)
    s32 = Scorer(model_path, threads=1, max_batch=32)
    lib_parsed = parsed[:n_lib]
    lib_stp = steps_all[:n_lib]
    lib_mats = mats[:n_lib]
    main_fns = {
        "ours": lambda: scorer.score_many([(load_episode(p), CONTEXT) for p in lib_files]),
        "ours_b1": lambda: [scorer.score(load_episode(p), CONTEXT) for p in lib_files],
        "ours_pydantic": lambda: scorer.score_many([(read_trajectory(p), CONTEXT) for p in lib_files]),
        "parse": lambda: [load_episode(p) for p in lib_files],
        "parse_pydantic": lambda: [read_trajectory(p) for p in lib_files],
        "features": lambda: [(feature_matrix(st, CONTEXT), metrics_from_steps(st))
                             for st in (compute_steps(e.arrays) for e in lib_parsed)],
        "infer": lambda: s32.infer(lib_mats),
        "base": lambda: [baseline_file(module, p) for p in lib_files],
        "loop": lambda: [loop_features(e, CONTEXT) for e in episodes[:n_lib]],
        "torch": lambda: [torch_gru_one(module, m) for m in lib_mats],
    }
    timed = interleaved(main_fns, 10.0 if args.quick else 120.0, 3, 50)
    t = {k: v[0] for k, v in timed.items()}
    tw = {k: v[1] for k, v in timed.items()}
    rounds = timed["ours"][2]
    t_steps, _ = median_time(lambda: [compute_steps(e.arrays) for e in lib_parsed], budget / 2, 3, 50)
    t_metrics, _ = median_time(lambda: [metrics_from_steps(x) for x in lib_stp], budget / 2, 3, 50)
    t_matrix, _ = median_time(lambda: [feature_matrix(x, CONTEXT) for x in lib_stp], budget / 2, 3, 50)
    n_loop = min(n_lib, n_sim)  # the loop row runs on the distinct episodes only

    def per(key: str, n: int = n_lib) -> str:
        return f"{1e3 * t[key] / n:.2f}"

    print()
    print(f"library, files in -> scores out, one thread, {n_lib} files ({lib_steps} kept steps), median CPU s per "
          f"pass (wall s), {rounds} interleaved rounds after 1 warm-up round; load average "
          f"{' / '.join(f'{v:.2f}' for v in os.getloadavg())} on {os.cpu_count()} cores:")
    print()
    rows = [
        ("ours: load_episode (bytes -> arrays) + Scorer.score_many, buckets <= 32", "ours"),
        ("ours, batch 1: load_episode + Scorer.score per file", "ours_b1"),
        ("ours with the pydantic reader: read_trajectory + Scorer.score_many", "ours_pydantic"),
        ("baseline: json.load + loop features + torch GRU batch 1, per file", "base"),
    ]
    print(table(("pipeline", "CPU s per pass (wall)", "files/s", "ms per file", "baseline/ours (wall)"),
                [(name, f"{t[k]:.3f} ({tw[k]:.3f})", f"{n_lib / t[k]:.1f}", per(k),
                  f"{t['base'] / t[k]:.1f}x ({tw['base'] / tw[k]:.1f}x)" if k != "base" else "")
                 for name, k in rows]))
    print()
    print("where the time goes (same files, same rounds), CPU ms per file:")
    print()
    srows = [
        ("parse: load_episode (msgspec -> arrays)", per("parse"), f"{100 * t['parse'] / t['infer']:.1f} %"),
        ("parse, pydantic: read_trajectory (for comparison)", per("parse_pydantic"),
         f"{100 * t['parse_pydantic'] / t['infer']:.1f} %"),
        ("features: compute_steps + metrics_from_steps + feature_matrix", per("features"),
         f"{100 * t['features'] / t['infer']:.1f} %"),
        ("inference: Scorer.infer, max_batch 32", per("infer"), "100 %"),
        (f"baseline: loop features (on the {n_loop} distinct episodes)", per("loop", n_loop), ""),
        ("baseline: torch SN26GRU forward, batch 1, no_grad", per("torch"), ""),
    ]
    print(table(("stage", "ms per file", "share of our inference"), srows))
    print(f"features by stage, ms per file: compute_steps {1e3 * t_steps / n_lib:.2f}, metrics_from_steps "
          f"{1e3 * t_metrics / n_lib:.2f}, feature_matrix {1e3 * t_matrix / n_lib:.2f}")

    # -- inference only, all files
    print()
    print(f"inference only, Scorer.infer on the {n_files} prepared matrices (length-bucketed as in score_many):")
    print()
    infer: dict[int, float] = {}
    irows = []
    for b in (1, 8, 32):
        s_b = Scorer(model_path, threads=1, max_batch=b)
        groups = buckets(steps, b)
        padded = sum(len(g) * max(steps[i] for i in g) for g in groups)
        t_inf, r_inf = median_time(lambda s_b=s_b: s_b.infer(mats), budget if b > 1 else budget / 3, 1, 20)
        infer[b] = t_inf
        useful = flops / t_inf / 1e9
        irows.append((b, len(groups), f"{padded / sum(steps):.3f}", f"{1e3 * t_inf / n_files:.2f}",
                      f"{n_files / t_inf:.1f}", f"{sum(steps) / t_inf / 1e3:.1f}", f"{useful:.1f}",
                      f"{100 * useful / peak:.1f} %",
                      f"{(padded * f_step + n_files * f_mlp) / t_inf / 1e9:.1f}", r_inf))
    print(table(("max_batch", "batches", "padded/real steps", "ms per file", "files/s", "k steps/s",
                 "GFLOP/s (real steps)", "% of numpy peak", "GFLOP/s incl. padding", "repeats"), irows))
    rng = np.random.default_rng(3)
    eq_t, eq_n = 150, 32
    eq = [rng.uniform(-1, 1, (eq_t, arch.input_size)).astype(np.float32) for _ in range(eq_n)]
    eq_flops = eq_n * (eq_t * f_step + f_mlp)
    erows = []
    for b in (1, 8, 32):
        s_b = Scorer(model_path, threads=1, max_batch=b)
        t_eq, r_eq = median_time(lambda s_b=s_b: s_b.infer(eq), budget / 2, 3, 50)
        gf = eq_flops / t_eq / 1e9
        erows.append((b, eq_n // b, f"{1e3 * t_eq:.1f}", f"{gf:.1f}", f"{100 * gf / peak:.1f} %", r_eq))
    print()
    print(f"inference only, {eq_n} equal-length episodes of {eq_t} steps (no padding), by batch size:")
    print()
    print(table(("batch", "runs", "ms per pass", "GFLOP/s", "% of numpy peak", "repeats"), erows))
    shares = ort_node_profile(model_path, np.stack(eq), work)
    print()
    print(f"onnxruntime profiler, batch {eq_n} x {eq_t} steps, share of kernel time: "
          + ", ".join(f"{name} {100 * v:.1f} %" for name, v in shares if v >= 0.001))

    # -- whole process over all files
    ctx_args = ["--context-values", *(f"{v:g}" for v in CONTEXT)]
    ours_cmd = [sys.executable, "-m", "socnav_stream.cli", "score", *map(str, files), "--json", "--model",
                str(model_path), "--threads", "1", *ctx_args]
    base_cmd = [sys.executable, str(BENCH / "_baseline_score.py"), "--state", str(state_path), *ctx_args]
    # interleaved: our whole process, then one chunk of the files through the baseline process, R times; the
    # baseline's total is the sum of its chunks minus the start-up of every chunk but one (each chunk
    # process reports its start-up CPU), so both sides sample the same stretch of a noisy machine
    n_rounds = 2 if args.quick else 3
    chunks = [list(c) for c in np.array_split(np.array([str(f) for f in files]), n_rounds)]
    ours_runs: list[tuple[float, float]] = []
    ours_out: list[dict] = []
    base_cpu = base_wall = base_extra = 0.0
    base_out: list[dict] = []
    for r, chunk in enumerate(chunks):
        cpu, elapsed, ours_out, _ = run_process(ours_cmd)
        ours_runs.append((cpu, elapsed))
        cpu, elapsed, out, err = run_process([*base_cmd, *chunk])
        base_cpu, base_wall, base_out = base_cpu + cpu, base_wall + elapsed, base_out + out
        if r:
            base_extra += startup_cpu(err)
    t_base_proc = base_cpu - base_extra
    w_base_proc = base_wall - base_extra  # the start-up is CPU-bound: its wall time ~ its CPU time
    t_ours_proc = statistics.median(c for c, _ in ours_runs)
    w_ours_proc = statistics.median(w for _, w in ours_runs)
    startup, w_startup, _, _ = run_process([sys.executable, "-c", "import socnav_stream.cli, onnxruntime"])
    assert len(ours_out) == len(base_out) == n_files
    proc_diff = max(abs(a["score"] - b["score"]) for a, b in zip(ours_out, base_out, strict=True))
    assert all(a["name"] == b["name"] for a, b in zip(ours_out, base_out, strict=True))
    assert proc_diff <= TOLERANCE, proc_diff
    print()
    print(f"whole process, {n_files} files in -> {n_files} JSON scores out, one thread (spawn to exit: CPU s of "
          f"the child, wall s; ours median of {len(ours_runs)} runs "
          f"{', '.join(f'{c:.2f} ({w:.2f})' for c, w in ours_runs)} s):")
    print()
    prow = [
        ("ours: socnav score FILE... --json --threads 1", f"{t_ours_proc:.2f} ({w_ours_proc:.2f})",
         f"{n_files / t_ours_proc:.1f}", f"{1e3 * t_ours_proc / n_files:.2f}",
         f"{t_base_proc / t_ours_proc:.1f}x ({w_base_proc / w_ours_proc:.1f}x)"),
        ("baseline: python bench/_baseline_score.py FILE...", f"{t_base_proc:.2f} ({w_base_proc:.2f})",
         f"{n_files / t_base_proc:.1f}", f"{1e3 * t_base_proc / n_files:.2f}", ""),
    ]
    print(table(("process", "CPU s (wall)", "files/s", "CPU ms per file", "baseline/ours (wall)"), prow))
    print(f"  the baseline ran in {n_rounds} chunks interleaved with our runs; {base_extra:.2f} s of start-up CPU of "
          f"all chunks but the first is subtracted from its CPU and wall time")
    print(f"  start-up alone (python -c 'import socnav_stream.cli, onnxruntime'): {startup:.2f} s CPU "
          f"({w_startup:.2f} s wall); every score of the two processes agrees to {proc_diff:.1e}")

    # -- verdicts
    print()
    ratio_lib = t["base"] / t["ours"]
    ratio_proc = t_base_proc / t_ours_proc  # CPU time; the wall ratio is printed above
    gf_batched = flops / infer[32] / 1e9
    parse_share = 100 * t["parse"] / t["infer"]
    feat_share = 100 * t["features"] / t["infer"]
    end_gf, _ = numpy_peak(PEAK_N, budget)  # the shared host's speed drifts: the same probe at the end
    print(f"peak (numpy fp32 {PEAK_N}^3, 1 thread): {peak:.1f} GFLOP/s (used for the shares); the same probe at "
          f"the end of the run: {end_gf:.1f} GFLOP/s")
    for what, ok, text in (
        ("library", ratio_lib >= RATIO_TARGET, f"library files -> scores: {ratio_lib:.1f}x the baseline"),
        ("process", ratio_proc >= RATIO_TARGET, f"socnav score as a whole process over {n_files} files: "
                                                  f"{ratio_proc:.1f}x the baseline"),
        ("peak", 100 * gf_batched / peak >= PEAK_TARGET, f"batched GRU (max_batch 32, {n_files} files): "
                                                         f"{gf_batched:.1f} GFLOP/s = {100 * gf_batched / peak:.1f} % "
                                                         "of peak"),
        ("parse", parse_share <= PARSE_TARGET, f"parse {parse_share:.1f} % of inference (features "
                                               f"{feat_share:.1f} %)"),
    ):
        target = {"library": f">= {RATIO_TARGET:g}x", "process": f">= {RATIO_TARGET:g}x",
                  "peak": f">= {PEAK_TARGET:g} %", "parse": f"<= {PARSE_TARGET:g} %"}[what]
        print(f"{text}: {'meets' if ok else 'does NOT meet'} the {target} target")

    # what 12x leaves for everything but the GRU: the baseline per file / 12 minus our inference per file
    per_file = {k: 1e3 * t[k] / n_lib for k in ("base", "ours", "parse", "features", "infer")}
    room = per_file["base"] / RATIO_TARGET - per_file["infer"]
    print(f"ceiling: inference alone (fp32 GRU, max_batch 32) is {per_file['base'] / per_file['infer']:.1f}x the "
          f"baseline; {RATIO_TARGET:g}x leaves {room:.2f} ms per file for reading, parsing, features and "
          f"overhead (now {per_file['ours'] - per_file['infer']:.2f}: parse {per_file['parse']:.2f}, features "
          f"{per_file['features']:.2f})")

    if args.profile:
        print()
        print(profile_text(lambda: [scorer.score_many([(load_episode(p), CONTEXT) for p in lib_files])
                                    for _ in range(3)], "3 x (load_episode + Scorer.score_many)"))
        print()
        print(profile_text(lambda: [baseline_file(module, p) for p in lib_files[:16]],
                           "the baseline on the first 16 files"))
    if limits is not None:
        limits.restore_original_limits()
    tmp.cleanup()
    print(f"total wall time {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
