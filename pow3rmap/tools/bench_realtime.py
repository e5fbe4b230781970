#!/usr/bin/env python3
"""Benchmark: can the sensor front end keep up with a live camera? pow3rmap beside Open3D's dense SLAM, one process.

For each stride (default 1 and 2: a 30 Hz camera, and the same camera at 15 Hz) the frames are read once, before
timing, and run through:

- pow3rmap as `pow3rmap run` runs it (its configuration, Open3D on one thread when ``runtime.deterministic``,
  torch on ``runtime.threads``): frame-loop FPS and its ratio to Open3D's, ms per frame by stage (the
  pipeline's own timers, totals over the frames: ``backend`` is what the tracking thread spent on keyframes'
  backend work or handing it over, ``join`` what it waited for that work, ``backend.mode: deferred``), the
  backend's ms per keyframe
  (median, p95: the keyframe work, wherever it ran), and the seconds to write the map products after the loop
  (store, cloud, mesh) with their share of the run's wall time;
- Open3D's ``t.pipelines.slam.Model`` on the same frames (frame-to-model ICP and TSDF integration);
- ``pow3rmap run --realtime`` on the sequence folder: the frames delivered at their time stamps' pace, as a
  camera (or a recording played live) delivers them, so the frames the run could not take in time are dropped
  (summary.json ``dropped_frames``), and its FPS.

Markdown table on stdout, ``--json`` for every number.

    python -m pow3rmap.tools.bench_realtime ../shared/data/7scenes_redkitchen_first500 --strides 1 2
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

from pow3rmap.config import load_config
from pow3rmap.device import deterministic_open3d, resolve_device

from .bench_sensor import load_frames, run_open3d_slam, timed_run


def pow3rmap_run(frames, cfg, device) -> dict:
    """The frames through one pipeline as the runner configures it, then its products written to a temporary
    folder: FPS, stage ms, backend ms per keyframe, output seconds."""
    import torch

    from pow3rmap.runner import write_outputs

    if cfg.runtime.threads is not None:
        torch.set_num_threads(cfg.runtime.threads)
    with deterministic_open3d(cfg.runtime.deterministic):
        pipeline, times = timed_run(frames, cfg, device)
        loop_s = sum(times)
        summary = {"frames": len(frames)}
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            write_outputs(Path(tmp) / "run", cfg, pipeline, summary)
            output_s = time.perf_counter() - t0
    backend = pipeline.backend.summary() if pipeline.backend is not None else {}
    return {
        "frames": len(frames), "fps": len(frames) / loop_s, "loop_s": loop_s, "keyframes": len(pipeline.map),
        "lost": pipeline.stats.lost_frames, "loop_edges": backend.get("loop_edges", 0), "mode": backend.get("mode"),
        "stage_ms": {k: v / len(frames) for k, v in pipeline.timer.totals_ms.items()},  # per frame, all frames
        "keyframe_ms_median": backend.get("keyframe_ms_median"), "keyframe_ms_p95": backend.get("keyframe_ms_p95"),
        "joins_waited": backend.get("joins_waited"), "join_wait_ms": backend.get("join_wait_ms"),
        "output_s": output_s, "output_parts_s": summary.get("output_s", {}),
        "output_share": output_s / (loop_s + output_s),
    }


def realtime_run(path: str, stride: int, max_frames: int | None, sets: list[str]) -> dict:
    """``pow3rmap run --realtime`` on the folder (through the CLI, as a user runs it): dropped frames and FPS."""
    from pow3rmap.cli import main as cli

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        args = ["-q", "run", path, "--stride", str(stride), "--realtime", "--out", str(out), "--no-mesh"]
        if max_frames is not None:
            args += ["--max-frames", str(max_frames)]
        for s in sets:
            args += ["--set", s]
        code = cli(args)
        if code != 0:
            raise SystemExit(f"pow3rmap run --realtime exited with {code}")
        s = json.loads((out / "summary.json").read_text())
    offered = s["frames"] + s["dropped_frames"]
    return {"dropped": s["dropped_frames"], "offered": offered, "dropped_share": s["dropped_frames"] / offered,
            "fps": s["fps"]}


def table(rows: list[dict]) -> str:
    stages = ("predict", "track", "map", "backend", "join")
    head = ("| stride | FPS | Open3D FPS | ratio | KF | ms/frame " + " / ".join(stages)
            + " | backend ms/KF median / p95 | output s (share) | --realtime dropped |")
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        p, rt = r["pow3rmap"], r["realtime"]
        ms = " / ".join(f"{p['stage_ms'].get(s, 0.0):.1f}" for s in stages)
        kf = ("–" if p["keyframe_ms_median"] is None else
              f"{p['keyframe_ms_median']:.0f} / {p['keyframe_ms_p95']:.0f}")
        lines.append(f"| {r['stride']} | {p['fps']:.1f} | {r['open3d_fps']:.1f} | {p['fps'] / r['open3d_fps']:.2f}× | "
                     f"{p['keyframes']} | {ms} | {kf} | {p['output_s']:.1f} ({100 * p['output_share']:.0f} %) | "
                     f"{rt['dropped']} of {rt['offered']} ({100 * rt['dropped_share']:.1f} %) |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("seq")
    p.add_argument("--strides", type=int, nargs="+", default=[1, 2])
    p.add_argument("--max-frames", type=int)
    p.add_argument("--device", default="auto")
    p.add_argument("--set", action="append", default=[], help="pow3rmap config overrides")
    p.add_argument("--no-realtime", action="store_true", help="skip the --realtime runs")
    p.add_argument("--json", help="write every number to this file")
    args = p.parse_args(argv)
    device = resolve_device(args.device)
    rows = []
    for stride in args.strides:
        cfg = load_config(None, args.set, flags={"data.stride": stride, "data.max_frames": args.max_frames})
        _, frames, _, _ = load_frames(args.seq, cfg, None)
        _, o3d_times = run_open3d_slam(frames, device)
        row = {"stride": stride, "open3d_fps": len(frames) / sum(o3d_times),
               "pow3rmap": pow3rmap_run(frames, cfg, device)}
        row["realtime"] = ({"dropped": 0, "offered": 0, "dropped_share": 0.0, "fps": None} if args.no_realtime
                           else realtime_run(args.seq, stride, args.max_frames, args.set))
        rows.append(row)
        print(f"stride {stride} done", file=sys.stderr, flush=True)
    print(table(rows))
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\npeak RSS {peak:.0f} MiB; device {device}")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "peak_rss_mib": peak}, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
