"""Point cloud files through Open3D's tensor I/O: binary PLY (x y z float32, red green blue uint8), or PCD for PCL
and ROS tools (x y z float32, rgb packed into one uint32, 0x00RRGGBB, as PCL's PointXYZRGB), chosen by the suffix."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_path
from .checked_write import checked_write

POINT_CLOUD_SUFFIXES = (".ply", ".pcd")


def write_point_cloud(path: str | Path, points: np.ndarray, colours: np.ndarray | None) -> int:
    """Write a (coloured) cloud atomically, in the given order; returns the number of points written.

    A ``.pcd`` path gets a binary PCD file, any other a binary PLY (callers check the suffix a user gave against
    `POINT_CLOUD_SUFFIXES`).

    Raises:
        OSError: the file could not be written whole (`checked_write`: no room, quietly); nothing is left of it.

    Args:
        points: (N, 3) float32 metres. colours: (N, 3) uint8, or None for an uncoloured cloud.
    """
    import open3d as o3d

    if points.ndim != 2 or points.shape[1] != 3 or (colours is not None and colours.shape != points.shape):
        shape = None if colours is None else colours.shape
        raise ValueError(f"expected points and colours of shape (N, 3), got {points.shape} and {shape}")
    pcd = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32)))
    if colours is not None:
        # Stored as uchar 0-255: the tensor writer keeps the attribute's dtype, and float colours (0-1) read as
        # black through the legacy open3d.io reader, which divides float colours by 255 again.
        pcd.point.colors = o3d.core.Tensor(np.ascontiguousarray(colours, dtype=np.uint8))
    suffix = ".pcd" if Path(path).suffix.lower() == ".pcd" else ".ply"  # Open3D picks the format by the suffix
    need = len(points) * (12 + (3 if colours is not None else 0))
    with atomic_path(path, suffix=suffix) as tmp:
        checked_write(lambda: o3d.t.io.write_point_cloud(tmp, pcd, write_ascii=False, compressed=False), tmp, need,
                      path)
    return int(pcd.point.positions.shape[0])
