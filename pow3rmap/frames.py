"""What every dataset reader yields: one `Frame` per processed RGB-D image, as a `FrameRead`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import DatasetError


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


@dataclass(frozen=True)
class FrameRead:
    """One item of a source's stream: the frame at ``position``, or why it could not be read.

    Attributes:
        position: 0-based position in the stream (after stride).
        frame: the frame, or None when it could not be read.
        error: the read error (an unreadable image, invalid depth), or None. A run skips the frame and goes on.
    """

    position: int
    frame: Frame | None
    error: DatasetError | None = None
