#!/usr/bin/env python3
"""Benchmark: the map products — their quality against a GT-depth reference, their cost, and Open3D's map.

Part 1, quality and cost (``--maps``, default on): for each sequence, ``pow3rmap run`` with the default
configuration (sensor front end, deterministic), then the paper's reference cloud (the depth of every 20th
frame at its ground-truth pose) and accuracy / completion / Chamfer of ``pointcloud.ply`` (raw union),
``mesh.ply`` (TSDF vertices) and ``surface.ply`` after the rigid (se3) alignment of the all-frame trajectory,
and after that alignment refined by ICP (``eval geometry --refine``, Tanks and Temples' protocol). The
baseline, in the same process on the same frames, is Open3D's dense SLAM (``t.pipelines.slam.Model``, its
example's settings) and its TSDF point cloud, scored the same way. Also the share of the run's wall time
spent on the map products (summary.json ``output_s``).

Sequences: the shared ICL living room (first 100 clean frames; its ground truth covers frames 0-4 only, so
Open3D's reconstruction-system estimate shipped with it, 1-2 mm from GT, stands in as the poses of the
reference) and the shared 7-Scenes kitchen (500 frames, KinectFusion poses).

Part 2, kernels: TSDF integration per frame against Open3D's tutorial loop, and geometry evaluation of
200k × 200k points against SciPy's cKDTree.

    python -m pow3rmap.tools.bench_map [--only icl,kitchen] [--no-kernels] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]  # the checkout (../shared beside it)

from pow3rmap.config.presets import PRESET_DIR
from pow3rmap.eval.geometry import evaluate_geometry
from pow3rmap.geometry.lie import open3d_extrinsic
from pow3rmap.geometry.umeyama import rotation_angle_deg
from pow3rmap.io.datasets import open_sequence
from pow3rmap.io.trajectory import read_open3d_log_matrices
from pow3rmap.mapping.store import KEYFRAME, MapSnapshot
from pow3rmap.mapping.tsdf import integrate_tsdf

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample_icl_livingroom1"
SHARED = REPO.parent / "shared" / "data"
ICL = SHARED / "icl_nuim_livingroom1_clean_first100"
KITCHEN = SHARED / "7scenes_redkitchen_first500"


def icl_with_poses(tmp: Path) -> Path:
    """The ICL clip as a folder whose trajectory.log is Open3D's estimate for its 100 frames (pseudo-GT)."""
    seq = tmp / "icl_livingroom1_first100"
    seq.mkdir()
    for name in ("image", "depth"):
        (seq / name).symlink_to(ICL / name)
    lines = (ICL / "trajectory_open3d_estimated_211.log").read_text().splitlines()
    (seq / "trajectory.log").write_text("\n".join(lines[:500]) + "\n")
    (seq / "calibration.yaml").write_text((PRESET_DIR / "calib" / "augmented_icl_nuim.yaml").read_text())
    return seq


def open3d_dense_slam(frames, out: Path, voxel=3.0 / 512, depth_max=3.0, weight_threshold=3.0) -> tuple[Path, Path, float]:
    """Open3D's dense SLAM example on ``frames`` (threads as Open3D likes): its trajectory (TUM) and TSDF cloud."""
    import open3d as o3d

    from pow3rmap.io.trajectory import Trajectory, write_tum

    dev = o3d.core.Device("CPU:0")
    h, w = frames[0].depth.shape
    K = o3d.core.Tensor(frames[0].K, o3d.core.Dtype.Float64)
    T = o3d.core.Tensor(np.eye(4))
    model = o3d.t.pipelines.slam.Model(voxel, 16, 40000, T, dev)
    inp, ray = o3d.t.pipelines.slam.Frame(h, w, K, dev), o3d.t.pipelines.slam.Frame(h, w, K, dev)
    poses = []
    t0 = time.perf_counter()
    for i, f in enumerate(frames):
        inp.set_data_from_image("depth", o3d.t.geometry.Image(o3d.core.Tensor(np.round(f.depth * 1000).astype(np.uint16))))
        inp.set_data_from_image("color", o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(f.rgb))))
        if i > 0:
            T = T @ model.track_frame_to_model(inp, ray, 1000.0, depth_max, 0.07).transformation
        model.update_frame_pose(i, T)
        model.integrate(inp, 1000.0, depth_max, 8.0)
        model.synthesize_model_frame(ray, 1000.0, 0.1, depth_max, 8.0, False)
        poses.append(T.cpu().numpy())
    seconds = time.perf_counter() - t0
    traj, cloud = out / "open3d_trajectory.txt", out / "open3d_cloud.ply"
    write_tum(traj, Trajectory.from_matrices(np.array([f.timestamp for f in frames]), np.stack(poses)))
    pcd = model.voxel_grid.extract_point_cloud(weight_threshold, -1)
    o3d.t.io.write_point_cloud(str(cloud), o3d.t.geometry.PointCloud(pcd.point.positions))
    return traj, cloud, seconds


