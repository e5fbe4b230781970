"""Least-squares similarity between matched point sets (Umeyama 1991), and the size of a rotation.

Used by trajectory evaluation (aligning an estimate onto ground truth) and by the two-view front end
(a relative pose from one pass's two views of the same points), so it lives with the geometry.
"""

from __future__ import annotations

import numpy as np

from ..errors import TrajectoryError

# Points whose second singular value is below this fraction of the first are collinear up to rounding.
_COLLINEAR_RTOL = 1e-12


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity (Umeyama 1991) with ``dst ≈ s · R @ src + t``.

    Args:
        src, dst: (N, 3) corresponding points.
        with_scale: estimate s; otherwise s = 1 (rigid alignment).

    Returns:
        R (3, 3) proper rotation (det +1; a best-fit reflection is turned into the closest
        rotation by flipping the smallest singular direction, eq. 43), t (3,), s.

    Raises:
        TrajectoryError: fewer than 3 points, or the points are identical or collinear, so the
        rotation is not determined.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(f"src and dst must both have shape (N, 3), got {src.shape} and {dst.shape}")
    n = src.shape[0]
    if n < 3:
        raise TrajectoryError(f"Umeyama alignment needs at least 3 matched poses, got {n}")
    mean_src, mean_dst = src.mean(axis=0), dst.mean(axis=0)
    src_c, dst_c = src - mean_src, dst - mean_dst
    var_src = np.sum(src_c**2) / n
    cov = dst_c.T @ src_c / n  # Σ_i (dst_i − μ_dst)(src_i − μ_src)ᵀ / n, eq. 38
    U, d, Vt = np.linalg.svd(cov)
    # evo refuses when fewer than 2 singular values exceed machine epsilon; we also refuse
    # (relative test) when the points are collinear up to rounding, for any overall scale.
    if np.count_nonzero(d > np.finfo(np.float64).eps) < 2 or d[1] <= _COLLINEAR_RTOL * d[0]:
        raise TrajectoryError(
            f"cannot align trajectories: the {n} matched positions are identical or collinear, "
            "so the alignment rotation is undetermined"
        )
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0
    R = (U * S) @ Vt
    s = float(np.dot(d, S) / var_src) if with_scale else 1.0
    t = mean_dst - s * (R @ mean_src)
    return R, t, s


def rotation_angle_deg(R: np.ndarray) -> float:
    """The angle (degrees, 0..180) of the rotation R (3, 3): arccos((tr R − 1) / 2), clipped against rounding."""
    return float(np.degrees(np.arccos(np.clip((np.trace(np.asarray(R)[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))
