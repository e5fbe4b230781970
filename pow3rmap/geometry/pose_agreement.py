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
    # Only the kept pixels are back-projected (back-projecting the whole image cost several times more, for the
    # 1/256 kept at stride 16), with `backproject_depth`'s arithmetic, so the points are the same to the bit.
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


def sample_intensity(rgb: np.ndarray, depth: np.ndarray, stride: int) -> np.ndarray:
    """(N,) float64 grey level (0-255, the mean of R, G, B) of the pixels `sample_points` keeps at ``stride``,
    in the same order. Args: rgb (H, W, 3) uint8; depth (H, W) metres."""
    d = np.asarray(depth, dtype=np.float64)[::stride, ::stride]
    grey = np.asarray(rgb, dtype=np.float64)[::stride, ::stride].mean(axis=2)
    return grey[np.isfinite(d) & (d > 0)]


def photometric_agreement(points: np.ndarray, intensity: np.ndarray, depth: np.ndarray, rgb: np.ndarray,
                          K: np.ndarray, T: np.ndarray, gate: float, min_points: int = 100) -> float:
    """How well the source's colour agrees with the target's at pose T: the correlation (-1..1) of grey levels
    between the source ``points`` (N, 3, metres) with their ``intensity`` (N,) and the target pixels they land
    on with a depth within ``gate`` metres of the target's ``depth`` (H, W) (``rgb`` (H, W, 3) uint8, ``K``).

    A correlation, not a difference: the two exposures may differ by a gain and an offset. NaN where fewer than
    ``min_points`` points are seen by both views or the colour has no variation there (a grey image): then the
    colour cannot tell two poses apart.
    """
    if len(points) == 0:
        return float("nan")
    P = points @ T[:3, :3].T + T[:3, 3]
    z = P[:, 2]
    front = z > 1e-3
    safe = np.where(front, z, 1.0)
    u = np.rint(K[0, 0] * P[:, 0] / safe + K[0, 2]).astype(np.int64)
    v = np.rint(K[1, 1] * P[:, 1] / safe + K[1, 2]).astype(np.int64)
    H, W = np.shape(depth)
    seen = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    d = np.zeros_like(z)
    d[seen] = np.asarray(depth)[v[seen], u[seen]]
    seen &= np.isfinite(d) & (d > 0) & (np.abs(d - z) <= gate)
    if seen.sum() < min_points:
        return float("nan")
    a = np.asarray(rgb, dtype=np.float64)[v[seen], u[seen]].mean(axis=1)
    b = intensity[seen]
    a, b = a - a.mean(), b - b.mean()
    norm = float(np.sqrt((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / norm) if norm > 1e-9 else float("nan")


def sample_normals(depth: np.ndarray, K: np.ndarray, stride: int, step: int = 2) -> np.ndarray:
    """(N, 3) unit surface normals (towards the camera) at the pixels `sample_points` keeps at ``stride``, in the
    same order, from the cross product of the back-projected pixels ``step`` to the right and below; NaN where
    either neighbour has no depth or lies across a depth step (more than 10 % of the depth away).

    Args: depth (H, W) metres; K (3, 3) at (H, W)."""
    d = np.asarray(depth, dtype=np.float64)
    H, W = d.shape
    v, u = np.mgrid[0:H:stride, 0:W:stride]
    kept = np.isfinite(d[v, u]) & (d[v, u] > 0)
    v, u = v[kept], u[kept]

    def lift(vv, uu):
        z = d[vv, uu]
        return np.stack([(uu - K[0, 2]) / K[0, 0] * z, (vv - K[1, 2]) / K[1, 1] * z, z], -1)

    p = lift(v, u)
    right, below = lift(v, np.minimum(u + step, W - 1)), lift(np.minimum(v + step, H - 1), u)
    n = np.cross(right - p, below - p)
    z = p[:, 2]
    smooth = (np.abs(right[:, 2] - z) < 0.1 * z) & (np.abs(below[:, 2] - z) < 0.1 * z) & (right[:, 2] > 0) \
        & (below[:, 2] > 0)
    length = np.linalg.norm(n, axis=1)
    n = n / np.where(length > 0, length, 1.0)[:, None]
    n[(n * p).sum(1) > 0] *= -1.0  # towards the camera (at the origin)
    n[~smooth | (length == 0)] = np.nan
    return n


def view_overlap(points: np.ndarray, T_c_view: np.ndarray, K: np.ndarray, shape: tuple[int, int],
                 near: float = 0.1, normals: np.ndarray | None = None) -> np.ndarray:
    """(M,) fraction of a view's ``points`` (N, 3, its camera frame) that each of M cameras sees: in front of
    it (beyond ``near`` metres) and inside its (H, W) image, with the view → camera poses ``T_c_view``
    (M, 4, 4) and those cameras' intrinsics ``K`` (3, 3). No depth test: the poses may be off by more than the
    surfaces are apart, which is what the candidates are verified for.

    With the points' ``normals`` (N, 3, towards the view's camera; NaN = unknown, counted as seen) a point must
    also face the camera: a surface seen from its back is not seen (the far side of a box, whose faces a
    geometric registration would confuse with the near side's). A facing test, not a depth test, holds however
    far the poses have drifted in translation."""
    if len(points) == 0:
        return np.zeros(len(T_c_view))
    P = np.einsum("mij,nj->mni", T_c_view[:, :3, :3], points) + T_c_view[:, None, :3, 3]
    z = P[..., 2]
    safe = np.where(z > near, z, 1.0)
    u = K[0, 0] * P[..., 0] / safe + K[0, 2]
    v = K[1, 1] * P[..., 1] / safe + K[1, 2]
    H, W = shape
    inside = (z > near) & (u >= -0.5) & (u < W - 0.5) & (v >= -0.5) & (v < H - 0.5)
    if normals is not None:
        N = np.einsum("mij,nj->mni", T_c_view[:, :3, :3], normals)
        facing = ~((N * P).sum(-1) > 0)  # n · (camera − p) < 0 means its back; NaN compares False: kept
        inside &= facing
    return inside.mean(axis=1)


# Every 16th pixel (~770 points at 512×384) ranks which views see a view: loop candidates from the poses, revisits,
# map-only culling. Plenty to tell 30 % overlap from 85 %, at a cost small beside a frame's tracking.
VIEW_STRIDE = 16


def seen_by(depth: np.ndarray, K: np.ndarray, T_WC: np.ndarray, T_WC_views: np.ndarray,
            K_views: np.ndarray | None = None, facing: bool = False) -> np.ndarray:
    """(M,) fraction of a view's points (``depth`` (H, W) metres with ``K``, every `VIEW_STRIDE`-th pixel, at world
    pose ``T_WC`` (4, 4)) inside each of M views at world poses ``T_WC_views`` (M, 4, 4), whose intrinsics are
    ``K_views`` (the view's own when None) and size the view's. ``facing``: a point must face the view too
    (`view_overlap` with the points' normals: the far side of what a view sees is not an overlap)."""
    points = sample_points(depth, K, VIEW_STRIDE)
    if not len(points):
        return np.zeros(len(T_WC_views))
    normals = sample_normals(depth, K, VIEW_STRIDE) if facing else None
    return view_overlap(points, np.linalg.inv(T_WC_views) @ T_WC, K if K_views is None else K_views, depth.shape,
                        normals=normals)


def most_seen(overlap: np.ndarray, min_overlap: float, limit: int | None = None) -> list[int]:
    """Positions in ``overlap`` (M,) of the views holding at least ``min_overlap``, most overlapping first (ties in
    their order), ``limit`` at most (None: all)."""
    order = np.argsort(-overlap, kind="stable")
    kept = [int(i) for i in order if overlap[i] >= min_overlap]
    return kept if limit is None else kept[:limit]
