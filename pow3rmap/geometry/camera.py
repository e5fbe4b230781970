"""Pinhole camera model on batched torch tensors.

Conventions (OpenCV axes, integer pixel centres with u = column and v = row, K at the resolution of
the image it is used with) are defined in :mod:`pow3rmap.geometry`; formulas follow
docs/design.md §Geometry formulas.

Intrinsics ``K`` are (3, 3) or batched (..., 3, 3). Like ``SE3.act``, K's batch dims align with the
LEADING dims of the point/pixel tensor and the remaining dims are broadcast over: K (B, 3, 3) works
with points (B, N, 3), depth (B, H, W) or pointmaps (B, H, W, 3) without unsqueezing.

The per-point back-projection, the image-border mask and the Jacobians written out as formulas are
references the tests check the kernels against: they live in `pow3rmap.testing`.

Projection divides by z; where |z| is below the dtype's eps the divisor is replaced by eps (so
results stay finite) and the outputs there are meaningless: callers mask with ``z > z_eps``.
"""

from __future__ import annotations

import torch

Tensor = torch.Tensor

__all__ = [
    "project",
    "pixel_grid",
    "backproject_depth",
    "pixel_rays",
    "ray_constrain",
    "check_trailing",
    "check_K",
    "broadcast_intrinsics",
    "safe_z",
]


# --------------------------------------------------------------------------------------------------
# checks and intrinsics broadcasting
# --------------------------------------------------------------------------------------------------


def format_shape(shape) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ")"


def check_trailing(name: str, x: Tensor, expected: tuple[int, ...], what: str) -> None:
    """Raise ValueError unless x's shape ends with ``expected`` (shapes only: cheap)."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor for {what}, got {type(x).__name__}")
    n = len(expected)
    if x.dim() < n or tuple(x.shape[x.dim() - n :]) != expected:
        exp = format_shape(("...",) + expected)
        raise ValueError(f"{name}: expected {what} of shape {exp}, got {format_shape(tuple(x.shape))}")


def check_K(name: str, K: Tensor) -> None:
    check_trailing(name, K, (3, 3), "K")


def broadcast_intrinsics(K: Tensor, lead_ndim: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """fx, fy, cx, cy shaped to broadcast with a tensor of ``lead_ndim`` dims (left-aligned batch).

    K (..., 3, 3) with k batch dims: if k < lead_ndim, trailing singleton dims are appended so K's
    batch dims line up with the leading dims of the data; otherwise ordinary broadcasting applies.
    """
    k = K.dim() - 2
    if k < lead_ndim:
        K = K.reshape(K.shape[:-2] + (1,) * (lead_ndim - k) + (3, 3))
    return K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]


def safe_z(z: Tensor) -> Tensor:
    """z with |z| < eps replaced by eps, so divisions stay finite (results there are masked anyway)."""
    eps = torch.finfo(z.dtype).eps
    return torch.where(z.abs() < eps, torch.full_like(z, eps), z)


# --------------------------------------------------------------------------------------------------
# projection and back-projection
# --------------------------------------------------------------------------------------------------


def project(P: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """Project camera-frame points to pixels: π(P) = (fx·x/z + cx, fy·y/z + cy).

    P (..., 3), K (3, 3) or (..., 3, 3) -> (uv (..., 2), z (...)).
    """
    check_trailing("project", P, (3,), "P")
    check_K("project", K)
    fx, fy, cx, cy = broadcast_intrinsics(K, P.dim() - 1)
    x, y, z = P.unbind(dim=-1)
    inv_z = 1.0 / safe_z(z)
    uv = torch.stack([fx * x * inv_z + cx, fy * y * inv_z + cy], dim=-1)
    return uv, z


def pixel_grid(H: int, W: int, dtype: torch.dtype = torch.float32, device=None) -> Tensor:
    """Integer pixel centres: grid[v, u] = (u, v) (u = column, v = row). -> (H, W, 2)."""
    if int(H) <= 0 or int(W) <= 0:
        raise ValueError(f"pixel_grid: expected H > 0 and W > 0, got H={H}, W={W}")
    v, u = torch.meshgrid(
        torch.arange(H, dtype=dtype, device=device),
        torch.arange(W, dtype=dtype, device=device),
        indexing="ij",
    )
    return torch.stack([u, v], dim=-1)


def backproject_depth(depth: Tensor, K: Tensor) -> Tensor:
    """Back-project every pixel of a depth map. depth (..., H, W), K (3,3) or (..., 3,3) -> (..., H, W, 3).

    Invalid depth 0 gives the point (0, 0, 0) (a z = 0 point at the camera origin).
    """
    if not isinstance(depth, torch.Tensor):
        raise TypeError(f"backproject_depth: expected a torch.Tensor for depth, got {type(depth).__name__}")
    if depth.dim() < 2:
        raise ValueError(f"backproject_depth: expected depth of shape (..., H, W), got {format_shape(depth.shape)}")
    check_K("backproject_depth", K)
    H, W = depth.shape[-2:]
    grid = pixel_grid(H, W, dtype=depth.dtype, device=depth.device)  # (H, W, 2)
    fx, fy, cx, cy = broadcast_intrinsics(K, depth.dim())
    x = (grid[..., 0] - cx) / fx * depth
    y = (grid[..., 1] - cy) / fy * depth
    return torch.stack([x, y, depth], dim=-1)


def pixel_rays(H: int, W: int, K: Tensor) -> Tensor:
    """K⁻¹·[u, v, 1] of every pixel, row-major: (H·W, 3) in K's dtype and device (z = 1 on every ray)."""
    return backproject_depth(torch.ones(H, W, dtype=K.dtype, device=K.device), K).reshape(-1, 3)


def ray_constrain(X: Tensor, K: Tensor) -> Tensor:
    """Keep each point's depth z and put it on its own pixel's ray (x, y are discarded).

    X (..., H, W, 3) pointmap in the camera frame, K (3, 3) or (..., 3, 3) -> (..., H, W, 3).
    """
    check_trailing("ray_constrain", X, (3,), "X")
    if X.dim() < 3:
        raise ValueError(f"ray_constrain: expected X of shape (..., H, W, 3), got {format_shape(X.shape)}")
    check_K("ray_constrain", K)
    return backproject_depth(X[..., 2], K)
