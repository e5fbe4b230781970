"""Pinhole camera model on batched torch tensors.

Conventions (OpenCV axes, integer pixel centres with u = column and v = row, K at the resolution of
the image it is used with) are defined in :mod:`pow3rmap.geometry`; formulas follow
docs/design.md §Geometry formulas.

Intrinsics ``K`` are (3, 3) or batched (..., 3, 3). Like ``SE3.act``, K's batch dims align with the
LEADING dims of the point/pixel tensor and the remaining dims are broadcast over: K (B, 3, 3) works
with points (B, N, 3), depth (B, H, W) or pointmaps (B, H, W, 3) without unsqueezing.

Projection divides by z; where |z| is below the dtype's eps the divisor is replaced by eps (so
results stay finite) and the outputs there are meaningless: callers mask with ``z > z_eps``.
"""

from __future__ import annotations

import torch

Tensor = torch.Tensor

__all__ = [
    "project",
    "backproject",
    "pixel_grid",
    "backproject_depth",
    "project_jacobian",
    "project_log_depth_jacobian_left_sim3",
    "project_log_depth_jacobian_left_se3",
    "in_image",
    "ray_constrain",
]


# --------------------------------------------------------------------------------------------------
# checks and intrinsics broadcasting
# --------------------------------------------------------------------------------------------------


def _fmt(shape) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ")"


