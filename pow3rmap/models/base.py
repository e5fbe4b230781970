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


@dataclass(frozen=True)
class PairPrediction:
    """One two-view forward pass F(I^i, I^j): view i is the frame being tracked, view j the keyframe.

    ``X_ab`` is view a's pointmap in view b's camera frame (the paper's X^a_b); all (H, W, 3) float32,
    confidences (H, W) float32 (0 = no prediction).
    """

    X_ii: torch.Tensor
    C_ii: torch.Tensor
    X_ji: torch.Tensor
    C_ji: torch.Tensor
    X_jj: torch.Tensor
    C_jj: torch.Tensor

    def scaled(self, s: torch.Tensor) -> "PairPrediction":
        """The same pass with every pointmap multiplied by the scalar ``s`` (one gauge per pass)."""
        return PairPrediction(self.X_ii * s, self.C_ii, self.X_ji * s, self.C_ji, self.X_jj * s, self.C_jj)


class Predictor(Protocol):
    """A front end that turns frames into pointmaps.

    ``tracking`` names the tracker the pipeline pairs with it: ``icp`` (geometric tracking of sensor
    depth) or ``sim3`` (projective matching of two-view pointmaps, paper Sec. III-C).
    """

    name: str
    tracking: str

    def keyframe_pointmap(self, frame: Frame) -> Pointmap:
        """The canonical pointmap of a frame that starts tracking (first keyframe, re-initialisation)."""
        ...


class PairPredictor(Predictor, Protocol):
    """A predictor that also runs two-view passes (``tracking == "sim3"``)."""

    def predict_pair(self, frame: Frame, keyframe: Frame) -> PairPrediction:
        """The pass F(I^frame, I^keyframe) with the configured priors."""
        ...
