"""A sensor keyframe's pointmap kept as its depth (`DepthPointmap`): a keyframe lives as long as the map, and its
back-projection is three times the bytes of the depth it comes from."""

from __future__ import annotations

import torch

from ..types import Pointmap, Tensor
from .camera import backproject_depth


class DepthPointmap(Pointmap):
    """A sensor keyframe's pointmap, kept as what it cannot rebuild: the depth (H, W) float32 metres (shared with
    the frame's on the CPU) and K (3, 3). ``X`` (its back-projection, `geometry.camera.backproject_depth`) and ``C``
    (1 where 0 < depth ≤ ``depth_max``) are computed on each read, bit for bit what storing them would hold, at a
    third of the memory: a keyframe's X alone is three times its depth. Read ``X`` once per use."""

    def __init__(self, depth: Tensor, K: Tensor, depth_max: float, rgb: Tensor):
        object.__setattr__(self, "depth", depth)  # a frozen dataclass's fields are set this way
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "depth_max", depth_max)
        object.__setattr__(self, "rgb", rgb)

    depth: Tensor
    K: Tensor
    depth_max: float

    @property
    def X(self) -> Tensor:
        return backproject_depth(self.depth, self.K)

    @property
    def C(self) -> Tensor:
        return ((self.depth > 0) & (self.depth <= self.depth_max)).to(torch.float32)

    def held(self) -> tuple[Tensor, ...]:
        return self.depth, self.rgb