def _check_trailing(name: str, x: Tensor, expected: tuple[int, ...], what: str) -> None:
    """Raise ValueError unless x's shape ends with ``expected`` (shapes only: cheap)."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor for {what}, got {type(x).__name__}")
    n = len(expected)
    if x.dim() < n or tuple(x.shape[x.dim() - n :]) != expected:
        exp = _fmt(("...",) + expected)
        raise ValueError(f"{name}: expected {what} of shape {exp}, got {_fmt(tuple(x.shape))}")


def _check_K(name: str, K: Tensor) -> None:
    _check_trailing(name, K, (3, 3), "K")


def _intrinsics(K: Tensor, lead_ndim: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """fx, fy, cx, cy shaped to broadcast with a tensor of ``lead_ndim`` dims (left-aligned batch).

    K (..., 3, 3) with k batch dims: if k < lead_ndim, trailing singleton dims are appended so K's
    batch dims line up with the leading dims of the data; otherwise ordinary broadcasting applies.
    """
    k = K.dim() - 2
    if k < lead_ndim:
        K = K.reshape(K.shape[:-2] + (1,) * (lead_ndim - k) + (3, 3))
    return K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]


def _safe_z(z: Tensor) -> Tensor:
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
    _check_trailing("project", P, (3,), "P")
    _check_K("project", K)
    fx, fy, cx, cy = _intrinsics(K, P.dim() - 1)
    x, y, z = P.unbind(dim=-1)
    inv_z = 1.0 / _safe_z(z)
    uv = torch.stack([fx * x * inv_z + cx, fy * y * inv_z + cy], dim=-1)
    return uv, z


def backproject(uv: Tensor, z: Tensor, K: Tensor) -> Tensor:
    """Point at depth z on the ray of pixel uv: z·[(u - cx)/fx, (v - cy)/fy, 1].

    uv (..., 2), z (...) (broadcastable with uv[..., 0]), K (3, 3) or (..., 3, 3) -> P (..., 3).
    """
    _check_trailing("backproject", uv, (2,), "uv")
    if not isinstance(z, torch.Tensor):
        raise TypeError(f"backproject: expected a torch.Tensor for z, got {type(z).__name__}")
    _check_K("backproject", K)
    u, v = uv.unbind(dim=-1)
    try:
        lead = torch.broadcast_shapes(u.shape, z.shape)
    except RuntimeError:
        raise ValueError(
            f"backproject: z of shape {_fmt(z.shape)} does not broadcast with uv of shape "
            f"{_fmt(uv.shape)} (expected z (...) matching uv (..., 2))"
        ) from None
    fx, fy, cx, cy = _intrinsics(K, len(lead))
    x = (u - cx) / fx * z
    y = (v - cy) / fy * z
    x, y, z = torch.broadcast_tensors(x, y, z)
    return torch.stack([x, y, z], dim=-1)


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
        raise ValueError(f"backproject_depth: expected depth of shape (..., H, W), got {_fmt(depth.shape)}")
    _check_K("backproject_depth", K)
    H, W = depth.shape[-2:]
    grid = pixel_grid(H, W, dtype=depth.dtype, device=depth.device)  # (H, W, 2)
    fx, fy, cx, cy = _intrinsics(K, depth.dim())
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
    _check_trailing("ray_constrain", X, (3,), "X")
    if X.dim() < 3:
        raise ValueError(f"ray_constrain: expected X of shape (..., H, W, 3), got {_fmt(X.shape)}")
    _check_K("ray_constrain", K)
    return backproject_depth(X[..., 2], K)


def in_image(uv: Tensor, H: int, W: int, border: int = 0) -> Tensor:
    """Mask of pixels strictly inside the image: border < u < W-1-border, border < v < H-1-border.

    Strict, so bilinear sampling has all four neighbours (docs/design.md §Geometry formulas). uv (..., 2) -> (...) bool.
    """
    _check_trailing("in_image", uv, (2,), "uv")
    u, v = uv[..., 0], uv[..., 1]
    return (u > border) & (u < W - 1 - border) & (v > border) & (v < H - 1 - border)


# --------------------------------------------------------------------------------------------------
# Jacobians
# --------------------------------------------------------------------------------------------------


def project_jacobian(P: Tensor, K: Tensor) -> Tensor:
    """∂π/∂P = [[fx/z, 0, -fx·x/z²], [0, fy/z, -fy·y/z²]]. P (..., 3), K -> (..., 2, 3)."""
    _check_trailing("project_jacobian", P, (3,), "P")
    _check_K("project_jacobian", K)
    fx, fy, _, _ = _intrinsics(K, P.dim() - 1)
    x, y, z = P.unbind(dim=-1)
    inv_z = 1.0 / _safe_z(z)
    zero = torch.zeros_like(x * fx)
    row_u = [fx * inv_z, zero, -fx * x * inv_z * inv_z]
    row_v = [zero, fy * inv_z, -fy * y * inv_z * inv_z]
    rows = torch.broadcast_tensors(*row_u, *row_v)
    return torch.stack(rows, dim=-1).reshape(rows[0].shape + (2, 3))


def _measurement_jacobian_left(P: Tensor, K: Tensor, with_scale: bool, name: str) -> Tensor:
    """∂(u, v, log z)/∂P · [I | -[P]× | P] written out row by row (docs/design.md §Geometry formulas),
    so that the hot path needs no batched 3x3 @ 3x7 product. P (..., 3) -> (..., 3, 7) or (..., 3, 6) without σ."""
    _check_trailing(name, P, (3,), "P")
    _check_K(name, K)
    fx, fy, _, _ = _intrinsics(K, P.dim() - 1)
    x, y, z = P.unbind(dim=-1)
    inv_z = 1.0 / _safe_z(z)
    xb, yb = x * inv_z, y * inv_z  # normalised image coordinates x̄, ȳ
    zero = torch.zeros_like(xb * fx)
    one = torch.ones_like(zero)
    row_u = [fx * inv_z, zero, -fx * xb * inv_z, -fx * xb * yb, fx * (1.0 + xb * xb), -fx * yb]
    row_v = [zero, fy * inv_z, -fy * yb * inv_z, -fy * (1.0 + yb * yb), fy * xb * yb, fy * xb]
    row_logz = [zero, zero, inv_z, yb, -xb, zero]
    if with_scale:  # scale moves u, v not at all (P/z is scale invariant) and log z by exactly σ
        row_u, row_v, row_logz = row_u + [zero], row_v + [zero], row_logz + [one]
    entries = torch.broadcast_tensors(*row_u, *row_v, *row_logz)
    n = len(row_u)
    return torch.stack(entries, dim=-1).reshape(entries[0].shape + (3, n))


def project_log_depth_jacobian_left_sim3(P: Tensor, K: Tensor) -> Tensor:
    """Jacobian of (u, v, log z) of Exp(ξ)·P w.r.t. a LEFT Sim3 perturbation ξ = [τ, ω, σ] at ξ = 0.

    With x̄ = x/z, ȳ = y/z the rows are (docs/design.md §Geometry formulas)
    u: [fx/z, 0, -fx·x̄/z, -fx·x̄ȳ, fx(1+x̄²), -fx·ȳ, 0],
    v: [0, fy/z, -fy·ȳ/z, -fy(1+ȳ²), fy·x̄ȳ, fy·x̄, 0],
    log z: [0, 0, 1/z, ȳ, -x̄, 0, 1].
    P (..., 3) the (already transformed) camera-frame point, K (3,3) or (..., 3,3) -> (..., 3, 7).
    """
    return _measurement_jacobian_left(P, K, True, "project_log_depth_jacobian_left_sim3")


def project_log_depth_jacobian_left_se3(P: Tensor, K: Tensor) -> Tensor:
    """SE3 variant of :func:`project_log_depth_jacobian_left_sim3` (no σ column). -> (..., 3, 6)."""
    return _measurement_jacobian_left(P, K, False, "project_log_depth_jacobian_left_se3")
