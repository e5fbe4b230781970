#!/usr/bin/env python3
"""Benchmark: the backend's global Sim(3) solve vs the number of keyframes and edges, on the host and device paths.

Synthetic keyframe graphs (`pow3rmap.backend.synthetic`: a box room, consecutive edges plus random loop
edges between keyframes up to a quarter lap apart) at the network resolution (default 384×512), with
the correspondences of every ``--stride``-th pixel row and column per edge direction (the backend's
``pixel_stride``; the paper uses every pixel, which only a GPU affords at these graph sizes). For each
size and each way of solving the reduced system (``backend.solve_on``): ``host`` (SciPy assembly, CHOLMOD
through cholespy: the CPU's default), ``device`` (torch assembly on ``--device``, a dense Cholesky there up to
``backend.dense_solve_max_dim`` unknowns: a GPU's default) and ``device-sparse`` (torch assembly, cholespy on
the device's tensors), in the same process on the same graph:

- the median wall time of one solve from perturbed poses (10 Gauss-Newton iterations at most) and its ratio to
  the host path's;
- the median time of one iteration's linear system (assembly + factorisation + solve, from the same
  linearisation) and its ratio to the host path's;
- the solve's working memory (the rise of the process's peak RSS during one solve, its high-water mark reset
  first through /proc/self/clear_refs, exact with ``--exact-memory``; on CUDA, torch's peak allocation) and the
  process's peak RSS;
- how far each path's poses are from the host path's (metres, radians).

Once per size, the linearisation (per-correspondence work, shared by all paths) and, as baselines on the host
path's matrix, CHOLMOD alone and SciPy's SuperLU.

Memory: the stored edges (10 B per correspondence and direction, as the backend stores them) and the
keyframe data are the graph's; the solve's working memory on top of them is set by ``--chunk``
(``backend.chunk_correspondences``), not by the graph: ``--memory-only`` measures just that, for several chunk
sizes, at ``--stride 1``.

    python -m pow3rmap.tools.bench_backend [--keyframes 50,500] [--stride 8] [--repeats 3] [--device cpu]
    python -m pow3rmap.tools.bench_backend --sizes 500 --stride 1 --memory-only --chunks 65536 1048576 --max-iter 2
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse.linalg as spla
import torch

from pow3rmap.backend.solver import DeviceSystem, Problem, assemble, solve_graph, sparse_cholesky_solve
from pow3rmap.backend.synthetic import make_graph, perturb
from pow3rmap.config import BackendConfig
from pow3rmap.device import is_cuda
from pow3rmap.geometry.lie import Sim3


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _status_mb(key: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024.0
    raise KeyError(key)


def solve_working_mb(fn, device: torch.device) -> float:
    """MiB that ``fn`` needs beyond what the process holds when it starts (peak minus current)."""
    if is_cuda(device):
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        fn()
        torch.cuda.synchronize()
        return (torch.cuda.max_memory_allocated() - base) / 2**20
    Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the current RSS (Linux ≥ 4.0)
    base = _status_mb("VmRSS")
    fn()
    return _status_mb("VmHWM") - base


def graph_mb(G) -> tuple[float, float]:
    """(stored edges, keyframe data) in MiB."""
    edges = sum(t.numel() * t.element_size() for e in G.edges for t in (e.pix_j, e.pix_i, e.q))
    data = sum(t.numel() * t.element_size() for t in (G.data.depth, G.data.confidence, G.data.rays))
    return edges / 2**20, data / 2**20


def bench_memory(N: int, args) -> list[dict]:
    device = torch.device(args.device)
    G = make_graph(N, H=args.height, W=args.width, loops=N // 4, seed=0, stride=args.stride, device=device)
    P = perturb(G.poses, rotation=0.01, translation=0.02, log_scale=0.01, seed=1)
    directed = [e for e in G.edges if len(e) > 0]
    corr = sum(len(e) for e in directed)
    edges_mb, data_mb = graph_mb(G)
    rows = []
    for chunk in args.chunks:
        cfg = BackendConfig(max_iter=args.max_iter, step_tol=0.0, cost_tol=0.0, chunk_correspondences=chunk,
                            solve_cache_mb=args.cache_mb)
        t0 = time.perf_counter()
        out = {}
        working = solve_working_mb(lambda: out.setdefault("s", solve_graph(P, G.data, directed, [0], cfg)), device)
        seconds = time.perf_counter() - t0
        rows.append(dict(N=N, corr=corr, chunk=chunk, edges_mb=edges_mb, data_mb=data_mb, working_mb=working,
                         solve_s=seconds, iterations=out["s"].iterations,
                         cost_ratio=out["s"].final_cost / out["s"].initial_cost, rss=peak_rss_mb()))
    return rows


PATHS = (("host", dict(solve_on="host")), ("device", dict(solve_on="device")),
         ("device-sparse", dict(solve_on="device", dense_solve_max_dim=0)))


def _synchronise(device: torch.device) -> None:
    if is_cuda(device):
        torch.cuda.synchronize()


def median_time(fn, repeats: int, device: torch.device = torch.device("cpu")) -> float:
    times = []
    for _ in range(repeats):
        _synchronise(device)
        t0 = time.perf_counter()
        fn()
        _synchronise(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _pose_difference(a: torch.Tensor, b: torch.Tensor) -> tuple[float, float]:
    """Largest camera-centre distance (m) and relative rotation angle (rad) between two pose sets."""
    A, B = Sim3(a.cpu()), Sim3(b.cpu())
    angle = (A.inv() * B).log()[:, 3:6].norm(dim=-1)
    return float((A.translation - B.translation).norm(dim=-1).max()), float(angle.max())


def bench_size(N: int, args) -> dict:
    device = torch.device(args.device)
    G = make_graph(N, H=args.height, W=args.width, loops=N // 4, seed=0, stride=args.stride, device=device)
    P = perturb(G.poses, rotation=0.01, translation=0.02, log_scale=0.01, seed=1)
    directed = [e for e in G.edges if len(e) > 0]
    correspondences = sum(len(e) for e in directed)
    base = dict(max_iter=10, step_tol=0.0, cost_tol=0.0)  # 10 iterations at most: comparable work per size

    problem = Problem(directed, G.data, BackendConfig(**base))
    T = Sim3(P)
    lin_s = median_time(lambda: problem.linearise(T), args.repeats, device)
    i, j, M, v, _ = problem.linearise(T)
    variable = np.arange(N) - 1  # keyframe 0 fixed
    H, g = assemble(i, j, M, v, T, variable)
    chol_s = median_time(lambda: sparse_cholesky_solve(H, g), args.repeats)
    lu_s = median_time(lambda: spla.splu(H.tocsc()).solve(g), args.repeats)

    # Per path: one solve measured for its working memory (also the warm-up and the result compared), then
    # the timings in interleaved rounds (host, device, device-sparse, host, ...) so that a slower stretch of a
    # shared machine falls on every path alike; medians over the rounds.
    paths, solves, systems = [], [], []
    for name, overrides in PATHS:
        cfg = BackendConfig(**base, **overrides)
        out = {}
        working = solve_working_mb(lambda: out.setdefault("s", solve_graph(P, G.data, directed, [0], cfg)), device)
        solution = out["s"]
        solves.append(lambda cfg=cfg: solve_graph(P, G.data, directed, [0], cfg))
        if overrides["solve_on"] == "host":
            systems.append(lambda: sparse_cholesky_solve(*assemble(i, j, M, v, T, variable)))
            kind = "host"
        else:
            system = DeviceSystem(i, j, N, [0], cfg, fix_scale=False)
            systems.append(lambda system=system: system.step(M, v, T))
            kind = "dense" if system.dense else "sparse"
        paths.append(dict(name=name, kind=kind, working_mb=working, iterations=solution.iterations,
                          poses=solution.poses, status=solution.status or "ok",
                          cost_ratio=solution.final_cost / solution.initial_cost, rss=peak_rss_mb()))
    solve_times = [[] for _ in paths]
    system_times = [[] for _ in paths]
    for _ in range(args.repeats):
        for n in range(len(paths)):
            solve_times[n].append(median_time(solves[n], 1, device))
            system_times[n].append(median_time(systems[n], 1, device))
    for p, st, yt in zip(paths, solve_times, system_times):
        p["solve_s"], p["system_ms"] = statistics.median(st), statistics.median(yt) * 1e3
    host = paths[0]
    for p in paths:
        p["dt"], p["dr"] = _pose_difference(host["poses"], p["poses"])
        p["solve_ratio"], p["system_ratio"] = p["solve_s"] / host["solve_s"], p["system_ms"] / host["system_ms"]
    return dict(N=N, edges=len(G.pairs), directed=len(directed), corr=correspondences, lin_ms=lin_s * 1e3,
                chol_ms=chol_s * 1e3, lu_ms=lu_s * 1e3, unknowns=7 * (N - 1), paths=paths)


def _sizes(text: str) -> list[int]:
    try:
        sizes = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--keyframes wants comma-separated integers, got {text!r}") from None
    if not sizes or min(sizes) < 2:
        raise argparse.ArgumentTypeError("--keyframes wants sizes of at least 2 keyframes")
    return sizes


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keyframes", type=_sizes, default=None, metavar="N,N,...",
                    help="graph sizes in keyframes, comma-separated (default 50,200,500)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[50, 200, 500], help="the same, space-separated")
    ap.add_argument("--stride", type=int, default=8, help="correspondence grid stride (backend.pixel_stride)")
    ap.add_argument("--height", type=int, default=384)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--memory-only", action="store_true", help="measure the solve's working memory per chunk size")
    ap.add_argument("--exact-memory", action="store_true",
                    help="make glibc return freed blocks over 64 kB at once (re-exec), so that the working-memory "
                         "column is the solve's on the CPU (without it, a lower bound: the rise counts only what "
                         "glibc's cache of freed blocks could not serve); every large allocation then costs an mmap")
    ap.add_argument("--chunks", type=int, nargs="+", default=[1 << 16, 1 << 20],
                    help="backend.chunk_correspondences values for --memory-only")
    ap.add_argument("--max-iter", type=int, default=2, help="Gauss-Newton iterations for --memory-only")
    ap.add_argument("--cache-mb", type=int, default=BackendConfig().solve_cache_mb,
                    help="backend.solve_cache_mb for --memory-only")
    args = ap.parse_args(argv)
    if args.keyframes is not None:
        args.sizes = args.keyframes
    if (args.memory_only or args.exact_memory) and "MALLOC_MMAP_THRESHOLD_" not in os.environ and argv is None:
        # glibc then returns every freed block over 64 kB at once, so the resident set follows live memory
        # and the high-water mark measures the solve; the variable is read at process start, hence the re-exec.
        # As a module (not the script path), so the re-exec imports the same pow3rmap as this process.
        command = ["-m", __spec__.name] if __spec__ is not None else [sys.argv[0]]
        os.execve(sys.executable, [sys.executable, *command, *sys.argv[1:]],
                  {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536"})
    if args.memory_only:
        print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {args.device}, "
              f"{args.width}x{args.height}, correspondences on every {args.stride}th pixel row/column, "
              f"{args.max_iter} Gauss-Newton iterations, fixed-plane cache {args.cache_mb} MiB")
        print(f"{'KF':>5} {'corr':>11} {'chunk':>9} {'edges MiB':>9} {'KF data MiB':>11} {'solve working MiB':>17} "
              f"{'solve s':>8} {'s/iter':>7} {'cost ratio':>10} {'peak RSS MiB':>12}")
        for N in args.sizes:
            for r in bench_memory(N, args):
                print(f"{r['N']:>5} {r['corr']:>11} {r['chunk']:>9} {r['edges_mb']:>9.0f} {r['data_mb']:>11.0f} "
                      f"{r['working_mb']:>17.0f} {r['solve_s']:>8.1f} {r['solve_s'] / max(r['iterations'] + 1, 1):>7.2f} "
                      f"{r['cost_ratio']:>10.2e} {r['rss']:>12.0f}", flush=True)
        return 0
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {args.device}, "
          f"{args.width}x{args.height}, correspondences on every {args.stride}th pixel row/column, "
          f"backend.dense_solve_max_dim {BackendConfig().dense_solve_max_dim}, medians of {args.repeats}, working "
          f"memory {'exact' if 'MALLOC_MMAP_THRESHOLD_' in os.environ or is_cuda(torch.device(args.device)) else 'a lower bound (see --exact-memory)'}")
    rows = []
    for N in args.sizes:
        r = bench_size(N, args)
        rows.append(r)
        print(f"\n{r['N']} keyframes ({r['unknowns']} unknowns), {r['edges']} edges, {r['corr']} correspondences: "
              f"linearise {r['lin_ms']:.1f} ms; on the host path's matrix CHOLMOD alone {r['chol_ms']:.2f} ms, "
              f"SuperLU {r['lu_ms']:.2f} ms")
        print(f"  {'path':<14} {'system':>6} {'solve s':>8} {'vs host':>7} {'it':>3} {'system ms/it':>12} "
              f"{'vs host':>7} {'working MiB':>11} {'peak RSS MiB':>12} {'Δt m':>8} {'Δθ rad':>8} {'cost ratio':>10}")
        for p in r["paths"]:
            print(f"  {p['name']:<14} {p['kind']:>6} {p['solve_s']:>8.3f} {p['solve_ratio']:>6.2f}× {p['iterations']:>3} "
                  f"{p['system_ms']:>12.2f} {p['system_ratio']:>6.2f}× {p['working_mb']:>11.0f} {p['rss']:>12.0f} "
                  f"{p['dt']:>8.1e} {p['dr']:>8.1e} {p['cost_ratio']:>10.2e}" + ("" if p["status"] == "ok" else
                                                                                 f"  ({p['status']})"), flush=True)
    if len(rows) > 1:
        per_corr = [r["lin_ms"] / r["corr"] * 1e6 for r in rows]
        print("\nlinearisation per correspondence (ns): " + ", ".join(f"{x:.0f}" for x in per_corr)
              + "  (flat = cost linear in edges)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
