#!/usr/bin/env python3
"""Benchmark: a full-length sequence, the backend's cost along it, beside Open3D's dense SLAM, one process.

The frames are read and preprocessed once, before timing. Then, on the same frames:

- ``sensor``: the sensor front end with the configured backend schedule (default: local solves, a global
  solve only for a loop edge the current poses do not explain);
- ``sensor, full solve``: the same with the paper's backend (preset ``backend_paper``: a global solve
  over every edge after every keyframe, an edge for every verified loop candidate, every correspondence of
  the pixel grid), for the accuracy and cost the schedule is compared with;
- ``oracle``: the two-view front end on exact pointmaps (when the sequence has ground truth for every frame
  it keeps; frames outside the ground truth are skipped as ``pow3rmap run`` skips them);
- Open3D's ``t.pipelines.slam.Model`` (frame-to-model ICP + TSDF, its dense-SLAM example settings).

Per run: FPS (frames over the loop's total time, backend included) and its ratio to Open3D's; the
backend's milliseconds per keyframe (everything a keyframe caused: its edges, retrieval, loop verification
and solves) as median, p95 and max, and the medians over the first and the last half of the keyframes (a
flat cost does not grow with the map); solves (local/global), iterations, edges, correspondences; ATE
(keyframes Sim3, all frames SE3, final poses). Also the process's peak RSS, and a PNG of backend
milliseconds against keyframe index (``--png``).

    python -m pow3rmap.tools.bench_long ../shared/data/7scenes_redkitchen_first500 --stride 1 --png cost.png
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from pow3rmap.config import load_config
from pow3rmap.device import resolve_device
from pow3rmap.eval.trajectory import ape
from pow3rmap.io.trajectory import Trajectory
from pow3rmap.geometry.lie import rigid_matrices

from .bench_sensor import add_sequence_arguments, load_frames, run_open3d_slam, sequence_flags, timed_run

# The paper's backend (preset backend_paper): a global solve over every edge after every keyframe, an edge
# for every verified candidate, every correspondence of the stride grid.
FULL_SOLVE = ["backend.scope=global", "backend.solve=every_keyframe", "backend.redundant_hops=0",
              "backend.max_correspondences=0"]


def run(frames, cfg, device) -> dict:
    """One pipeline over the frames: timings, backend log, final poses."""
    pipeline, times = timed_run(frames, cfg, device)
    backend = pipeline.backend
    per_kf = [backend.keyframe_ms.get(k, 0.0) for k in range(len(pipeline.map))] if backend else []
    return {
        "times": times, "per_keyframe_ms": per_kf, "summary": backend.summary() if backend else {},
        "tracking": pipeline.frontend.summary().get("tracking", {}),
        "stamps": np.array([r.timestamp for r in pipeline.results]),
        "poses": rigid_matrices(pipeline.poses()),
        "kf_stamps": np.array([k.timestamp for k in pipeline.map]),
        "kf_poses": rigid_matrices([k.T_WC for k in pipeline.map]),
        "keyframes": len(pipeline.map), "lost": pipeline.stats.lost_frames, "relocalisations": pipeline.stats.relocalisations,
        "marks": pipeline.frame_marks(),  # '' for the frames trajectory.txt writes as posed
        "solves": [s.__dict__ for s in backend.solves] if backend else [],
    }


def warm_up_solver(device) -> None:
    from pow3rmap.backend.solver import solve_graph
    from pow3rmap.backend.synthetic import make_graph, perturb
    from pow3rmap.config import BackendConfig

    G = make_graph(4, device=device)
    solve_graph(perturb(G.poses, 0.01, 0.01, 0.01), G.data, G.edges, [0], BackendConfig())


def backend_cost(per_kf: list[float]) -> dict:
    ms = np.array(per_kf[1:] or [0.0])  # keyframe 0 has no edges
    half = len(ms) // 2
    first, last = (ms[:half], ms[half:]) if half else (ms, ms)
    return {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)), "max": float(ms.max()),
            "first_half_median": float(np.median(first)), "last_half_median": float(np.median(last)),
            "growth": float(np.median(last) / max(np.median(first), 1e-9))}


def ate(gt: Trajectory | None, stamps, poses) -> float | None:
    if gt is None or len(stamps) < 3:
        return None
    return ape(gt, Trajectory.from_matrices(stamps, poses), align="se3", max_diff=0.02).rmse


def kf_ate(gt: Trajectory | None, stamps, poses) -> float | None:
    if gt is None or len(stamps) < 3:
        return None
    return ape(gt, Trajectory.from_matrices(stamps, poses), align="sim3", max_diff=0.02).rmse


def report(name: str, r: dict, gt, o3d_fps: float) -> dict:
    s = r["summary"]
    fps = len(r["times"]) / sum(r["times"])
    return {
        "run": name, "frames": len(r["times"]), "fps": fps, "fps_ratio": fps / o3d_fps,
        "median_frame_ms": 1e3 * statistics.median(r["times"]),
        "keyframes": r["keyframes"], "lost": r["lost"], "relocalisations": r["relocalisations"],
        "backend_ms": backend_cost(r["per_keyframe_ms"]),
        "solves": s.get("solves", 0), "local_solves": s.get("local_solves", 0),
        "global_solves": s.get("global_solves", 0), "iterations": s.get("iterations", 0),
        "solve_s": s.get("solve_ms", 0.0) / 1e3, "edges": s.get("edges", 0), "loop_edges": s.get("loop_edges", 0),
        "loop_candidates": s.get("loop_candidates", 0), "redundant_candidates": s.get("redundant_candidates", 0),
        "correspondences": s.get("correspondences", 0), "backend_stage_ms": s.get("stage_ms", {}),
        "ate_kf_sim3": kf_ate(gt, r["kf_stamps"], r["kf_poses"]), "ate_all_se3": ate(gt, r["stamps"], r["poses"]),
    }


def plot(path: str, runs: dict[str, dict], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    for name, r in runs.items():
        ms = r["per_keyframe_ms"]
        ax.plot(range(len(ms)), ms, ".-", ms=3, lw=0.8, label=name)
    ax.set_xlabel("keyframe index")
    ax.set_ylabel("backend ms caused by the keyframe")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def cm(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.2f}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_sequence_arguments(p)
    p.add_argument("--no-full", action="store_true", help="skip the full-solve-every-keyframe run")
    p.add_argument("--no-oracle", action="store_true", help="skip the oracle run")
    p.add_argument("--no-open3d", action="store_true", help="skip Open3D (for tuning runs: no FPS ratio)")
    p.add_argument("--png", help="write backend ms per keyframe against keyframe index here")
    p.add_argument("--json", help="write every number (and the per-keyframe costs) to this file")
    args = p.parse_args(argv)

    device = resolve_device(args.device)
    cfg = load_config(overrides=args.set, flags=sequence_flags(args))
    seq, frames, stamps, gt = load_frames(args.seq, cfg, None)
    # Warm-up (first-call allocations, lazy imports: torch's first broadcast_shapes alone is slow) of
    # every system, the backend's solve included, then measure in the same process.
    run(frames[:3], cfg, device)
    run_open3d_slam(frames[:3], device)
    warm_up_solver(device)

    t0 = time.perf_counter()
    o3d_T, o3d_t = run_open3d_slam(frames[:3] if args.no_open3d else frames, device)
    o3d_fps = float("nan") if args.no_open3d else len(o3d_t) / sum(o3d_t)
    runs = {"sensor": run(frames, cfg, device)}
    if not args.no_full:
        runs["sensor, full solve"] = run(frames, load_config(overrides=[*args.set, *FULL_SOLVE],
                                                             flags=sequence_flags(args)), device)
    if not args.no_oracle and seq.has_gt:
        with_gt = [f for f in frames if f.pose_gt is not None]
        oracle_cfg = load_config(overrides=["model.name=oracle", *args.set], flags=sequence_flags(args))
        runs["oracle"] = run(with_gt, oracle_cfg, device)
    rows = [report(name, r, gt, o3d_fps) for name, r in runs.items()]
    o3d = {"run": "Open3D dense SLAM", "frames": len(o3d_t), "fps": o3d_fps, "fps_ratio": 1.0,
           "median_frame_ms": 1e3 * statistics.median(o3d_t),
           "ate_kf_sim3": None if args.no_open3d else kf_ate(gt, stamps, o3d_T),
           "ate_all_se3": None if args.no_open3d else ate(gt, stamps, o3d_T)}
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"{args.seq}: {len(frames)} frames (stride {args.stride}) at {seq.out_shape[1]}x{seq.out_shape[0]}, "
          f"device {device}, {time.perf_counter() - t0:.0f} s in all; peak RSS {peak:.0f} MiB")
    print("| run | FPS | vs Open3D | keyframes | lost | backend ms/KF median / p95 / max | first → last half "
          "median | solves (local/global) | iterations | edges (loop) | correspondences | ATE KF Sim3 / all SE3 "
          "(cm) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        b = r["backend_ms"]
        print(f"| {r['run']} | {r['fps']:.1f} | {r['fps_ratio']:.2f}× | {r['keyframes']} | {r['lost']} | "
              f"{b['median']:.0f} / {b['p95']:.0f} / {b['max']:.0f} | {b['first_half_median']:.0f} → "
              f"{b['last_half_median']:.0f} ({b['growth']:.2f}×) | {r['solves']} ({r['local_solves']}/"
              f"{r['global_solves']}) | {r['iterations']} | {r['edges']} ({r['loop_edges']}) | "
              f"{r['correspondences'] / 1e6:.2f} M | {cm(r['ate_kf_sim3'])} / {cm(r['ate_all_se3'])} |")
    print(f"| {o3d['run']} | {o3d['fps']:.1f} | 1.00× | – | – | – | – | – | – | – | – | "
          f"{cm(o3d['ate_kf_sim3'])} (all frames) / {cm(o3d['ate_all_se3'])} |")
    for r in rows:
        parts = ", ".join(f"{k} {v / 1e3:.2f}" for k, v in sorted(r["backend_stage_ms"].items()))
        print(f"backend seconds by part, {r['run']}: {parts}")
    if "sensor, full solve" in runs:
        a, b = rows[0]["ate_kf_sim3"], rows[1]["ate_kf_sim3"]
        if a is not None and b is not None:
            print(f"keyframe Sim3 ATE, schedule / full solve: {a / b:.3f}")
    if args.png:
        plot(args.png, runs, f"{Path(args.seq).name}, stride {args.stride}")
        print(f"plot: {args.png}")
    if args.json:
        out = {"rows": rows, "open3d": o3d, "peak_rss_mib": peak,
               "per_keyframe_ms": {n: r["per_keyframe_ms"] for n, r in runs.items()},
               "solves": {n: r["solves"] for n, r in runs.items()}}
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
