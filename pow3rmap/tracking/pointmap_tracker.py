"""Frame → keyframe tracking from a two-view pass (paper Sec. III-C/D): match, solve Sim(3), score ω.

Given the (already scaled) pass F(I^f, I^k): projective matching finds, for every keyframe pixel n,
the frame pixel whose ray explains ``X^k_f[n]`` (warm-started from the previous frame's matches, reset
on a new keyframe); the Sim(3) solver aligns the frame's ray-constrained points ``R_K(X^f_f)`` at those
pixels to the keyframe's canonical ``R_K(X̃^k_k)``; and ω_k says whether the frame should become a
keyframe. The keyframe's own prediction ``X^k_f`` is moved into the keyframe frame for fusion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..config import MatchingConfig, TrackingConfig
from ..geometry.camera import ray_constrain
from ..geometry.lie import Sim3
from ..mapping.keyframes import Keyframe
from ..types import PairPrediction
from .matching import match_projective
from .sim3_solver import solve_frame_to_keyframe


@dataclass(frozen=True)
class PointmapTrack:
    """Result of tracking one frame against its keyframe.

    Attributes:
        T_kf: (4, 4) float64 Sim(3) matrix mapping frame points into the keyframe camera.
        ok: False when the frame is lost (too few matches, singular system, non-finite pose).
        reason: why it is lost ('' otherwise).
        omega: ω_k = min(fraction of keyframe pixels matched, fraction of distinct frame pixels hit).
        X_kk: (H, W, 3) the keyframe pixels' prediction of this pass, in keyframe coordinates.
        C_kk: (H, W) its confidence.
    """

    T_kf: np.ndarray
    ok: bool
    reason: str
    omega: float
    X_kk: torch.Tensor
    C_kk: torch.Tensor


class PointmapTracker:
    """Stateful only in the matching warm start (the previous frame's matches against this keyframe)."""

    def __init__(self, tracking: TrackingConfig, matching: MatchingConfig):
        self.tracking, self.matching = tracking, matching
        self._warm_idx: torch.Tensor | None = None

    def reset(self) -> None:
        """Forget the warm start (a new keyframe: matching starts from the identity mapping)."""
        self._warm_idx = None

    def track(self, pred: PairPrediction, keyframe: Keyframe, T_kf_init: np.ndarray) -> PointmapTrack:
        """Track the frame of ``pred`` (view i) against ``keyframe`` (view j of the pass)."""
        H, W = pred.X_ii.shape[:2]
        P = H * W
        device = pred.X_ii.device
        # Matching uses the raw network pointmaps (rays of X^f_f against rays of X^k_f).
        matches = match_projective(pred.X_ii[None], pred.X_ji[None], self.matching, init_idx=self._warm_idx)
        self._warm_idx = matches.idx
        idx, matched = matches.idx[0], matches.valid[0]
        C_kf_canon = keyframe.pointmap.C.reshape(P)
        usable = matched & (pred.C_ii.reshape(P)[idx] > 0) & (C_kf_canon > 0)

        K = torch.as_tensor(keyframe.K, dtype=pred.X_ii.dtype, device=device)
        X_f = ray_constrain(pred.X_ii, K).reshape(P, 3)[idx]
        X_k = ray_constrain(keyframe.pointmap.X, K).reshape(P, 3)
        T_init = Sim3.from_matrix(torch.as_tensor(T_kf_init, dtype=torch.float64, device=device))
        # ω_k (matched fraction and distinct frame pixels hit), read with the solve's result: one transfer.
        hit = torch.zeros(P, device=device).scatter_reduce_(0, idx, matched.float(), reduce="amax")
        omega = torch.minimum(matched.float().mean(), hit.mean())
        solution = solve_frame_to_keyframe(X_f, X_k, usable, K, H, W, T_init, self.tracking,
                                           also_read=omega[None])

        X_kk = solution.T_kf.to(dtype=pred.X_ji.dtype).act(pred.X_ji.reshape(P, 3)).reshape(H, W, 3)
        return PointmapTrack(solution.T_kf_host, solution.ok, solution.reason, solution.also[0], X_kk, pred.C_ji)
