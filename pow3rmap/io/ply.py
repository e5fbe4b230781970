"""Point cloud files through Open3D's tensor I/O (binary PLY: x y z float32, red green blue uint8)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_path


def write_point_cloud(path: str | Path, points: np.ndarray, colours: np.ndarray | None,
                      voxel_size: float = 0.0) -> int:
    """Write a (coloured) cloud atomically, optionally voxel down-sampled; returns the number of points written.

    Args:
        points: (N, 3) float32 metres. colours: (N, 3) uint8, or None for an uncoloured cloud.
        voxel_size: metres; 0 keeps every point.
    """
    import open3d as o3d

    if points.ndim != 2 or points.shape[1] != 3 or (colours is not None and colours.shape != points.shape):
        shape = None if colours is None else colours.shape
        raise ValueError(f"expected points and colours of shape (N, 3), got {points.shape} and {shape}")
    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32)))
    if colours is not None:  # float while voxels average them
        pcd.point.colors = o3d.core.Tensor(np.ascontiguousarray(colours, dtype=np.float32) / 255.0)
    if voxel_size > 0 and len(points):
        pcd = pcd.voxel_down_sample(voxel_size)
        # Open3D's voxel hash map returns the voxels in no fixed order; sort them so that the same map
        # always gives the same file, byte for byte.
        pos = pcd.point.positions.numpy()
        order = np.lexsort((pos[:, 2], pos[:, 1], pos[:, 0]))
        pcd = pcd.select_by_index(o3d.core.Tensor(order.astype(np.int64)))
    if colours is not None:
        # Stored as uchar 0-255: the tensor writer keeps the attribute's dtype, and float colours (0-1) read as
        # black through the legacy open3d.io reader, which divides float colours by 255 again.
        rgb = np.clip(np.rint(pcd.point.colors.numpy() * 255.0), 0, 255).astype(np.uint8)
        pcd.point.colors = o3d.core.Tensor(rgb)
    with atomic_path(path, suffix=".ply") as tmp:
        if not o3d.t.io.write_point_cloud(tmp, pcd, write_ascii=False, compressed=False):
            raise OSError(f"{path}: Open3D could not write the point cloud")
    return int(pcd.point.positions.shape[0])
