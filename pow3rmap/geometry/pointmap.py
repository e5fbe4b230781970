"""Pure functions on pointmaps: the scale site (paper Eq. 1) and per-pixel fusion (paper Eq. 2)."""

from __future__ import annotations

import torch


def depth_scale_factor(X: torch.Tensor, Z: torch.Tensor, min_pixels: int = 50, clip: float = 10.0) -> torch.Tensor:
    """The scale site: one scalar that brings a self-view pointmap to the sensor's metric depth.

    ``s = exp(mean_p log(clip(r_p, r̄/clip, clip·r̄)))`` with ``r_p = Z[p] / z(X[p])`` over pixels with
    valid sensor depth and positive predicted depth, ``r̄`` their median. The geometric mean minimises
    the squared log-depth residuals the solvers use; the clip pulls back ratios more than ``clip``×
    from the median. With fewer than ``min_pixels`` valid pixels the pass stays unscaled (s = 1).
    Computed on the device without a host sync.

    Args:
        X: (H, W, 3) self-view pointmap.  Z: (H, W) sensor depth in metres (0 or NaN = invalid).
    Returns:
        () tensor, the factor to multiply the pass's pointmaps by.
    """
    if X.shape[:-1] != Z.shape or X.shape[-1] != 3:
        raise ValueError(f"expected X (H, W, 3) and Z (H, W), got {tuple(X.shape)} and {tuple(Z.shape)}")
    z = X[..., 2]
    valid = torch.isfinite(Z) & (Z > 0) & torch.isfinite(z) & (z > 0)
    ratio = torch.where(valid, Z / torch.where(valid, z, torch.ones_like(z)), torch.nan)
    median = torch.nanmedian(ratio)
    clipped = torch.clamp(ratio, median / clip, median * clip)
    log_mean = torch.nanmean(torch.log(clipped))
    enough = valid.sum() >= min_pixels
    return torch.where(enough & torch.isfinite(log_mean), torch.exp(log_mean), torch.ones_like(log_mean))


def fuse_most_confident(
    X_keep: torch.Tensor, C_keep: torch.Tensor, X_new: torch.Tensor, C_new: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per pixel, keep the most confident prediction received (paper Eq. 2), not a running average.

    Each pass carries its own scale factor, so averaging would average scale errors into the keyframe.

    Args:
        X_keep, X_new: (H, W, 3) in the same (keyframe) frame.  C_keep, C_new: (H, W).
    Returns:
        the fused (X, C).
    """
    better = (C_new > C_keep) & torch.isfinite(X_new).all(dim=-1)
    return torch.where(better[..., None], X_new, X_keep), torch.where(better, C_new, C_keep)
