#!/usr/bin/env python3
"""Benchmark: the backend's global Sim(3) solve vs the number of keyframes and edges.

Synthetic keyframe graphs (`pow3rmap.backend.synthetic`: a box room, consecutive edges plus random loop
edges between keyframes up to a quarter lap apart) at the network resolution (default 384×512), with
the correspondences of every ``--stride``-th pixel row and column per edge direction (the backend's
``pixel_stride``; the paper uses every pixel, which only a GPU affords at these graph sizes). For each
size: the median wall time of one solve from perturbed poses (10 Gauss-Newton iterations at most),
split into linearisation (per-correspondence work) and the linear solves, and peak RSS. Baselines run
in the same process on the same normal equations: a dense float64 Cholesky of the full system
(torch) and SciPy's SuperLU, against CHOLMOD through cholespy, which the solver uses.

Memory: the stored edges (10 B per correspondence and direction, as the backend stores them) and the
keyframe data are the graph's; the solve's working memory on top of them is measured as the rise of the
process's peak RSS during one solve (the high-water mark is reset first through /proc/self/clear_refs;
on CUDA, torch's peak allocation). It is set by ``--chunk`` (``backend.chunk_correspondences``), not by
the graph: ``--memory-only`` measures just that, for several chunk sizes, at ``--stride 1``.

    python -m pow3rmap.tools.bench_backend [--sizes 50 200 500] [--stride 8] [--repeats 3] [--device cpu]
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

REPO = Path(__file__).resolve().parents[2]  # the checkout (configs/, ../shared)

from pow3rmap.backend.solver import _assemble, _Problem, _sparse_cholesky_solve, solve_graph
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


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_size(N: int, args) -> dict:
    device = torch.device(args.device)
    G = make_graph(N, H=args.height, W=args.width, loops=N // 4, seed=0, stride=args.stride, device=device)
    cfg = BackendConfig(max_iter=10, step_tol=0.0, cost_tol=0.0)  # 10 iterations: comparable work per size
    P = perturb(G.poses, rotation=0.01, translation=0.02, log_scale=0.01, seed=1)
    directed = [e for e in G.edges if len(e) > 0]
    correspondences = sum(len(e) for e in directed)

    solution = solve_graph(P, G.data, directed, [0], cfg)  # warm-up, and the result reported
    solve_s = median_time(lambda: solve_graph(P, G.data, directed, [0], cfg), args.repeats)

    problem = _Problem(directed, G.data, cfg)
    lin_s = median_time(lambda: problem.linearise(Sim3(P)), args.repeats)
    i, j, M, v, _ = problem.linearise(Sim3(P))
    variable = np.arange(N) - 1  # keyframe 0 fixed
    H, g = _assemble(i, j, M, v, Sim3(P), variable)
    chol_s = median_time(lambda: _sparse_cholesky_solve(H, g), args.repeats)
    lu_s = median_time(lambda: spla.splu(H.tocsc()).solve(g), args.repeats)
    Hd = torch.from_numpy(H.toarray())
    gd = torch.from_numpy(g)[:, None]
    dense_s = median_time(lambda: torch.cholesky_solve(gd, torch.linalg.cholesky(Hd)), args.repeats)
    return dict(N=N, edges=len(G.pairs), directed=len(directed), corr=correspondences, solve_s=solve_s,
                iterations=solution.iterations, lin_ms=lin_s * 1e3, chol_ms=chol_s * 1e3, lu_ms=lu_s * 1e3,
                dense_ms=dense_s * 1e3, cost_ratio=solution.final_cost / solution.initial_cost, rss=peak_rss_mb())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[50, 200, 500])
    ap.add_argument("--stride", type=int, default=8, help="correspondence grid stride (backend.pixel_stride)")
    ap.add_argument("--height", type=int, default=384)
    ap.add_argument("--width", type=int, default=512)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--memory-only", action="store_true", help="measure the solve's working memory per chunk size")
    ap.add_argument("--chunks", type=int, nargs="+", default=[1 << 16, 1 << 20],
                    help="backend.chunk_correspondences values for --memory-only")
    ap.add_argument("--max-iter", type=int, default=2, help="Gauss-Newton iterations for --memory-only")
    ap.add_argument("--cache-mb", type=int, default=BackendConfig().solve_cache_mb,
                    help="backend.solve_cache_mb for --memory-only")
    args = ap.parse_args(argv)
    if args.memory_only and "MALLOC_MMAP_THRESHOLD_" not in os.environ and argv is None:
        # glibc then returns every freed block over 64 kB at once, so the resident set follows live memory
        # and the high-water mark measures the solve; the variable is read at process start, hence the re-exec.
        os.execve(sys.executable, [sys.executable, *sys.argv], {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536"})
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
          f"{args.width}x{args.height}, correspondences on every {args.stride}th pixel row/column")
    print(f"{'KF':>5} {'edges':>6} {'corr':>9} {'solve s':>8} {'it':>3} {'lin ms':>8} {'CHOLMOD ms':>10} "
          f"{'SuperLU ms':>10} {'dense ms':>9} {'dense/CHOLMOD':>13} {'cost ratio':>10} {'peak RSS MB':>11}")
    rows = []
    for N in args.sizes:
        r = bench_size(N, args)
        rows.append(r)
        print(f"{r['N']:>5} {r['edges']:>6} {r['corr']:>9} {r['solve_s']:>8.2f} {r['iterations']:>3} {r['lin_ms']:>8.1f} "
              f"{r['chol_ms']:>10.2f} {r['lu_ms']:>10.2f} {r['dense_ms']:>9.1f} {r['dense_ms'] / r['chol_ms']:>13.1f} "
              f"{r['cost_ratio']:>10.2e} {r['rss']:>11.0f}", flush=True)
    if len(rows) > 1:
        per_corr = [r["lin_ms"] / r["corr"] * 1e6 for r in rows]
        print("linearisation per correspondence (ns): " + ", ".join(f"{x:.0f}" for x in per_corr)
              + "  (flat = cost linear in edges)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
