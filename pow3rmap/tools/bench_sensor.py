#!/usr/bin/env python3
"""Benchmark: pow3rmap's sensor front end against Open3D's own dense SLAM, in one process.

Both systems get the same frames at network resolution (read and preprocessed once, before timing),
on the same device. Open3D's baseline is `open3d.t.pipelines.slam.Model` (frame-to-model ICP against
a raycast of its TSDF, plus TSDF integration), with the settings of Open3D's dense-SLAM example.
Prints per-frame median milliseconds, FPS, the FPS ratio, peak resident memory and, when the
sequence has ground truth, both systems' all-frame ATE (Sim3 and SE3 alignment).

    python -m pow3rmap.tools.bench_sensor ../shared/data/tum_fr1_rpy_first30 --stride 2
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time

import numpy as np


from pow3rmap.config import load_config
from pow3rmap.device import open3d_device, resolve_device
from pow3rmap.eval.trajectory import ape
from pow3rmap.io.datasets import open_sequence
from pow3rmap.geometry.lie import rigid_matrices
from pow3rmap.io.trajectory import Trajectory, read_trajectory
from pow3rmap.pipeline import Pipeline


def timed_run(frames, cfg, device) -> tuple[Pipeline, list[float]]:
    """A pipeline fed every frame, and each step's seconds (a background solve still running at the end
    is added to the last frame's)."""
    pipeline = Pipeline(cfg, device)
    times = []
    for frame in frames:
        t0 = time.perf_counter()
        pipeline.step(frame)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    pipeline.finish()
    times[-1] += time.perf_counter() - t0
    return pipeline, times


def run_pow3rmap(frames, cfg, device):
    pipeline, times = timed_run(frames, cfg, device)
    # Final poses: every frame recomposed from its keyframe after the backend's corrections, rigid part.
    poses = rigid_matrices(pipeline.poses())
    backend = pipeline.backend.summary() if pipeline.backend is not None else {}
    return poses, times, {"keyframes": len(pipeline.map), "lost": pipeline.stats.lost_frames,
                          "solves": backend.get("solves", 0), "loop_edges": backend.get("loop_edges", 0),
                          "icp_frames": pipeline.hybrid.summary()["icp_frames"] if pipeline.hybrid is not None else 0,
                          "stage_ms": pipeline.timer.means_ms()}


def run_open3d_slam(frames, device, voxel_size=3.0 / 512, depth_max=3.0, depth_min=0.1, odometry_thr=0.07):
    import open3d as o3d

    dev = open3d_device(device)
    h, w = frames[0].shape
    K = o3d.core.Tensor(frames[0].K, o3d.core.Dtype.Float64)
    T = o3d.core.Tensor(np.eye(4))
    model = o3d.t.pipelines.slam.Model(voxel_size, 16, 40000, T, dev)
    input_frame = o3d.t.pipelines.slam.Frame(h, w, K, dev)
    raycast_frame = o3d.t.pipelines.slam.Frame(h, w, K, dev)
    times, poses = [], []
    depth_scale = 1000.0
    for i, frame in enumerate(frames):
        depth = o3d.t.geometry.Image(o3d.core.Tensor(np.round(frame.depth * depth_scale).astype(np.uint16))).to(dev)
        color = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(frame.rgb))).to(dev)
        t0 = time.perf_counter()
        input_frame.set_data_from_image("depth", depth)
        input_frame.set_data_from_image("color", color)
        if i > 0:
            result = model.track_frame_to_model(input_frame, raycast_frame, depth_scale, depth_max, odometry_thr)
            T = T @ result.transformation
        model.update_frame_pose(i, T)
        model.integrate(input_frame, depth_scale, depth_max, 8.0)
        model.synthesize_model_frame(raycast_frame, depth_scale, depth_min, depth_max, 8.0, False)
        times.append(time.perf_counter() - t0)
        poses.append(T.cpu().numpy())
    return np.stack(poses), times


