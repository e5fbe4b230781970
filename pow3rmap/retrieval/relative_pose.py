"""Relative pose of two frames from SIFT matches and one frame's sensor depth (PnP + RANSAC).

Matching: nearest neighbours of b's RootSIFT descriptors among a's, kept when they pass Lowe's ratio
test (d1 < 0.8·d2) AND are mutual nearest neighbours. The ratio test alone lets several features of b
match the same feature of a (repeated texture, the duplicate keypoints SIFT emits for a second
orientation); the mutual check removes those many-to-one matches for the cost of one more argmin, so
RANSAC sees a cleaner set and the inlier fraction means what it says (a fraction of one-to-one matches).

Geometry: matched keypoints of b are back-projected with b's depth (nearest pixel, valid depth only) into
b's camera; `cv2.solvePnPRansac` finds the pose that projects them onto a's keypoints with a's K, and
Levenberg–Marquardt refines it on the inliers. The result ``T_ab`` maps points in b's camera into a's
camera (the pose of camera b in camera a's frame), OpenCV axes (x right, y down, z forward), metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..frames import Frame
from .features import LocalFeatures

#: Defaults, documented in `relative_pose`.
RATIO = 0.8
MIN_MATCHES = 20
MIN_INLIERS = 20
MIN_INLIER_FRACTION = 0.0
REPROJECTION_ERROR_PX = 3.0
RANSAC_ITERATIONS = 1000
RANSAC_CONFIDENCE = 0.999


@dataclass(frozen=True, eq=False)
class RelativePose:
    """``T_ab`` (4, 4) float64: camera b → camera a. ``matches``: descriptor matches with valid depth in b;
    ``inliers``: RANSAC inliers among them; ``inlier_fraction`` = inliers / matches."""

    T_ab: np.ndarray
    inliers: int
    matches: int
    inlier_fraction: float


def match_descriptors(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float = RATIO, mutual: bool = True) -> np.ndarray:
    """(M, 2) int64 index pairs (i in a, j in b): ratio test on b → a nearest neighbours, optionally mutual."""
    a = np.asarray(desc_a, dtype=np.float32)
    b = np.asarray(desc_b, dtype=np.float32)
    if len(a) < 2 or len(b) < 1:
        return np.zeros((0, 2), dtype=np.int64)
    d2 = (b * b).sum(1)[:, None] + (a * a).sum(1)[None, :] - 2.0 * (b @ a.T)  # (Nb, Na) squared L2
    np.maximum(d2, 0.0, out=d2)
    two = np.argpartition(d2, 1, axis=1)[:, :2]
    two_d = np.take_along_axis(d2, two, axis=1)
    swap = two_d[:, 1] < two_d[:, 0]
    nearest = np.where(swap, two[:, 1], two[:, 0])
    first = np.where(swap, two_d[:, 1], two_d[:, 0])
    second = np.where(swap, two_d[:, 0], two_d[:, 1])
    keep = first < (ratio * ratio) * second  # d1 < ratio·d2 on distances, squared
    if mutual:
        keep &= np.argmin(d2, axis=0)[nearest] == np.arange(len(b))
    j = np.flatnonzero(keep)
    return np.stack([nearest[j], j], axis=1).astype(np.int64)


def relative_pose(features_a: LocalFeatures, frame_a: Frame, features_b: LocalFeatures, frame_b: Frame, *,
                  ratio: float = RATIO, mutual: bool = True, min_matches: int = MIN_MATCHES,
                  min_inliers: int = MIN_INLIERS, min_inlier_fraction: float = MIN_INLIER_FRACTION,
                  reprojection_error_px: float = REPROJECTION_ERROR_PX, iterations: int = RANSAC_ITERATIONS,
                  confidence: float = RANSAC_CONFIDENCE) -> RelativePose | None:
    """Pose of camera b in camera a from SIFT features of both frames and b's depth, or None.

    Args:
        features_a, features_b: SIFT `LocalFeatures` (with keypoints) of ``frame_a`` / ``frame_b``.
        ratio: Lowe's ratio test threshold (0.8).
        mutual: also require mutual nearest neighbours (True; see the module docstring).
        min_matches: fewest matches with valid depth in b to try PnP (20).
        min_inliers: fewest RANSAC inliers to accept the pose (20).
        min_inlier_fraction: smallest inliers / matches to accept the pose (0 = no floor).
        reprojection_error_px: RANSAC inlier threshold in a's pixels (3).
        iterations, confidence: RANSAC iterations (1000) and confidence (0.999).

    Returns:
        `RelativePose`, or None when there are too few matches or inliers (never raises for that).
    """
    import cv2

    for name, features in (("features_a", features_a), ("features_b", features_b)):
        if features.kind != "sift" or features.keypoints is None:
            raise ValueError(f"{name}: relative_pose needs SIFT features with keypoints")
    pairs = match_descriptors(features_a.descriptors, features_b.descriptors, ratio=ratio, mutual=mutual)
    if len(pairs) < min_matches:
        return None
    uv_a = features_a.keypoints[pairs[:, 0]].astype(np.float64)
    uv_b = features_b.keypoints[pairs[:, 1]].astype(np.float64)
    points_b, valid = _back_project(uv_b, frame_b)
    uv_a = uv_a[valid]
    matches = len(points_b)
    if matches < max(min_matches, 6):
        return None
    K_a = np.asarray(frame_a.K, dtype=np.float64)
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(
        points_b, uv_a, K_a, None, iterationsCount=int(iterations), reprojectionError=float(reprojection_error_px),
        confidence=float(confidence), flags=cv2.SOLVEPNP_EPNP)
    if not ok or inliers is None or len(inliers) < max(min_inliers, 6):
        return None
    inliers = inliers.reshape(-1)
    rvec, tvec = cv2.solvePnPRefineLM(points_b[inliers], uv_a[inliers], K_a, None, rvec, tvec)
    # Recount with the refined pose: the inliers it explains within the same threshold.
    projected, _ = cv2.projectPoints(points_b, rvec, tvec, K_a, None)
    R, _ = cv2.Rodrigues(rvec)
    depth_in_a = points_b @ R[2] + float(tvec.reshape(-1)[2])
    residual = np.linalg.norm(projected.reshape(-1, 2) - uv_a, axis=1)
    count = int(((residual < reprojection_error_px) & (depth_in_a > 0)).sum())
    fraction = count / matches
    if count < min_inliers or fraction < min_inlier_fraction:
        return None
    T_ab = np.eye(4)
    T_ab[:3, :3] = R
    T_ab[:3, 3] = tvec.reshape(-1)
    if not np.isfinite(T_ab).all():
        return None
    return RelativePose(T_ab=T_ab, inliers=count, matches=matches, inlier_fraction=fraction)


def _back_project(uv: np.ndarray, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) points in the frame's camera from pixel coordinates and its depth (nearest pixel); valid mask."""
    depth = np.asarray(frame.depth)
    h, w = depth.shape
    col = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, w - 1)
    row = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, h - 1)
    z = depth[row, col].astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    K = np.asarray(frame.K, dtype=np.float64)
    rays = np.linalg.solve(K, np.column_stack([uv, np.ones(len(uv))]).T).T
    return rays[valid] * z[valid, None], valid
