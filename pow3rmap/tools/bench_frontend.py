#!/usr/bin/env python3
"""Benchmark: the two-view front end's per-frame cost by stage, without the network pass.

Oracle pointmaps of real frames (exact two-view predictions from sensor depth and GT) at 512×384 are
fed to the stages the network front end runs for every frame: the scale site, projective matching,
the Sim(3) solve and fusion (Eq. 2). Prints the median milliseconds of each stage over the frames of
the sequence, their sum, the peak memory, and the ratio of the total to the 60 ms/frame goal.
Runs on CPU and, when present, CUDA (each device timed in the same process).

    python -m pow3rmap.tools.bench_frontend [SEQ] [--frames 20] [--device cpu|cuda|all]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time
from pathlib import Path

import torch


from pow3rmap.config import load_config
from pow3rmap.device import ACCELERATOR, peak_memory_bytes, reset_peak_memory, resolve_device, synchronize
from pow3rmap.geometry.camera import ray_constrain
from pow3rmap.geometry.lie import Sim3
from pow3rmap.geometry.pointmap import depth_scale_factor, fuse_most_confident
from pow3rmap.io.datasets import open_sequence
from pow3rmap.models.oracle import OraclePredictor
from pow3rmap.tracking.matching import match_projective
from pow3rmap.tracking.sim3_solver import solve_frame_to_keyframe

GOAL_MS = 60.0


def _sync(device: torch.device) -> None:
    synchronize(device)


def bench(frames, device: torch.device, cfg) -> dict[str, list[float]]:
    oracle = OraclePredictor(cfg.oracle, device)
    keyframe = frames[0]
    kf_pm = oracle.keyframe_pointmap(keyframe)
    H, W = kf_pm.C.shape
    P = H * W
    K = torch.as_tensor(keyframe.K, dtype=torch.float32, device=device)
    times: dict[str, list[float]] = {"scale": [], "matching": [], "solve": [], "fusion": []}
    warm = None
    for frame in frames[1:]:
        pred = oracle.predict_pair(frame, keyframe)
        Z = torch.from_numpy(frame.depth).to(device)
        _sync(device)

        t0 = time.perf_counter()
        pred = pred.scaled(depth_scale_factor(pred.X_ii, Z))
        _sync(device)
        t1 = time.perf_counter()
        m = match_projective(pred.X_ii[None], pred.X_ji[None], cfg.matching, init_idx=warm)
        warm = m.idx
        _sync(device)
        t2 = time.perf_counter()
        idx = m.idx[0]
        X_f = ray_constrain(pred.X_ii, K).reshape(P, 3)[idx]
        X_k = ray_constrain(kf_pm.X, K).reshape(P, 3)
        sol = solve_frame_to_keyframe(X_f, X_k, m.valid[0], K, H, W, Sim3.identity(device=device), cfg.tracking)
        _sync(device)
        t3 = time.perf_counter()
        X_kk = sol.T_kf.act(pred.X_ji.reshape(P, 3)).reshape(H, W, 3)
        kf_X, kf_C = fuse_most_confident(kf_pm.X, kf_pm.C, X_kk, pred.C_ji)
        _sync(device)
        t4 = time.perf_counter()
        for name, dt in zip(times, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
            times[name].append(dt * 1e3)
    return times


def main() -> int:
    default_seq = Path(__file__).resolve().parents[1] / "data" / "sample_icl_livingroom1"
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("seq", nargs="?", default=str(default_seq), help="a sequence with GT (default: bundled sample)")
    p.add_argument("--frames", type=int, default=5, help="frames tracked against the first (default 5)")
    p.add_argument("--device", choices=("cpu", ACCELERATOR, "all"), default="all")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    cfg = load_config()
    seq = open_sequence(args.seq, max_frames=args.frames + 1)
    frames = [seq[i] for i in range(len(seq))]
    devices = [torch.device("cpu")]
    if args.device in (ACCELERATOR, "all") and torch.cuda.is_available():
        devices.append(resolve_device(ACCELERATOR))
    if args.device == ACCELERATOR:
        devices = devices[1:]
    print(f"{args.seq}: {len(frames) - 1} frames against a keyframe at {seq.out_shape[1]}x{seq.out_shape[0]}, "
          f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads")
    for device in devices:
        bench(frames[:2], device, cfg)  # warm-up (allocations, kernels)
        reset_peak_memory(device)
        times = bench(frames, device, cfg)
        medians = {k: statistics.median(v) for k, v in times.items()}
        total = sum(medians.values())
        line = "  ".join(f"{k} {v:7.1f}" for k, v in medians.items())
        print(f"  {device.type:4s} median ms: {line}  | total {total:7.1f} ms = {total / GOAL_MS:.2f}x the "
              f"{GOAL_MS:.0f} ms goal")
        peak = peak_memory_bytes(device)
        if peak is not None:
            print(f"       peak {device.type} memory {peak / 2**20:.0f} MiB")
    print(f"  peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
