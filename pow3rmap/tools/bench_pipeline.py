#!/usr/bin/env python3
"""Benchmark: the whole pipeline in default, hybrid and sensor modes beside Open3D's dense SLAM, one process.

The same frames (read and preprocessed once, before timing) go through pow3rmap three times: the two-view
front end in the default mode and in hybrid mode (alternate frames by ICP), and the sensor front end; then
through Open3D's `t.pipelines.slam.Model` (frame-to-model ICP + TSDF, its dense-SLAM example settings) as
the baseline. The two-view modes use ``--model`` (pow3r with ``--checkpoint``; default ``oracle``, exact
passes from the sequence's GT, which times the estimator without the network). Per mode: median
ms/frame, FPS (frames over total time, backend included), keyframes, ICP frames, ATE (all frames, Sim3
and SE3, final poses), and the FPS ratio against Open3D.

    python -m pow3rmap.tools.bench_pipeline ../shared/data/tum_fr1_rpy_first30 --stride 2 [--model pow3r --checkpoint PTH]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
from pathlib import Path

from pow3rmap.config import load_config
from pow3rmap.device import resolve_device

from .bench_sensor import (add_sequence_arguments, ate, load_frames, run_open3d_slam,
                          run_pow3rmap, sequence_flags)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_sequence_arguments(p, stride=2)
    p.add_argument("--model", choices=("oracle", "pow3r"), default="oracle", help="two-view front end")
    p.add_argument("--checkpoint")
    p.add_argument("--gt", help="reference trajectory when the sequence has no GT of its own")
    args = p.parse_args()

    flags = {**sequence_flags(args), "model.checkpoint": args.checkpoint}
    modes = {
        f"default ({args.model})": load_config(overrides=[*args.set, f"model.name={args.model}"], flags=flags),
        f"hybrid ({args.model})": load_config(overrides=[*args.set, f"model.name={args.model}", "hybrid.enabled=true"],
                                              flags=flags),
        "sensor": load_config(overrides=[*args.set, "model.name=sensor"], flags=flags),
    }
    device = resolve_device(args.device)
    seq, frames, stamps, gt = load_frames(args.seq, modes["sensor"], args.gt)

    rows = {}
    for name, mode_cfg in modes.items():
        run_pow3rmap(frames[:3], mode_cfg, device)  # warm-up: lazy imports, first allocations
        poses, times, info = run_pow3rmap(frames, mode_cfg, device)
        rows[name] = (times, info, ate(gt, stamps, poses))
    run_open3d_slam(frames[:3], device)
    o3d_poses, o3d_times = run_open3d_slam(frames, device)
    rows["Open3D dense SLAM"] = (o3d_times, {}, ate(gt, stamps, o3d_poses))

    o3d_fps = len(o3d_times) / sum(o3d_times)
    print(f"{args.seq}: {len(frames)} frames (stride {args.stride}) at {seq.out_shape[1]}x{seq.out_shape[0]}, "
          f"device {device}")
    print(f"  {'mode':22s} {'median ms':>9s} {'FPS':>6s} {'vs O3D':>6s} {'KF':>4s} {'ICP fr':>6s} "
          f"{'ATE sim3 cm':>11s} {'ATE se3 cm':>10s}")
    for name, (times, info, a) in rows.items():
        fps = len(times) / sum(times)
        sim3 = f"{a['sim3'] * 100:.2f}" if a else "-"
        se3 = f"{a['se3'] * 100:.2f}" if a else "-"
        print(f"  {name:22s} {1e3 * statistics.median(times):9.1f} {fps:6.1f} {fps / o3d_fps:6.2f} "
              f"{info.get('keyframes', '-')!s:>4s} {info.get('icp_frames', '-')!s:>6s} {sim3:>11s} {se3:>10s}")
    print(f"  peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
