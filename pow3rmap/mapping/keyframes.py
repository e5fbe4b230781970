"""The keyframe map: keyframe poses and canonical pointmaps, and the fused point cloud built from them.

Grows with the map (a Python list of per-keyframe tensors), never a fixed-capacity buffer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..frames import Frame
from ..types import Pointmap


@dataclass
class Keyframe:
    """One keyframe.

    Attributes:
        frame_index: index of its source frame in the sequence.
        timestamp: seconds.
        T_WC: (4, 4) float64 camera-to-world pose (mutable: the backend will correct it).
        K: (3, 3) float64 intrinsics at the pointmap's resolution.
        pointmap: canonical pointmap in the keyframe's camera frame (replaced as passes are fused).
        frame: the source frame (image and sensor depth, needed for two-view passes against it).
        features: its SIFT `LocalFeatures` when the front end computed them (the sensor front end's feature
            pose); retrieval then indexes these instead of describing the frame again.
    """

    frame_index: int
    timestamp: float
    T_WC: np.ndarray
    K: np.ndarray
    pointmap: Pointmap
    frame: Frame
    features: object | None = None


@dataclass
class MapOnlyKeyframe:
    """A tracked frame kept for the map only (paper Sec. III-F): geometry, no estimator state.

    Its world pose is recomposed from its keyframe's final pose, ``T_WC = T_WC[keyframe] · T_kf``, so
    backend corrections move it too.

    Attributes:
        keyframe: index of the keyframe it was tracked against.
        T_kf: (4, 4) float64 Sim(3) pose relative to that keyframe.
        frame_index, timestamp, K: as for `Keyframe`.
        pointmap: its (scaled) self-view pointmap X^f_f with confidence and colour.
    """

    keyframe: int
    T_kf: np.ndarray
    frame_index: int
    timestamp: float
    K: np.ndarray
    pointmap: Pointmap

    def T_WC(self, keyframes: "KeyframeMap") -> np.ndarray:
        return keyframes.keyframes[self.keyframe].T_WC @ self.T_kf


class KeyframeMap:
    """Ordered keyframes; index 0 is the first keyframe, which defines the world frame."""

    def __init__(self) -> None:
        self.keyframes: list[Keyframe] = []
        self.map_only: list[MapOnlyKeyframe] = []

    def add(self, keyframe: Keyframe) -> int:
        """Append a keyframe and return its index (its edges are the backend's factor graph)."""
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
