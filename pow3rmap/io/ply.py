"""Point cloud files through Open3D's tensor I/O (binary PLY: x y z float32, red green blue uint8)."""

from __future__ import annotations

import os
import tempfile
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
        # Open3D's voxel hash map returns the voxels in no fixed order; sort them so that the same map
        # always gives the same file, byte for byte.
        pos = pcd.point.positions.numpy()
        order = np.lexsort((pos[:, 2], pos[:, 1], pos[:, 0]))
        pcd = pcd.select_by_index(o3d.core.Tensor(order.astype(np.int64)))
    path = Path(path)
    # Written beside the target and renamed, so a reader never sees half a file.
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".ply", dir=path.parent)
    os.close(fd)
    try:
        if not o3d.t.io.write_point_cloud(tmp, pcd, write_ascii=False, compressed=False):
            raise OSError(f"{path}: Open3D could not write the point cloud")
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; a map is meant to be shared
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return int(pcd.point.positions.shape[0])
