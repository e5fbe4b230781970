"""Building Pow3R's optional prior inputs from raw sensor data (paper Sec. III-B; docs/network.md §Priors).

* intrinsics K -> ``known_rays`` (B, 3, H, W): K⁻¹·[x, y, 1]ᵀ at integer pixel indices (no +0.5);
* depth (metres, 0/NaN/inf/negative = hole) -> ``known_depth`` (B, 2, H, W):
  [depth / mean(valid depth), valid], each view normalised on its own, zeros when nothing is valid;
* relative pose (camera 2 in camera 1's frame, C1⁻¹·C2) -> ``known_pose`` (B, 4, 4) with a
  unit-norm translation (divided by max(1e-5, ‖t‖)). Give the same pose to both views.
"""

from __future__ import annotations

import numpy as np
import torch

from .pow3r_config import NetworkInputError


def _as_tensor(x, name: str, device) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        t = x
    else:
        try:
            t = torch.from_numpy(np.asarray(x))
        except TypeError as e:
            raise NetworkInputError(f"make_priors: {name} must be an array, got {type(x).__name__} ({e})") from None
    if not (t.is_floating_point() or t.dtype in (torch.uint8, torch.int16, torch.int32, torch.int64, torch.uint16)):
        raise NetworkInputError(f"make_priors: {name} must hold numbers, got dtype {t.dtype}")
    return t.to(device if device is not None else t.device)


def _batched(t: torch.Tensor, name: str, tail: int, what: str) -> torch.Tensor:
    if t.ndim == tail:
        return t[None]
    if t.ndim != tail + 1:
        raise NetworkInputError(f"make_priors: {name} must be {what} or a batch of them, got shape {tuple(t.shape)}")
    return t


def rays_from_intrinsics(K: torch.Tensor, shape: tuple[int, int]) -> torch.Tensor:
    """K (B, 3, 3) -> (B, 3, H, W) float32 rays K⁻¹·[x, y, 1]ᵀ at integer pixel indices."""
    H, W = shape
    Kinv = torch.linalg.inv(K.to(torch.float64))  # (B, 3, 3); fp64 then cast: the result is float32 anyway
    ys, xs = torch.meshgrid(
        torch.arange(H, dtype=torch.float64, device=K.device),
        torch.arange(W, dtype=torch.float64, device=K.device),
        indexing="ij",
    )
    pix = torch.stack([xs, ys, torch.ones_like(xs)], dim=0).reshape(3, H * W)  # (3, H·W)
    return (Kinv @ pix).reshape(-1, 3, H, W).to(torch.float32)


def depth_prior(depth: torch.Tensor) -> torch.Tensor:
    """depth (B, H, W) in any unit -> (B, 2, H, W) float32 [depth / mean valid depth, valid mask]."""
    d = depth.to(torch.float32)
    d = torch.where(torch.isfinite(d) & (d > 0), d, torch.zeros_like(d))  # NaN, ±inf, ≤0 are holes
    valid = d > 0
    count = valid.sum(dim=(1, 2), keepdim=True)
    # fp64 accumulation: the fp32 result is then the correctly rounded mean (what upstream's mean gives).
    mean = (d.sum(dim=(1, 2), keepdim=True, dtype=torch.float64) / count.clamp(min=1)).to(torch.float32)
    # With no valid pixel, d is all zeros and stays so (no division by zero: the mean is clamped).
    normalised = torch.where(count > 0, d / torch.where(count > 0, mean, torch.ones_like(mean)), d)
    return torch.stack([normalised, valid.to(torch.float32)], dim=1)


def pose_prior(rel_pose: torch.Tensor) -> torch.Tensor:
    """(B, 4, 4) camera-2-in-camera-1 pose -> (B, 4, 4) float32 with translation scaled to unit norm."""
    P = rel_pose.to(torch.float32).clone()
    t = P[:, :3, 3]
    P[:, :3, 3] = t / t.norm(dim=-1, keepdim=True).clamp(min=1e-5)
    return P


def make_priors(depth=None, K=None, rel_pose=None, shape: tuple[int, int] | None = None, device=None) -> dict:
    """The optional Pow3R view keys built from raw arrays (numpy or torch).

    Args:
        depth: (H, W) or (B, H, W) depth map; 0, NaN, ±inf and negative values are holes.
        K: (3, 3) or (B, 3, 3) pinhole intrinsics of the image actually fed (after resize/crop).
        rel_pose: (4, 4) or (B, 4, 4) pose of camera 2 in camera 1's frame, C1⁻¹·C2.
        shape: (H, W) of the image; required with K alone, checked against depth otherwise.
        device: where the tensors go (default: the inputs' device, CPU for numpy).
    Returns:
        A dict with ``known_depth`` (B, 2, H, W), ``known_rays`` (B, 3, H, W) and ``known_pose``
        (B, 4, 4), each present only when its source was given; all float32.
    Raises:
        NetworkInputError: wrong shapes, a missing shape, or inconsistent batch sizes.
    """
    out: dict[str, torch.Tensor] = {}
    batch = None
    if depth is not None:
        d = _batched(_as_tensor(depth, "depth", device), "depth", 2, "an (H, W) map")
        if shape is not None and tuple(d.shape[-2:]) != tuple(shape):
            raise NetworkInputError(f"make_priors: depth has shape {tuple(d.shape[-2:])} but shape={tuple(shape)}")
        shape = tuple(d.shape[-2:])
        out["known_depth"] = depth_prior(d)
        batch = d.shape[0]
    if K is not None:
        k = _batched(_as_tensor(K, "K", device), "K", 2, "a 3×3 matrix")
        if tuple(k.shape[-2:]) != (3, 3):
            raise NetworkInputError(f"make_priors: K must be 3×3, got shape {tuple(k.shape)}")
        if shape is None:
            raise NetworkInputError("make_priors: rays from K need the image size: pass shape=(H, W)")
        out["known_rays"] = rays_from_intrinsics(k, (int(shape[0]), int(shape[1])))
        batch = _check_batch(batch, k.shape[0])
    if rel_pose is not None:
        p = _batched(_as_tensor(rel_pose, "rel_pose", device), "rel_pose", 2, "a 4×4 matrix")
        if tuple(p.shape[-2:]) != (4, 4):
            raise NetworkInputError(f"make_priors: rel_pose must be 4×4, got shape {tuple(p.shape)}")
        out["known_pose"] = pose_prior(p)
        _check_batch(batch, p.shape[0])
    return out


def _check_batch(batch, b):
    if batch is not None and batch != b:
        raise NetworkInputError(f"make_priors: inconsistent batch sizes ({batch} and {b})")
    return b
