"""What every dataset reader yields: one `Frame` per processed RGB-D image."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Frame:
    """One RGB-D frame, already undistorted, resized and cropped to network resolution.

    Attributes:
        index: position in the source sequence (before stride), 0-based.
        timestamp: seconds, float64, the dataset's own time stamp (index / fps when it has none).
        rgb: (H, W, 3) uint8, RGB order.
        depth: (H, W) float32 metres; 0 marks an invalid pixel (never NaN, never negative).
        K: (3, 3) float64 pinhole intrinsics at (H, W).
        pose_gt: (4, 4) float64 ground-truth ``T_WC`` when the dataset has one, else None.
        name: the colour file's name, for messages.
    """

    index: int
    timestamp: float
    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    pose_gt: np.ndarray | None = None
    name: str = ""

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the images."""
        return self.rgb.shape[0], self.rgb.shape[1]
