"""The keyframe map: keyframe poses and canonical pointmaps, and the fused point cloud built from them.

Grows with the map (a Python list of per-keyframe tensors), never a fixed-capacity buffer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..frames import Frame
from ..geometry.camera import backproject_depth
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


# Depth kept in int16 millimetres: 0.5 mm rounding at most, up to 32.767 m (torch's uint16 is not a full dtype on
# every device; no map product fuses depth that far).
DEPTH_UNIT_M = 1e-3
_DEPTH_MAX_UNITS = 32767


@dataclass(frozen=True)
class EntryImage:
    """What the map keeps of a map-only entry's pointmap: what ``map.npz`` stores of it, in 7 bytes a pixel
    instead of 20 (docs/map.md §What a map entry holds). Tensors on the pointmap's device.

    Attributes:
        depth_mm: (H, W) int16 depth along the pixel rays, millimetres (`DEPTH_UNIT_M`); 0 = no depth (also
            for depth beyond 32.767 m).
        conf: (H, W) float16 confidence, 0 where depth_mm is 0.
        rgb: (H, W, 3) uint8 colour (the frame's own, shared).
        spilled: the tensors are memory maps of a spill file (`mapping.spill`), on the host.
    """

    depth_mm: Tensor
    conf: Tensor
    rgb: Tensor
    spilled: bool = False

    @classmethod
    def of(cls, pointmap: Pointmap) -> "EntryImage":
        """The pointmap's depth along its rays (X's z), rounded to millimetres, with its confidence and colour."""
        mm = torch.round(pointmap.X[..., 2] / DEPTH_UNIT_M)
        valid = torch.isfinite(mm) & (mm > 0) & (mm <= _DEPTH_MAX_UNITS) & (pointmap.C > 0)
        depth_mm = torch.where(valid, mm, torch.zeros_like(mm)).to(torch.int16)
        conf = torch.where(valid, pointmap.C, torch.zeros_like(pointmap.C)).to(torch.float16)
        return cls(depth_mm, conf, pointmap.rgb)

    def depth(self) -> Tensor:
        """(H, W) float32 metres, 0 = none."""
        return self.depth_mm.to(torch.float32) * DEPTH_UNIT_M

    def pointmap(self, K: np.ndarray) -> Pointmap:
        """The ray-constrained pointmap again (``K`` (3, 3) at its size): X (H, W, 3) float32, C float32."""
        K_t = torch.as_tensor(K, dtype=torch.float32, device=self.depth_mm.device)
        return Pointmap(X=backproject_depth(self.depth(), K_t), C=self.conf.to(torch.float32), rgb=self.rgb)

    @property
    def nbytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (self.depth_mm, self.conf, self.rgb))


@dataclass
class MapOnlyKeyframe:
    """A tracked frame kept for the map only (paper Sec. III-F): geometry, no estimator state.

    Its world pose is recomposed from its keyframe's final pose, ``T_WC = T_WC[keyframe] · T_kf``, so
    backend corrections move it too.

    Attributes:
        keyframe: index of the keyframe it was tracked against.
        T_kf: (4, 4) float64 Sim(3) pose relative to that keyframe.
        frame_index, timestamp, K: as for `Keyframe`.
        image: its (scaled) self-view pointmap X^f_f as the map keeps it (`EntryImage`: depth along the rays,
            confidence, colour); `pointmap` expands it.
    """

    keyframe: int
    T_kf: np.ndarray
    frame_index: int
    timestamp: float
    K: np.ndarray
    image: EntryImage

    def T_WC(self, keyframes: "KeyframeMap") -> np.ndarray:
        return keyframes.keyframes[self.keyframe].T_WC @ self.T_kf

    @property
    def pointmap(self) -> Pointmap:
        """(H, W, 3) points on the pixel rays, confidence and colour, made from `image` on each call."""
        return self.image.pointmap(self.K)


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
