"""The sensor front end: no network, the "pointmap" is the sensor depth back-projected along its rays.

It makes the whole pipeline useful on a CPU and without a checkpoint; frames are tracked by ICP.
"""

from __future__ import annotations

import torch

from ..frames import Frame
from ..geometry.depth_pointmap import DepthPointmap
from ..types import Pointmap


class SensorPredictor:
    """Back-projects sensor depth; confidence is 1 where the depth is valid, 0 elsewhere."""

    name = "sensor"
    two_view = False  # sensor depth only: tracked by ICP
    needs_ground_truth = False

    def __init__(self, device: torch.device, depth_max: float):
        self.device = device
        self.depth_max = depth_max

    def keyframe_pointmap(self, frame: Frame) -> Pointmap:
        """The frame's depth back-projected, kept as the depth (`DepthPointmap`): a keyframe lives as long as the map."""
        depth = torch.from_numpy(frame.depth).to(self.device)  # (H, W) metres
        K = torch.from_numpy(frame.K).to(self.device, torch.float32)
        rgb = torch.from_numpy(frame.rgb).to(self.device)
        return DepthPointmap(depth, K, self.depth_max, rgb)
