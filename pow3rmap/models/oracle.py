"""The oracle predictor: the two-view pointmaps the network *should* produce, from sensor depth and GT.

An evaluation tool, not a test hack: it exercises matching, the scale site, tracking and the backend
on any real sequence with ground-truth poses, without network weights. For a pass (frame f, keyframe
k): ``X_ff`` is f's depth back-projected, ``X_kf = T_fk · X_kk`` with the GT relative pose, ``X_kk``
k's depth back-projected. Optional seeded perturbations (`OracleConfig`): an unknown global scale, a
per-pass scale error, Gaussian point noise, a fraction of outliers and random holes (pixels with
zero confidence).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..config import OracleConfig
from ..errors import DatasetError
from ..frames import Frame
from ..geometry.camera import backproject_depth
from ..types import PairPrediction, Pointmap


class OraclePredictor:
    """Exact (optionally perturbed) pointmaps from sensor depth and ground-truth poses."""

    name = "oracle"
    two_view = True  # runs two-view passes: Sim(3) tracking of matched pointmaps (paper Sec. III-C)
    needs_ground_truth = True  # every pass is built from the GT poses

    def __init__(self, cfg: OracleConfig, device: torch.device):
        self.cfg = cfg
        self.device = device
        # Perturbations are drawn on the CPU and moved, so a seed gives the same run on every device.
        self._rng = torch.Generator().manual_seed(cfg.seed)

    def keyframe_pointmap(self, frame: Frame) -> Pointmap:
        X, C = self._self_view(frame)
        s = self._pass_scale()
        X, C = self._perturb(X * s, C)
        return Pointmap(X=X, C=C, rgb=frame.on(self.device).rgb)

    def predict_pair(self, frame: Frame, keyframe: Frame) -> PairPrediction:
        X_ff, C_ff = self._self_view(frame)
        X_kk, C_kk = self._self_view(keyframe)
        T_fk = torch.from_numpy(np.linalg.inv(_gt(frame)) @ _gt(keyframe)).to(self.device, torch.float32)
        X_kf = X_kk @ T_fk[:3, :3].T + T_fk[:3, 3]
        X_kf = torch.where(C_kk[..., None] > 0, X_kf, torch.zeros_like(X_kf))  # no depth, no point
        s = self._pass_scale()
        X_ff, C_ff = self._perturb(X_ff * s, C_ff)
        X_kf, C_kf = self._perturb(X_kf * s, C_kk)
        X_kk, C_kk = self._perturb(X_kk * s, C_kk)
        return PairPrediction(X_ff, C_ff, X_kf, C_kf, X_kk, C_kk)

    # -- helpers --------------------------------------------------------------------------------

    def _self_view(self, frame: Frame) -> tuple[torch.Tensor, torch.Tensor]:
        uploaded = frame.on(self.device)
        depth, K = uploaded.depth, uploaded.K.to(torch.float32)
        C = (depth > 0).to(torch.float32) * self.cfg.confidence
        return backproject_depth(depth, K), C

    def _pass_scale(self) -> float:
        err = float(torch.randn((), generator=self._rng)) * self.cfg.scale_error if self.cfg.scale_error else 0.0
        return self.cfg.global_scale * math.exp(err)

    def _perturb(self, X: torch.Tensor, C: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        cfg, shape = self.cfg, X.shape[:-1]
        if cfg.point_noise > 0:
            X = X + cfg.point_noise * torch.randn(X.shape, generator=self._rng).to(X)
        if cfg.outlier_fraction > 0:
            direction = torch.nn.functional.normalize(torch.randn(X.shape, generator=self._rng), dim=-1).to(X)
            pick = (torch.rand(shape, generator=self._rng) < cfg.outlier_fraction).to(X.device)
            X = torch.where(pick[..., None], X + cfg.outlier_distance * direction, X)
        if cfg.hole_fraction > 0:
            # A network predicts a point at every pixel; what it can lack is confidence. Holes therefore
            # zero the confidence and keep the point (matching still sees it, the solver and map do not).
            hole = (torch.rand(shape, generator=self._rng) < cfg.hole_fraction).to(X.device)
            C = torch.where(hole, torch.zeros_like(C), C)
        return X, C


def _gt(frame: Frame) -> np.ndarray:
    if frame.pose_gt is None:
        raise DatasetError(f"frame {frame.index} ({frame.name}) has no ground-truth pose; --model oracle needs one "
                           "for every frame")
    return frame.pose_gt
