#!/usr/bin/env python3
"""Benchmark: the sensor front end's tracking at several frame rates, beside Open3D's dense SLAM, one process.

For each stride (default 1, 2, 8 and 16: 30 Hz down to 1.9 Hz) the frames are read once, before timing, and
run through:

- ``default``: pow3rmap's sensor front end as configured (feature check on suspect frames);
- ``ICP only``: the same with ``feature_pose.when=never`` (ICP from the motion prior and the last pose, no
  feature check: the front end before the check), the baseline the check is measured against;
- every ``--variant NAME KEY=VALUE[,KEY=VALUE]`` given (for example ``--variant "local model"
  icp.target=local_model`` or ``--variant "check always" feature_pose.when=always``);
- Open3D's ``t.pipelines.slam.Model`` (frame-to-model ICP against a raycast of its TSDF).

Per run: frames, FPS and its ratio to Open3D's, lost frames, relocalisations, loop edges of candidates,
what the feature check did (checks, ICP restarts from the feature pose, frames rejected, not enough support),
and ATE (keyframes Sim3, all frames SE3, final poses). Markdown table on stdout, ``--json`` for every number.

    python -m pow3rmap.tools.bench_tracking ../shared/data/7scenes_redkitchen_first500 --strides 1 2 8 16

``--stress`` runs the stress cases of `pow3rmap.eval.stress` instead (the kitchen in flat grey at strides 1, 8
and 16, its 40 frames of fastest rotation at strides 2 and 4, an 8-frame gap inside them, and ``--icl`` clean
ICL-NUIM frames scored against Open3D's reconstruction of them), each beside Open3D's dense SLAM: lost frames,
frames more than 5 cm off, loop edges, relocalisations, keyframes, SE3 ATE of the posed frames, FPS. With
``--stress`` the kitchen also gives its far-depth case (depth nearer than 2 m removed, on the longest window that
keeps enough beyond it) and its drift pair (every frame and every 4th: the ATE ratio of the two); ``--fr1``
adds TUM fr1/rpy's first 120 frames at strides 1 and 4 (the ATE of its far-depth frames in a column of its own),
``--cabinet`` TUM fr3/cabinet's 58 keyframes. A case whose path is not given is left out.

    python -m pow3rmap.tools.bench_tracking ../shared/data/7scenes_redkitchen_first500 --stress \
        --icl ../shared/data/icl_nuim_livingroom1_clean_first100 \
        --fr1 ../shared/data/tum_fr1_rpy_first120 --cabinet ../shared/data/tum_fr3_cabinet_58kf
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

from pow3rmap.config import load_config
from pow3rmap.config.presets import PRESET_DIR
from pow3rmap.device import resolve_device

from .bench_long import ate, cm, kf_ate, run, warm_up_solver
from .bench_sensor import load_frames, run_open3d_slam


def row(stride: int, name: str, r: dict, gt, o3d_fps: float) -> dict:
    s = r["summary"]
    fps = len(r["times"]) / sum(r["times"])
    return {
        "stride": stride, "run": name, "frames": len(r["times"]), "fps": fps, "fps_ratio": fps / o3d_fps,
        "keyframes": r["keyframes"], "lost": r["lost"], "relocalisations": r["relocalisations"],
        "loop_edges": s.get("loop_edges", 0), "loop_candidates": s.get("loop_candidates", 0),
        "tracking": r["tracking"],
        "ate_kf_sim3": kf_ate(gt, r["kf_stamps"], r["kf_poses"]), "ate_all_se3": ate(gt, r["stamps"], r["poses"]),
    }


def stress_cases(kitchen: str, icl: str | None, fr1: str | None = None, cabinet: str | None = None) -> list:
    """The stress cases of `pow3rmap.eval.stress` built from the kitchen (and ICL-NUIM, TUM fr1/rpy's first 120
    frames and TUM fr3/cabinet's 58 keyframes, each when given)."""
    from pow3rmap.eval import stress
    from pow3rmap.io.datasets import open_sequence

    seq = open_sequence(kitchen)
    cases = [stress.grey_case(seq, s) for s in (1, 8, 16)]
    cases += [stress.fastest_case(seq, s) for s in (2, 4)] + [stress.gap_case(seq, gap=8)]
    cases.append(stress.far_depth_case(seq))
    cases += stress.stride_cases(stress.clip_case(seq, "kitchen", "as recorded"))
    if icl:
        calib = PRESET_DIR / "calib" / "augmented_icl_nuim.yaml"
        cases.append(stress.icl_case(icl, calib))
    if fr1:
        cases += stress.stride_cases(stress.far_frames_case(open_sequence(fr1), "fr1/rpy 120"))
    if cabinet:
        cases.append(stress.clip_case(open_sequence(cabinet), "cabinet 58 kf", "1.5 Hz, no texture, a loop"))
    return cases


def run_stress(cases, sets: list[str], device, with_open3d: bool) -> list[dict]:
    """Each case through pow3rmap (one Open3D thread, as `pow3rmap run`) and Open3D's dense SLAM."""
    from pow3rmap.device import deterministic_open3d
    from pow3rmap.eval import stress
    from pow3rmap.geometry.lie import rigid_matrices

    rows = []
    for case in cases:
        with deterministic_open3d(True):
            r = run(case.frames, load_config(overrides=sets), device)
        posed = [i for i, mark in enumerate(r["marks"]) if not mark]  # what trajectory.txt writes as posed
        sc = stress.score(case, case.stamps[posed], [r["poses"][i] for i in posed])
        rows.append(score_row(case, "pow3rmap", sc, r["times"]) | {
            "lost": r["lost"], "loop_edges": r["summary"].get("loop_edges", 0), "keyframes": r["keyframes"],
            "relocalisations": r["relocalisations"], "tracking": r["tracking"]})
        if with_open3d:
            try:
                T, times = run_open3d_slam(case.frames, device)
            except RuntimeError as error:
                # Its frame-to-model ICP stops the whole run on a singular system; not every time on the same
                # frames (once in three runs of fr1/rpy at stride 4), so it is a row, not the end of the bench.
                nan = float("nan")
                failed = stress.CaseScore(len(case.frames), 0, nan, 0, nan, nan if case.focus else None)
                rows.append(score_row(case, "Open3D dense SLAM", failed, [nan]) | {"failed": str(error).strip()})
                continue
            so = stress.score(case, case.stamps, list(rigid_matrices(list(T))))
            rows.append(score_row(case, "Open3D dense SLAM", so, times))
    return with_stride_ratios(rows)


def score_row(case, run_name: str, sc, times: list[float]) -> dict:
    """The numbers every system's row of a case has (`pow3rmap.eval.stress.CaseScore`; metres, FPS)."""
    return {"case": case.name, "what": case.what, "run": run_name, "frames": sc.frames, "off": sc.off,
            "ate_se3": sc.ate_se3, "worst": sc.worst, "focus_ate": sc.focus_ate, "focus_posed": sc.focus_posed,
            "group": case.group, "stride": case.stride, "fps": len(times) / sum(times)}


def with_stride_ratios(rows: list[dict]) -> list[dict]:
    """Each row of a stride pair (`pow3rmap.eval.stress.stride_cases`) but its coarsest gets ``stride_ratio``:
    its SE3 ATE over the same system's at the pair's coarsest stride (``coarse_stride``); the issue's goal is
    stride 1 no worse than 1.2x stride 4."""
    coarse: dict[tuple[str, str], dict] = {}
    for r in rows:
        key = (r["group"], r["run"])
        if r["group"] and (key not in coarse or r["stride"] > coarse[key]["stride"]):
            coarse[key] = r
    for r in rows:
        c = coarse.get((r["group"], r["run"]))
        if c is not None and c is not r:
            ratio = r["ate_se3"] / c["ate_se3"] if c["ate_se3"] > 0 else float("nan")  # NaN: no coarse ATE
            r["stride_ratio"], r["coarse_stride"] = ratio, c["stride"]
    return rows


def print_stress(rows: list[dict]) -> None:
    """Markdown table of `run_stress`'s rows: ``far frames`` is the ATE of a case's focus frames (their count),
    ``÷ coarse stride`` a stride pair's ATE ratio (the coarse stride named), ``–`` where a row has none; a run
    that failed says why in place of its numbers."""
    print("| case | run | frames | lost | > 5 cm off | loop edges | relocalised | keyframes | SE3 ATE (cm) | "
          "worst (cm) | far frames ATE (cm) | ATE ÷ coarse stride's | FPS |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ours = r["run"] == "pow3rmap"
        mine = [r.get(k, "–") if ours else "–" for k in ("lost", "loop_edges", "relocalisations", "keyframes")]
        far = "–" if r.get("focus_ate") is None else f"{cm(r['focus_ate'])} ({r['focus_posed']})"
        ratio = f"{r['stride_ratio']:.2f} (stride {r['coarse_stride']})" if "stride_ratio" in r else "–"
        if "failed" in r:
            print(f"| {r['case']} | {r['run']} | {r['frames']} | failed: {r['failed'].splitlines()[0][-80:]} |")
            continue
        print(f"| {r['case']} | {r['run']} | {r['frames']} | {mine[0]} | {r['off']} | {mine[1]} | {mine[2]} | "
              f"{mine[3]} | {cm(r['ate_se3'])} | {cm(r['worst'])} | {far} | {ratio} | {r['fps']:.1f} |")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("seq")
    p.add_argument("--strides", type=int, nargs="+", default=[1, 2, 8, 16])
    p.add_argument("--max-frames", type=int)
    p.add_argument("--device", default="auto")
    p.add_argument("--set", action="append", default=[], help="pow3rmap config override for every run")
    p.add_argument("--variant", nargs=2, action="append", default=[], metavar=("NAME", "KEY=VALUE[,KEY=VALUE]"),
                   help="one more run per stride with these overrides")
    p.add_argument("--no-open3d", action="store_true")
    p.add_argument("--json", help="write every number to this file")
    p.add_argument("--stress", action="store_true", help="run the stress cases built from SEQ (the kitchen)")
    p.add_argument("--icl", help="with --stress: the clean ICL-NUIM frames as one more case")
    p.add_argument("--fr1", help="with --stress: TUM fr1/rpy's first 120 frames (far depth, drift pair)")
    p.add_argument("--cabinet", help="with --stress: TUM fr3/cabinet's 58 keyframes (no texture, 1.5 Hz, a loop)")
    args = p.parse_args(argv)

    device = resolve_device(args.device)
    if args.stress:
        warm_up_solver(device)
        cases = stress_cases(args.seq, args.icl, args.fr1, args.cabinet)
        rows = run_stress(cases, args.set, device, not args.no_open3d)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"{args.seq}, device {device}; peak RSS {peak:.0f} MiB")
        print_stress(rows)
        if args.json:
            Path(args.json).write_text(json.dumps({"rows": rows, "peak_rss_mib": peak}, indent=2) + "\n",
                                       encoding="utf-8")
        return 0
    variants = [("default", []), ("ICP only", ["feature_pose.when=never"])]
    variants += [(name, sets.split(",")) for name, sets in args.variant]
    rows = []
    t0 = time.perf_counter()
    for stride in args.strides:
        flags = {"data.stride": stride, "data.max_frames": args.max_frames}
        cfg = load_config(overrides=args.set, flags=flags)
        seq, frames, stamps, gt = load_frames(args.seq, cfg, None)
        if stride == args.strides[0]:  # warm-up (lazy imports, first allocations) of every system
            run(frames[:3], cfg, device)
            run_open3d_slam(frames[:3], device)
            warm_up_solver(device)
        o3d_fps = float("nan")
        if not args.no_open3d:
            o3d_T, o3d_t = run_open3d_slam(frames, device)
            o3d_fps = len(o3d_t) / sum(o3d_t)
        for name, sets in variants:
            r = run(frames, load_config(overrides=[*args.set, *sets], flags=flags), device)
            rows.append(row(stride, name, r, gt, o3d_fps))
        if not args.no_open3d:
            rows.append({"stride": stride, "run": "Open3D dense SLAM", "frames": len(o3d_t), "fps": o3d_fps,
                         "fps_ratio": 1.0, "ate_all_sim3": kf_ate(gt, stamps, o3d_T),
                         "ate_all_se3": ate(gt, stamps, o3d_T)})
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"{args.seq}, device {device}, {time.perf_counter() - t0:.0f} s in all; peak RSS {peak:.0f} MiB")
    print("| stride | run | frames | FPS | vs Open3D | lost | relocalised | loop edges / candidates | feature checks "
          "(restarted / rejected / no support) | ATE KF Sim3 / all SE3 (cm) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if r["run"] == "Open3D dense SLAM":
            print(f"| {r['stride']} | {r['run']} | {r['frames']} | {r['fps']:.1f} | 1.00× | – | – | – | – | "
                  f"{cm(r['ate_all_sim3'])} (all frames) / {cm(r['ate_all_se3'])} |")
            continue
        t = r["tracking"]
        checks = (f"{t.get('feature_checks', 0)} ({t.get('restarted', 0)} / {t.get('rejected', 0)} / "
                  f"{t.get('not_enough_support', 0)})")
        print(f"| {r['stride']} | {r['run']} | {r['frames']} | {r['fps']:.1f} | {r['fps_ratio']:.2f}× | {r['lost']} | "
              f"{r['relocalisations']} | {r['loop_edges']} / {r['loop_candidates']} | {checks} | "
              f"{cm(r['ate_kf_sim3'])} / {cm(r['ate_all_se3'])} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "peak_rss_mib": peak}, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
