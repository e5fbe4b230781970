"""The predictor protocol: what the pipeline asks of a front end, whichever produces the pointmaps.

Three predictors implement it: ``sensor`` (back-projected sensor depth, no network), ``oracle``
(exact two-view pointmaps from sensor depth and ground-truth poses, an evaluation tool) and ``pow3r``
(the network). The pipeline only sees `Predictor` and `Pointmap`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch

from ..frames import Frame


@dataclass(frozen=True)
class Pointmap:
    """A per-pixel 3D prediction in the frame's own camera coordinates.

    Attributes:
        X: (H, W, 3) float32 points, metres, camera frame (OpenCV axes).
        C: (H, W) float32 confidence; 0 marks pixels without a prediction.
        rgb: (H, W, 3) uint8 colours.
    """

    X: torch.Tensor
    C: torch.Tensor
    rgb: torch.Tensor


class Predictor(Protocol):
    """A front end that turns frames into pointmaps.

    ``tracking`` names the tracker the pipeline pairs with it: ``icp`` (geometric tracking of sensor
    depth) or ``sim3`` (projective matching of two-view pointmaps, paper Sec. III-C).
    """

    name: str
    tracking: str

    def keyframe_pointmap(self, frame: Frame) -> Pointmap:
        """The canonical pointmap of a frame that becomes a keyframe."""
        ...
