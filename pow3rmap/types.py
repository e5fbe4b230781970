"""The data that flows between the pipeline's stages, at the bottom of the package.

Predictors produce `Pointmap` and `PairPrediction`; the backend consumes a `PairPass` per edge direction;
a front end reports a `Track` per frame. They live here, not with their producers, so tracking, mapping
and the backend can share them without importing each other (see docs/design.md, "Layering").

Conventions (written once): points in metres in a camera frame with OpenCV axes (x right, y down,
z forward); confidences are float32 and 0 marks a pixel without a prediction; ``X_ab`` is view a's
pointmap in view b's camera frame (the paper's X^a_b).
"""

from __future__ import annotations

from dataclasses import dataclass
import numpy as np
import torch

Tensor = torch.Tensor


@dataclass(frozen=True)
class Pointmap:
    """A per-pixel 3D prediction in the frame's own camera coordinates.

    Attributes:
        X: (H, W, 3) float32 points, metres, camera frame (OpenCV axes).
        C: (H, W) float32 confidence; 0 marks pixels without a prediction.
        rgb: (H, W, 3) uint8 colours.
    """

    X: Tensor
    C: Tensor
    rgb: Tensor

    def held(self) -> tuple[Tensor, ...]:
        """The tensors it keeps (what its memory is; `geometry.depth_pointmap.DepthPointmap` keeps less than
        it gives)."""
        return self.X, self.C, self.rgb


@dataclass(frozen=True)
class PairPrediction:
    """One two-view forward pass F(I^i, I^j): view i is the frame being tracked, view j the keyframe.

    ``X_ab`` is view a's pointmap in view b's camera frame (the paper's X^a_b); all (H, W, 3) float32,
    confidences (H, W) float32 (0 = no prediction).
    """

    X_ii: Tensor
    C_ii: Tensor
    X_ji: Tensor
    C_ji: Tensor
    X_jj: Tensor
    C_jj: Tensor

    def scaled(self, s: Tensor) -> "PairPrediction":
        """The same pass with every pointmap multiplied by the scalar ``s`` (one gauge per pass)."""
        return PairPrediction(self.X_ii * s, self.C_ii, self.X_ji * s, self.C_ji, self.X_jj * s, self.C_jj)


@dataclass(frozen=True)
class PairPass:
    """What one pass over keyframes (i, j) says about the direction i ← j.

    Attributes:
        X_ii: (H, W, 3) keyframe i's pointmap in camera i; C_ii (H, W) its confidence.
        X_ji: (H, W, 3) keyframe j's pointmap in camera i; C_ji (H, W) its confidence.
        K: (3, 3) set when X_ii lies exactly on its pixel rays (sensor depth): matching then projects
            instead of searching.
        pixels: (M,) int64 when X_ji and C_ji hold only these pixels of j (flat v·W + u): (M, 3), (M,).
    """

    X_ii: Tensor
    C_ii: Tensor
    X_ji: Tensor
    C_ji: Tensor
    K: Tensor | None = None
    pixels: Tensor | None = None


@dataclass(frozen=True)
class Track:
    """Outcome of tracking a frame against its keyframe.

    Attributes:
        T_kf: (4, 4) float64 pose of the frame in the keyframe camera (Sim(3) as a matrix).
        ok: False when the frame is lost.
        reason: why it is lost.
        score: the keyframe criterion's value (ICP inlier fraction, or ω_k), 0..1.
        X_kk: (H, W, 3) float32 the keyframe pixels' prediction of this pass, in keyframe coordinates, which
            Eq. 2 fuses into the keyframe (two-view tracking; None for ICP, which adds nothing).
        C_kk: (H, W) float32 its confidence (None with X_kk).
        verified: False when the tracker kept a pose that nothing checked (geometry that constrains it only
            partly, and no feature support): the frame is written as unverified.
    """

    T_kf: np.ndarray
    ok: bool
    reason: str
    score: float
    X_kk: Tensor | None = None
    C_kk: Tensor | None = None
    verified: bool = True