def score(cloud: Path, traj: Path, gt, ref) -> dict:
    """Accuracy, completion, Chamfer (cm) after the se3 trajectory alignment, and after its ICP refinement."""
    from pow3rmap.eval.geometry import align_points, read_cloud, refine_alignment
    from pow3rmap.eval.trajectory import ape
    from pow3rmap.io.trajectory import read_trajectory

    points, _ = read_cloud(cloud)
    a = ape(gt, read_trajectory(traj), align="se3", max_diff=0.02)
    aligned = align_points(points, a)
    refined, T = refine_alignment(aligned, ref)
    out = {"points": len(points), "ate_cm": a.rmse * 100,
           "refine_deg": rotation_angle_deg(T)}
    for name, P in (("se3", aligned), ("refined", refined)):
        r = evaluate_geometry(P, ref)
        out[name] = {"accuracy": r.accuracy * 100, "completion": r.completion * 100, "chamfer": r.chamfer * 100}
    return out


def bench_maps(name: str, seq_path: Path, tmp: Path) -> None:
    from pow3rmap.config import load_config
    from pow3rmap.eval.geometry import build_reference
    from pow3rmap.io.trajectory import Trajectory
    from pow3rmap.runner import run_sequence

    out = tmp / name
    t0 = time.perf_counter()
    report = run_sequence(load_config(None), str(seq_path), str(out))
    assert not report.interrupted and report.mesh_error is None
    total = time.perf_counter() - t0
    summary = json.loads((out / "summary.json").read_text())
    seq = open_sequence(seq_path)
    ok = np.all(np.isfinite(seq.gt_poses.reshape(len(seq), -1)), axis=1)
    gt = Trajectory.from_matrices(seq.stamps[ok], seq.gt_poses[ok])
    ref, _ = build_reference(seq, every=20)
    frames = [seq[i] for i in range(len(seq))]
    o3d_traj, o3d_cloud, o3d_s = open3d_dense_slam(frames, out)
    products = sum(summary["output_s"].values())
    print(f"\n{name}: {summary['frames']} frames, {summary['keyframes']} keyframes, "
          f"{summary['map_points']} raw-union points; run {summary['wall_s']:.1f} s tracking + "
          f"{products:.1f} s map products ({', '.join(f'{k} {v:.2f} s' for k, v in summary['output_s'].items())}) = "
          f"{100 * products / (summary['wall_s'] + products):.0f} % of tracking + products; whole command {total:.1f} s; "
          f"Open3D dense SLAM {o3d_s:.1f} s")
    print(f"  {'map':<28s} {'points':>9s} {'ATE':>6s} | se3: {'acc':>5s} {'comp':>5s} {'Chamfer':>7s} | refined "
          f"({'deg':>4s}): {'acc':>5s} {'comp':>5s} {'Chamfer':>7s}  (cm)")
    for label, cloud, traj in (("pow3rmap pointcloud.ply", out / "pointcloud.ply", out / "trajectory.txt"),
                               ("pow3rmap mesh.ply vertices", out / "mesh.ply", out / "trajectory.txt"),
                               ("pow3rmap surface.ply", out / "surface.ply", out / "trajectory.txt"),
                               ("Open3D dense SLAM (TSDF)", o3d_cloud, o3d_traj)):
        r = score(cloud, traj, gt, ref)
        a, b = r["se3"], r["refined"]
        print(f"  {label:<28s} {r['points']:>9d} {r['ate_cm']:6.2f} | se3: {a['accuracy']:5.2f} {a['completion']:5.2f} "
              f"{a['chamfer']:7.2f} | refined ({r['refine_deg']:4.1f}): {b['accuracy']:5.2f} {b['completion']:5.2f} "
              f"{b['chamfer']:7.2f}", flush=True)