def ate(gt: Trajectory | None, stamps, poses):
    if gt is None:
        return None
    est = Trajectory.from_matrices(stamps, poses)
    return {align: ape(gt, est, align=align, max_diff=0.02).rmse for align in ("sim3", "se3")}


def load_frames(path: str, cfg, gt_path: str | None):
    """The sequence, its frames read once before timing, their stamps, and the GT (``gt_path`` or its own)."""
    seq = open_sequence(path, format=cfg.data.format, calib=cfg.data.calib, stride=cfg.data.stride,
                        max_frames=cfg.data.max_frames)
    frames = [seq[i] for i in range(len(seq))]
    stamps = np.array([f.timestamp for f in frames])
    gt = read_trajectory(gt_path) if gt_path else None
    if gt is None and seq.has_gt:
        ok = np.all(np.isfinite(seq.gt_poses.reshape(len(seq), -1)), axis=1)
        gt = Trajectory.from_matrices(stamps[ok], seq.gt_poses[ok])
    return seq, frames, stamps, gt


def add_sequence_arguments(p: argparse.ArgumentParser, stride: int = 1) -> None:
    """The options every benchmark takes: SEQ, --stride, --max-frames, --calib, --format, --device, --set."""
    p.add_argument("seq")
    p.add_argument("--stride", type=int, default=stride)
    p.add_argument("--max-frames", type=int)
    p.add_argument("--calib")
    p.add_argument("--format")
    p.add_argument("--device", default="auto")
    p.add_argument("--set", action="append", default=[], help="pow3rmap config overrides (every mode)")


def sequence_flags(args: argparse.Namespace) -> dict:
    """Those options as `load_config` flags."""
    return {"data.stride": args.stride, "data.max_frames": args.max_frames, "data.calib": args.calib,
            "data.format": args.format}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_sequence_arguments(p)
    p.add_argument("--gt", help="reference trajectory (TUM or .log) when the sequence has no GT of its own")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()

    cfg = load_config(overrides=args.set, flags=sequence_flags(args))
    device = resolve_device(args.device)
    seq, frames, stamps, gt = load_frames(args.seq, cfg, args.gt)

    # Warm-up both (first-call allocations, lazy imports), then measure in the same process.
    run_pow3rmap(frames[:2], cfg, device)
    run_open3d_slam(frames[:2], device)
    ours_T, ours_t, ours_info = run_pow3rmap(frames, cfg, device)
    o3d_T, o3d_t, = run_open3d_slam(frames, device)

    def stats(times):
        return {"median_ms": 1e3 * statistics.median(times), "fps": len(times) / sum(times)}

    report = {
        "sequence": args.seq, "frames": len(frames), "stride": args.stride, "image": list(seq.out_shape),
        "device": str(device),
        "pow3rmap_sensor": {**stats(ours_t), **ours_info, "ate": ate(gt, stamps, ours_T)},
        "open3d_slam": {**stats(o3d_t), "ate": ate(gt, stamps, o3d_T)},
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    report["fps_ratio"] = report["pow3rmap_sensor"]["fps"] / report["open3d_slam"]["fps"]
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"{args.seq}: {len(frames)} frames (stride {args.stride}) at {seq.out_shape[1]}x{seq.out_shape[0]}, "
          f"device {device}")
    for name in ("pow3rmap_sensor", "open3d_slam"):
        r = report[name]
        a = r["ate"]
        ate_txt = f"ATE sim3 {a['sim3'] * 100:.2f} cm, se3 {a['se3'] * 100:.2f} cm" if a else "no GT"
        extra = f"  ({r['keyframes']} keyframes, {r['solves']} backend solves, {r['loop_edges']} loop edges)" if "solves" in r else ""
        print(f"  {name:16s} median {r['median_ms']:7.1f} ms/frame  {r['fps']:6.1f} FPS  {ate_txt}{extra}")
    print(f"  FPS ratio pow3rmap / Open3D = {report['fps_ratio']:.2f}; peak RSS {report['peak_rss_mib']:.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
