"""How far apart two estimates of one relative pose are, in the pixels a user would see them differ.

Both the sensor tracker (ICP pose against the feature pose) and the backend (a measured loop pose
against the current poses) ask the same question; a distance in pixels weighs rotation and translation
by what they do to the image, at the depth the points actually have.
"""

from __future__ import annotations

import numpy as np
import torch

from .camera import backproject_depth


def sample_points(depth: np.ndarray, K: np.ndarray, stride: int) -> np.ndarray:
    """(N, 3) float64 camera-frame points of every ``stride``-th pixel with valid depth (metres).

    Args: depth (H, W) metres, 0 or non-finite = none; K (3, 3) at (H, W).
    """
    # Only the kept pixels are back-projected (the whole image was: 1.7 ms at 512×384 for the 1/256 kept at stride
    # 16), with `backproject_depth`'s arithmetic, so the points are the same to the bit.
    H, W = np.shape(depth)
    d = torch.from_numpy(np.ascontiguousarray(np.asarray(depth, dtype=np.float64)[::stride, ::stride]))
    K = torch.from_numpy(np.asarray(K, dtype=np.float64))
    rows, columns = (torch.arange(0, n, stride, dtype=torch.float64) for n in (H, W))
    v, u = torch.meshgrid(rows, columns, indexing="ij")
    X = torch.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], dim=-1).reshape(-1, 3)
    z = X[:, 2]
    return X[torch.isfinite(z) & (z > 0)].numpy()


def disagreement_px(points: np.ndarray, K: np.ndarray, T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Median distance (pixels) between ``points`` projected by T_a and by T_b with K.

    Args:
        points: (N, 3) points in the source camera (metres).
        K: (3, 3) intrinsics of the target camera.
        T_a, T_b: (4, 4) two estimates of the source → target pose.

    Returns:
        The median over the points; 0.0 when there are none. A point that lands behind the camera under
        either pose is projected from 1 µm depth, so it counts as far apart.
    """
    if len(points) == 0:
        return 0.0
    K = np.asarray(K, dtype=np.float64)
    uv = []
    for T in (T_a, T_b):
        P = points @ T[:3, :3].T + T[:3, 3]
        z = np.maximum(P[:, 2], 1e-6)
        uv.append(np.stack([K[0, 0] * P[:, 0] / z + K[0, 2], K[1, 1] * P[:, 1] / z + K[1, 2]], -1))
    return float(np.median(np.linalg.norm(uv[0] - uv[1], axis=1)))


def view_overlap(points: np.ndarray, T_c_view: np.ndarray, K: np.ndarray, shape: tuple[int, int],
                 near: float = 0.1) -> np.ndarray:
    """(M,) fraction of a view's ``points`` (N, 3, its camera frame) that each of M cameras sees: in front of
    it (beyond ``near`` metres) and inside its (H, W) image, with the view → camera poses ``T_c_view``
    (M, 4, 4) and those cameras' intrinsics ``K`` (3, 3). No depth test: the poses may be off by more than the
    surfaces are apart, which is what the candidates are verified for."""
    if len(points) == 0:
        return np.zeros(len(T_c_view))
    P = np.einsum("mij,nj->mni", T_c_view[:, :3, :3], points) + T_c_view[:, None, :3, 3]
    z = P[..., 2]
    safe = np.where(z > near, z, 1.0)
    u = K[0, 0] * P[..., 0] / safe + K[0, 2]
    v = K[1, 1] * P[..., 1] / safe + K[1, 2]
    H, W = shape
    inside = (z > near) & (u >= -0.5) & (u < W - 0.5) & (v >= -0.5) & (v < H - 0.5)
    return inside.mean(axis=1)
