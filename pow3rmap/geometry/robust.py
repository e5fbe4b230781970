"""Robust (Huber) weighting shared by the tracker and the backend: IRLS weights and the robust cost.

Both take |r̂|, the absolute whitened residual, of any shape.
"""

from __future__ import annotations

import torch
from torch import Tensor


def huber_sqrt_weight(abs_whitened: Tensor, k: float) -> Tensor:
    """IRLS Huber: w = 1 for |r̂| <= k else k/|r̂|; returns sqrt(w) (same shape).

    sqrt(k / max(|r̂|, k)) in place on one buffer (``k / x`` is ``x.reciprocal() * k`` in torch).
    """
    return abs_whitened.clamp_min(k).reciprocal_().mul_(k).sqrt_()


def huber_cost(abs_whitened: Tensor, k: float) -> Tensor:
    """Σρ with the Huber ρ(a) = a²/2 (a <= k) or k·a − k²/2 (a > k), summed in float64. (...) -> () float64.

    Written as inlier part m = min(a, k) plus the linear tail, so no branch is evaluated twice.
    """
    m = abs_whitened.clamp_max(k)
    tail = (abs_whitened - m).mul_(k)  # k·(a − m)
    rho = m.mul(0.5).mul_(m).add_(tail)  # 0.5·m·m + k·(a − m), in place
    return rho.sum(dtype=torch.float64)
