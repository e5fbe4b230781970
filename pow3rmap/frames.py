"""What every dataset reader yields: one `Frame` per processed RGB-D image, as a `FrameRead`."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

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

    # The frame's images on a device, uploaded once (`on`): every consumer of a frame shares them. Not an init
    # field, so `dataclasses.replace(frame, depth=...)` starts a new cache instead of sharing the old uploads.
    _uploads: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the images."""
        return self.rgb.shape[0], self.rgb.shape[1]

    def on(self, device: torch.device) -> "FrameTensors":
        """The frame's rgb, depth and K as tensors on ``device``, uploaded on the first call for that device
        and shared afterwards. On the CPU they share the arrays' memory; elsewhere each goes through pinned
        host memory with a non-blocking copy, so the upload overlaps the work already queued."""
        key = str(device)
        tensors = self._uploads.get(key)
        if tensors is None:
            tensors = FrameTensors(_upload(self.rgb, device), _upload(self.depth, device), _upload(self.K, device))
            self._uploads[key] = tensors
        return tensors


@dataclass(frozen=True)
class FrameTensors:
    """A `Frame`'s images on a device (`Frame.on`).

    Attributes:
        rgb: (H, W, 3) uint8.
        depth: (H, W) float32 metres, 0 = invalid.
        K: (3, 3) float64.
    """

    rgb: torch.Tensor
    depth: torch.Tensor
    K: torch.Tensor


def _upload(array: np.ndarray, device: torch.device) -> torch.Tensor:
    host = torch.from_numpy(np.ascontiguousarray(array))
    if device.type == "cpu":
        return host
    # From pinned memory a copy is asynchronous; torch keeps the pinned buffer until the copy has run.
    return host.pin_memory().to(device, non_blocking=True)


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
