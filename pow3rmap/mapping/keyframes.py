"""The keyframe map: keyframe poses and canonical pointmaps, and the fused point cloud built from them.

Grows with the map (a Python list of per-keyframe tensors), never a fixed-capacity buffer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..models.base import Pointmap


@dataclass
class Keyframe:
    """One keyframe.

    Attributes:
        frame_index: index of its source frame in the sequence.
        timestamp: seconds.
        T_WC: (4, 4) float64 camera-to-world pose (mutable: the backend will correct it).
        K: (3, 3) float64 intrinsics at the pointmap's resolution.
        pointmap: canonical pointmap in the keyframe's camera frame.
    """

    frame_index: int
    timestamp: float
    T_WC: np.ndarray
    K: np.ndarray
    pointmap: Pointmap


class KeyframeMap:
    """Ordered keyframes; index 0 is the first keyframe, which defines the world frame."""

    def __init__(self) -> None:
        self.keyframes: list[Keyframe] = []

    def add(self, keyframe: Keyframe) -> int:
        self.keyframes.append(keyframe)
        return len(self.keyframes) - 1

    @property
    def latest(self) -> Keyframe:
        return self.keyframes[-1]

    def __len__(self) -> int:
        return len(self.keyframes)

    def __bool__(self) -> bool:
        return bool(self.keyframes)

    def __iter__(self):
        return iter(self.keyframes)

    def fused_points(self, conf_threshold: float, depth_max: float) -> tuple[np.ndarray, np.ndarray]:
        """World points and colours of every keyframe pixel with confidence above the threshold.

        Returns:
            points (N, 3) float32 metres in the world frame; colours (N, 3) uint8.
        """
        points, colours = [], []
        for kf in self.keyframes:
            X, C, rgb = kf.pointmap.X, kf.pointmap.C, kf.pointmap.rgb
            keep = (C > conf_threshold) & (X[..., 2] > 0) & (X.norm(dim=-1) <= depth_max)
            T = torch.as_tensor(kf.T_WC, dtype=torch.float64, device=X.device)
            P = X[keep].to(torch.float64) @ T[:3, :3].T + T[:3, 3]  # (n, 3) world
            points.append(P.to(torch.float32).cpu().numpy())
            colours.append(rgb[keep].cpu().numpy())
        if not points:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
        return np.concatenate(points), np.concatenate(colours)
