"""The hybrid mode's ICP frames (paper Sec. III-G) as the pipeline schedules and counts them."""

from __future__ import annotations

import logging

import numpy as np
import torch

from ..config import HybridConfig
from ..frames import Frame
from ..mapping.keyframes import Keyframe
from ..tracking.hybrid import HybridIcp
from ..tracking.icp import IcpResult

log = logging.getLogger(__package__)  # the pipeline's logger: log lines name ``pow3rmap.pipeline``


class HybridFrames:
    """Every ``hybrid.every``-th frame tracked by ICP instead of a network pass, and the counts of
    summary.json's ``hybrid``."""

    def __init__(self, cfg: HybridConfig, device: torch.device):
        self.icp = HybridIcp(cfg, device)
        self.counts = {"icp_frames": 0, "icp_fallbacks": 0, "network_frames": 0}

    def due(self, processed: int) -> bool:
        """Whether the ``processed``-th frame (0 = the first) is an ICP frame."""
        return self.icp.due(processed)

    def track(self, frame: Frame, keyframe: Keyframe, T_init: np.ndarray) -> IcpResult | None:
        """ICP of ``frame`` against ``keyframe`` from the motion prior ``T_init``, or None when ICP refused it
        (the frame then takes a network pass)."""
        r = self.icp.track(frame, keyframe, T_init)
        if not r.ok:
            self.counts["icp_fallbacks"] += 1
            log.debug("frame %d: hybrid ICP refused (%s); network pass instead", frame.index, r.reason)
            return None
        self.counts["icp_frames"] += 1
        return r

    def network_frame(self) -> None:
        """Count a frame that took a network pass."""
        self.counts["network_frames"] += 1

    def summary(self) -> dict:
        return dict(self.counts)
