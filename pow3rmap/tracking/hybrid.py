"""The hybrid variant's ICP frames (paper Sec. III-G): sensor depth against the keyframe's canonical pointmap.

Every ``hybrid.every``-th processed frame skips the network: its back-projected sensor depth is aligned
by coarse-to-fine point-to-plane ICP (Open3D's tensor kernel, CUDA when present) to the depth of the
current keyframe's canonical pointmap, the network's metric prediction. The pose is SE(3) in the
keyframe's camera, so the frame inherits the keyframe's Sim(3) scale. A result that is not finite,
whose finest-level cost rises, or with too few inliers is refused and the frame takes a network pass
after all. ICP frames never become keyframes, never reach the backend and never add points.

Normals come from Open3D's vertex-map cross products (neighbouring pixels, invalid at holes and
borders) of a bilateral-smoothed depth; the kernel has no normal-angle gate, so the paper's 30° test
is not applied (README).
"""

from __future__ import annotations

import numpy as np
import torch

from ..config import HybridConfig
from ..device import open3d_device
from ..frames import Frame
from ..mapping.keyframes import Keyframe
from .icp import DepthPyramid, IcpResult, ProjectiveIcp


class HybridIcp:
    """ICP of a frame's sensor depth against its keyframe's canonical depth (cached per pointmap)."""

    def __init__(self, cfg: HybridConfig, device: torch.device):
        self.cfg = cfg
        self.icp = ProjectiveIcp(cfg.icp(), open3d_device(device))
        self._target: DepthPyramid | None = None
        self._target_of = None  # the Pointmap object the cached pyramid was built from

    def due(self, processed: int) -> bool:
        """Whether the ``processed``-th frame (0 = the first) is an ICP frame."""
        return processed > 0 and processed % self.cfg.every == 0

    def track(self, frame: Frame, keyframe: Keyframe, T_init: np.ndarray) -> IcpResult:
        """T_kf (the frame's camera into the keyframe's) with the ICP's verdict."""
        pm = keyframe.pointmap
        if self._target_of is not pm:  # fusion replaced the canonical pointmap: rebuild the target
            z = pm.X[..., 2]
            depth = torch.where((pm.C > 0) & torch.isfinite(z) & (z > 0), z, torch.zeros_like(z))
            self._target = self.icp.pyramid(depth.float().cpu().numpy(), keyframe.K)
            self._target_of = pm
        return self.icp.align(self.icp.pyramid(frame.depth, frame.K), self._target, T_init)
