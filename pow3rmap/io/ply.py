"""Point cloud files through Open3D's tensor I/O (binary PLY: x y z float32, red green blue uint8)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_point_cloud(path: str | Path, points: np.ndarray, colours: np.ndarray, voxel_size: float = 0.0) -> int:
    """Write a coloured cloud, optionally voxel down-sampled; returns the number of points written.

    Args:
        points: (N, 3) float32 metres. colours: (N, 3) uint8.
        voxel_size: metres; 0 keeps every point.
    """
    import open3d as o3d

    if points.ndim != 2 or points.shape[1] != 3 or colours.shape != points.shape:
        raise ValueError(f"expected points and colours of shape (N, 3), got {points.shape} and {colours.shape}")
    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32)))
    pcd.point.colors = o3d.core.Tensor(np.ascontiguousarray(colours, dtype=np.float32) / 255.0)
    if voxel_size > 0 and len(points):
        pcd = pcd.voxel_down_sample(voxel_size)
    if not o3d.t.io.write_point_cloud(str(path), pcd, write_ascii=False, compressed=False):
        raise OSError(f"{path}: Open3D could not write the point cloud")
    return int(pcd.point.positions.shape[0])
