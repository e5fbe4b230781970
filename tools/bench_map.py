#!/usr/bin/env python3
"""Benchmark: map products — TSDF integration per frame, and geometry evaluation of 200k × 200k points.

TSDF: the frames of a sequence (default: the bundled sample, 40 frames at 512×384) at the poses of
Open3D's reference estimate are fused at 1 cm voxels with pow3rmap's `integrate_tsdf`; the baseline,
in the same process, is Open3D's own VoxelBlockGrid tutorial loop on the same frames (same kernels, so
the ratio is pow3rmap's overhead: confidence masking, Sim(3) handling, conversions). Geometry: our
`evaluate_geometry` (Open3D exact nearest neighbours) on two random 200k-point clouds, against SciPy's
cKDTree doing the same two nearest-neighbour queries. Prints medians, ratios and peak RSS.

    python tools/bench_map.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # run from a checkout without installing

from pow3rmap.eval.geometry import evaluate_geometry  # noqa: E402
from pow3rmap.geometry.lie import open3d_extrinsic  # noqa: E402
from pow3rmap.io.datasets import open_sequence  # noqa: E402
from pow3rmap.io.trajectory import read_open3d_log_matrices  # noqa: E402
from pow3rmap.mapping.store import KEYFRAME, MapSnapshot  # noqa: E402
from pow3rmap.mapping.tsdf import integrate_tsdf  # noqa: E402

SAMPLE = REPO / "pow3rmap" / "data" / "sample_icl_livingroom1"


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
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--points", type=int, default=200_000)
    args = p.parse_args()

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