def snapshot_of(seq, poses) -> MapSnapshot:
    frames = [seq[i] for i in range(len(seq))]
    n = len(frames)
    return MapSnapshot(
        T_WC=np.stack(poses[:n]), K=np.stack([f.K for f in frames]), depth=np.stack([f.depth for f in frames]),
        conf=np.stack([(f.depth > 0).astype(np.float32) for f in frames]), rgb=np.stack([f.rgb for f in frames]),
        frame_index=np.arange(n), timestamp=np.array([f.timestamp for f in frames]),
        kind=np.full(n, KEYFRAME, np.int8), parent=np.full(n, -1), T_parent=np.stack([np.eye(4)] * n))


def tutorial_tsdf(snap: MapSnapshot, voxel: float, trunc_voxels: float):
    """Open3D's own VoxelBlockGrid integration loop (its tutorial's), on uint16 millimetre depth."""
    import open3d as o3d

    dev = o3d.core.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(("tsdf", "weight", "color"), (o3d.core.float32,) * 3, ((1), (1), (3)),
                                        voxel, 16, 4000, dev)
    for T, K, z, rgb in zip(snap.T_WC, snap.K, snap.depth, snap.rgb):
        depth = o3d.t.geometry.Image(o3d.core.Tensor(np.round(z * 1000.0).astype(np.uint16)))
        color = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(rgb)))  # uint16 depth pairs with uint8
        intr = o3d.core.Tensor(K, o3d.core.float64)
        extr = o3d.core.Tensor(open3d_extrinsic(T), o3d.core.float64)
        coords = vbg.compute_unique_block_coordinates(depth, intr, extr, 1000.0, 4.0, trunc_voxels)
        vbg.integrate(coords, depth, color, intr, extr, 1000.0, 4.0, trunc_voxels)
    return vbg


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--points", type=int, default=200_000)
    p.add_argument("--only", default="icl,kitchen", help="comma-separated: icl, kitchen (default both)")
    p.add_argument("--no-maps", action="store_true", help="skip part 1 (runs, quality, Open3D)")
    p.add_argument("--no-kernels", action="store_true", help="skip part 2 (TSDF and evaluation kernels)")
    args = p.parse_args()

    print(f"machine: {os.cpu_count()} CPU cores")
    if not args.no_maps:
        with tempfile.TemporaryDirectory() as tmp:
            tmp = Path(tmp)
            wanted = set(args.only.split(","))
            if "icl" in wanted and ICL.is_dir():
                bench_maps("icl", icl_with_poses(tmp), tmp)
            if "kitchen" in wanted and KITCHEN.is_dir():
                bench_maps("kitchen", KITCHEN, tmp)
    if args.no_kernels:
        return 0
    seq = open_sequence(SAMPLE)
    _, poses = read_open3d_log_matrices(SAMPLE / "reference_open3d_estimate.log")
    snap = snapshot_of(seq, list(poses))
    n = len(snap)
    ours, base = [], []
    integrate_tsdf(snap, voxel_size=0.01, block_count=4000)  # warm-up
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        integrate_tsdf(snap, voxel_size=0.01, block_count=4000)
        t1 = time.perf_counter()
        tutorial_tsdf(snap, 0.01, 4.0)
        t2 = time.perf_counter()
        ours.append((t1 - t0) / n * 1e3)
        base.append((t2 - t1) / n * 1e3)
    print(f"TSDF, {n} frames at {snap.depth.shape[2]}x{snap.depth.shape[1]}, voxel 1 cm, CPU:")
    print(f"  pow3rmap integrate_tsdf (tensor VoxelBlockGrid)  median {statistics.median(ours):6.1f} ms/frame")
    print(f"  Open3D's tutorial loop, same kernels (baseline) median {statistics.median(base):6.1f} ms/frame")
    print(f"  ratio baseline / pow3rmap = {statistics.median(base) / statistics.median(ours):.2f}")

    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    est, ref = rng.uniform(0, 5, (args.points, 3)), rng.uniform(0, 5, (args.points, 3))
    evaluate_geometry(est[:1000], ref[:1000])  # warm-up
    ours, base = [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        evaluate_geometry(est, ref, samples=args.points)
        t1 = time.perf_counter()
        cKDTree(ref).query(est, k=1)
        cKDTree(est).query(ref, k=1)
        t2 = time.perf_counter()
        ours.append(t1 - t0)
        base.append(t2 - t1)
    print(f"Geometry evaluation, {args.points} x {args.points} points:")
    print(f"  pow3rmap evaluate_geometry (Open3D NNS)  median {statistics.median(ours):6.2f} s")
    print(f"  SciPy cKDTree, both directions (baseline) median {statistics.median(base):6.2f} s")
    print(f"  ratio baseline / pow3rmap = {statistics.median(base) / statistics.median(ours):.2f}")
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
