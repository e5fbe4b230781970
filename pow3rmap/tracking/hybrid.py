"""The hybrid variant's ICP frames (paper Sec. III-G): sensor depth against the keyframe's canonical pointmap.

Every ``hybrid.every``-th processed frame skips the network: its back-projected sensor depth is aligned
by coarse-to-fine point-to-plane ICP (the torch kernel by default, see below) to the depth of the
current keyframe's canonical pointmap, the network's metric prediction. The pose is SE(3) in the
keyframe's camera, so the frame inherits the keyframe's Sim(3) scale. A result that is not finite,
whose finest-level cost rises, or with too few inliers is refused and the frame takes a network pass
after all. ICP frames never become keyframes, never reach the backend and never add points.

Two kernels (``hybrid.kernel``): ``torch`` (default), `torch_icp.icp_point_to_plane` with the paper's
rules (central-difference normals away from borders, holes and depth steps > 5 %; 10 cm and 30°
gates); ``open3d``, Open3D's odometry kernel on bilateral-smoothed normals, faster on a CPU but with
no normal-angle gate.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from ..config import HybridConfig
from ..device import open3d_device
from ..frames import Frame
from ..mapping.keyframes import Keyframe
from .icp import IcpResult, ProjectiveIcp
from .torch_icp import bilateral_filter, icp_point_to_plane, vertex_pyramid


class HybridIcp:
    """ICP of a frame's sensor depth against its keyframe's canonical depth (cached per pointmap)."""

    def __init__(self, cfg: HybridConfig, device: torch.device):
        self.cfg = cfg
        self.device = device
        self.icp = ProjectiveIcp(cfg.icp, open3d_device(device)) if cfg.kernel == "open3d" else None
        self._target = None
        self._target_of = None  # the Pointmap object the cached pyramid was built from

    def due(self, processed: int) -> bool:
        """Whether the ``processed``-th frame (0 = the first) is an ICP frame."""
        return processed > 0 and processed % self.cfg.every == 0

    def track(self, frame: Frame, keyframe: Keyframe, T_init: np.ndarray) -> IcpResult:
        """T_kf (the frame's camera into the keyframe's) with the ICP's verdict."""
        pm = keyframe.pointmap
        if self._target_of is not pm:  # fusion replaced the canonical pointmap: rebuild the target
            z = pm.X[..., 2]
            depth = torch.where((pm.C > 0) & torch.isfinite(z) & (z > 0), z, torch.zeros_like(z)).float()
            self._target = self._pyramid(depth, keyframe.K)
            self._target_of = pm
        source = self._pyramid(frame.depth, frame.K)
        if self.icp is not None:
            return self.icp.align(source, self._target, T_init)
        c = self.cfg.icp
        return icp_point_to_plane(source, self._target, T_init, c.iterations, c.huber, c.gate,
                                  self.cfg.normal_angle_deg, c.max_cost_rise, c.cost_floor, c.min_inlier_fraction)

    def _pyramid(self, depth: np.ndarray | torch.Tensor, K: np.ndarray):
        """Pyramid of a depth map (H, W) metres: a frame's host array or a keyframe's tensor on the device."""
        if self.icp is not None:
            return self.icp.pyramid(depth if isinstance(depth, np.ndarray) else depth.cpu().numpy(), K)
        z = torch.as_tensor(depth).to(self.device)
        smooth = None
        if self.cfg.icp.normal_filter > 0:  # normals from bilateral-smoothed depth, as the sensor front end
            smooth = smooth_depth(depth if z.device.type == "cpu" else z, self.cfg.icp.normal_filter,
                                  self.cfg.icp.normal_sigma).to(self.device)
        return vertex_pyramid(z, torch.as_tensor(K, device=self.device), len(self.cfg.icp.iterations),
                              self.cfg.icp.depth_max, normal_depth=smooth)


def smooth_depth(depth: np.ndarray | torch.Tensor, diameter: int, sigma_depth: float) -> torch.Tensor:
    """The normals' bilateral smoothing of a depth map (H, W) metres, on the device the depth is on.

    ``sigma_space`` is diameter / 2 + 0.5 pixels. On the CPU (a host array or a CPU tensor) it is OpenCV's
    ``cv2.bilateralFilter``, far faster there than the same filter as torch ops (docs/performance.md §Hybrid
    ICP frames); elsewhere it is `torch_icp.bilateral_filter`, on the
    device, with no host copy. The two agree to micrometres (tests/tracking/test_torch_icp.py), so a CPU run
    and a GPU run see the same normals.
    """
    sigma_space = diameter / 2.0 + 0.5
    if isinstance(depth, torch.Tensor) and depth.device.type != "cpu":
        return bilateral_filter(depth, diameter, sigma_depth, sigma_space)
    host = depth if isinstance(depth, np.ndarray) else depth.numpy()  # a CPU tensor: shares its memory, no copy
    return torch.from_numpy(cv2.bilateralFilter(np.ascontiguousarray(host, dtype=np.float32), diameter, sigma_depth,
                                                sigma_space))
