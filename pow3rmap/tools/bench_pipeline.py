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

``--modes default,hybrid`` runs only those (no Open3D baseline unless ``open3d`` is listed; `tools/gpu_check.sh`
runs the two-view modes on a machine without Open3D), ``--json FILE`` also writes each mode's numbers and its
mean stage times (exact on the CPU; on CUDA only with ``--set runtime.profile=true``).
"""

from __future__ import annotations

import argparse
import json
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
    p.add_argument("--modes", default="default,hybrid,sensor,open3d",
                   help="comma list of default, hybrid, sensor, open3d (the baseline)")
    p.add_argument("--json", type=Path, help="also write the results here")
    args = p.parse_args()
    wanted = set(args.modes.split(","))
    if not wanted or not wanted <= {"default", "hybrid", "sensor", "open3d"}:
        p.error(f"--modes: a comma list of default, hybrid, sensor, open3d; got {args.modes!r}")

    flags = {**sequence_flags(args), "model.checkpoint": args.checkpoint}
    every = {
        "default": (f"default ({args.model})", [f"model.name={args.model}"]),
        "hybrid": (f"hybrid ({args.model})", [f"model.name={args.model}", "hybrid.enabled=true"]),
        "sensor": ("sensor", ["model.name=sensor"]),
    }
    modes = {name: load_config(overrides=[*args.set, *extra], flags=flags)
             for key, (name, extra) in every.items() if key in wanted}
    device = resolve_device(args.device)
    seq, frames, stamps, gt = load_frames(args.seq, load_config(overrides=args.set, flags=flags), args.gt)

    rows = {}
    for name, mode_cfg in modes.items():
        run_pow3rmap(frames[:3], mode_cfg, device)  # warm-up: lazy imports, first allocations
        poses, times, info = run_pow3rmap(frames, mode_cfg, device)
        rows[name] = (times, info, ate(gt, stamps, poses))
    o3d_fps = None
    if "open3d" in wanted:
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
        ratio = f"{fps / o3d_fps:6.2f}" if o3d_fps else f"{'-':>6s}"
        print(f"  {name:22s} {1e3 * statistics.median(times):9.1f} {fps:6.1f} {ratio} "
              f"{info.get('keyframes', '-')!s:>4s} {info.get('icp_frames', '-')!s:>6s} {sim3:>11s} {se3:>10s}")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"  peak RSS {peak:.0f} MiB")
    if args.json is not None:
        args.json.write_text(json.dumps({
            "sequence": str(args.seq), "frames": len(frames), "stride": args.stride, "device": str(device),
            "peak_rss_mib": peak,
            "modes": {name: {"median_ms": 1e3 * statistics.median(times), "fps": len(times) / sum(times),
                             "ate_se3_m": a["se3"] if a else None, **info}
                      for name, (times, info, a) in rows.items()},
        }, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
