"""Projective pointmap matching in ray space (paper Sec. III-C, ``tracking_backend_spec.md`` §5).

For every pixel n of image 2 we look for the continuous position p in image 1 whose ray
ψ(X11(p)) = X11(p)/‖X11(p)‖ best matches the target ray ψ(X21[n]):

    p*(n) = argmin_p ‖ψ(X11(p)) − ψ(X21[n])‖²,

solved by a per-pixel 2-DoF Levenberg–Marquardt on a bilinearly sampled 9-channel image (unit ray
and its ∂/∂u, ∂/∂v), all pixels in parallel and with a fixed iteration count, so the whole call is
a handful of batched kernels with no device-to-host synchronisation.

Deliberate departures from the reference implementation (spec §14 item 8):

- The integer pixel is the ROUNDED continuous position (pixel centres sit at integers), not the
  truncated one.
- The position is clamped to the full image [0, W−1]×[0, H−1] and sampled with ``padding_mode=
  'border'``, and the ray derivatives are padded by linear extrapolation rather than reflection
  (which would make them zero across the border), so border pixels are reachable.
- The 3D test ``‖X11[p(n)] − X21[n]‖ < max_distance`` is evaluated at the FINAL integer pixel.
- ``converged`` is the final cost below the threshold (the cost of the position actually returned).
- Non-finite or zero-norm points are sanitised to zero rays before any sampling (NaN/inf from a
  network never reaches the optimiser) and are never valid matches.

Conventions (integer pixel centres, (u, v) = (column, row), n = v·W + u) are in
:mod:`pow3rmap.geometry`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..config import MatchingConfig

Tensor = torch.Tensor

__all__ = ["Matches", "ray_gradient_image", "match_projective"]

# Scharr-like derivative kernel (spec §2.4): x-kernel rows [-3 0 3], [-10 0 10], [-3 0 3], times 1/32;
# separable as smoothing (3, 10, 3) ⊗ central difference (-1, 0, 1). Exactly the unit derivative on a
# linear ramp: (3 + 10 + 3)·2/32 = 1.
_SMOOTH = (3.0, 10.0, 3.0)
_SCHARR_NORM = 1.0 / 32.0

# LM damping schedule (spec §5.2).
_LAMBDA_ON_ACCEPT = 0.1
_LAMBDA_ON_REJECT = 10.0


@dataclass(frozen=True)
class Matches:
    """Correspondences from the pixels of image 2 into image 1 (P = H·W, n = v·W + u).

    Attributes:
        idx: (B, P) int64, for each pixel n of image 2 the linear index of its matched pixel of
            image 1 (the rounded converged position; always inside the image, also where invalid).
        valid: (B, P) bool, converged AND both points finite and non-zero AND within the 3D gate.
        uv: (B, P, 2) float, the converged continuous position (u, v) in image 1.
        converged: (B, P) bool, final squared ray error below ``MatchingConfig.converged``
            (before the 3D gate).
    """

    idx: Tensor
    valid: Tensor
    uv: Tensor
    converged: Tensor

    @property
    def valid_fraction(self) -> Tensor:
        """(B,) float, fraction of image-2 pixels with a valid match (a tensor: no host sync)."""
        return self.valid.to(self.uv.dtype).mean(dim=-1)


# --------------------------------------------------------------------------------------------------
# preparation
# --------------------------------------------------------------------------------------------------


def _check_pointmap(name: str, X: Tensor) -> None:
    if not isinstance(X, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(X).__name__}")
    if X.dim() != 4 or X.shape[-1] != 3:
        raise ValueError(f"{name}: expected a pointmap of shape (B, H, W, 3), got {tuple(X.shape)}")
    if not X.is_floating_point():
        raise TypeError(f"{name}: expected a floating-point pointmap, got {X.dtype}")
    H, W = X.shape[1], X.shape[2]
    if H < 2 or W < 2:  # the padding and the 2/(W-1) grid normalisation need two pixels per axis
        raise ValueError(f"{name}: expected H >= 2 and W >= 2, got H={H}, W={W}")


def _sanitised_points(X: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Points with non-finite entries or zero norm replaced by 0, plus their unit rays.

    X (..., 3) -> (points (..., 3), rays (..., 3), ok (...) bool). Invalid points give zero rays.
    """
    finite = torch.isfinite(X).all(dim=-1)
    points = torch.where(finite.unsqueeze(-1), X, torch.zeros_like(X))
    norm = torch.linalg.vector_norm(points, dim=-1)
    ok = finite & (norm > 0) & torch.isfinite(norm)  # huge finite points can overflow the norm
    safe_norm = torch.where(ok, norm, torch.ones_like(norm))
    rays = torch.where(ok.unsqueeze(-1), points / safe_norm.unsqueeze(-1), torch.zeros_like(points))
    points = torch.where(ok.unsqueeze(-1), points, torch.zeros_like(points))
    return points, rays, ok


def _pad_linear(x: Tensor) -> Tensor:
    """Pad (B, C, H, W) by one pixel with linear extrapolation: x[-1] = 2·x[0] − x[1].

    Equals 2·replicate − reflect. Reflect padding (spec §2.4) makes the derivative normal to the
    border exactly zero on the border row/column, so a pixel that starts there (identity start on
    column 0) can never leave it and one converging onto it gets half the true Jacobian. Linear
    extrapolation keeps the kernel unbiased on a ramp up to and including the border; interior
    pixels are unaffected.
    """
    pad = (1, 1, 1, 1)
    return 2.0 * F.pad(x, pad, mode="replicate") - F.pad(x, pad, mode="reflect")


def _scharr_along_last_axis(padded: Tensor) -> Tensor:
    """Scharr derivative along the last axis of a tensor padded by one on its last two axes.

    (..., H+2, W+2) -> (..., H, W). Written as the separable kernel on shifted slices rather than a
    conv2d: no kernel tensor has to be copied to the device (a blocking host-to-device copy on CUDA),
    and it is the same cross-correlation term for term.
    """
    diff = padded[..., 2:] - padded[..., :-2]  # (..., H+2, W) central difference along u
    a, b, c = _SMOOTH
    smoothed = a * diff[..., :-2, :] + b * diff[..., 1:-1, :] + c * diff[..., 2:, :]
    return smoothed * _SCHARR_NORM


def _ray_gradients(rays_chw: Tensor) -> Tensor:
    """(B, 3, H, W) unit rays -> (B, 9, H, W) = [ray, ∂ray/∂u, ∂ray/∂v] (spec §2.4 kernels)."""
    padded = _pad_linear(rays_chw)
    grad_u = _scharr_along_last_axis(padded)
    grad_v = _scharr_along_last_axis(padded.transpose(-1, -2)).transpose(-1, -2)  # the transposed kernel
    return torch.cat([rays_chw, grad_u, grad_v], dim=1)


def ray_gradient_image(X: Tensor) -> Tensor:
    """Unit rays of a pointmap and their image derivatives.

    X (B, H, W, 3) -> (B, 9, H, W): channels 0-2 the unit ray X/‖X‖, 3-5 its ∂/∂u (along columns),
    6-8 its ∂/∂v (along rows), by the 1/32-normalised Scharr-like kernels of spec §2.4. The one-pixel
    padding extrapolates linearly instead of reflecting (see `_pad_linear`: reflection zeroes the
    border derivative); interior pixels are exactly the spec's. Non-finite or zero-norm points are
    given a zero ray before differentiation.
    """
    _check_pointmap("ray_gradient_image", X)
    _, rays, _ = _sanitised_points(X)
    return _ray_gradients(rays.permute(0, 3, 1, 2).contiguous())


# --------------------------------------------------------------------------------------------------
# Levenberg–Marquardt in ray space
# --------------------------------------------------------------------------------------------------


def _initial_position(init_idx: Tensor | None, B: int, H: int, W: int, like: Tensor) -> tuple[Tensor, Tensor]:
    """Start (u, v), each (B, P) in ``like``'s dtype/device: identity or the given linear indices."""
    P = H * W
    if init_idx is None:
        n = torch.arange(P, device=like.device).expand(B, P)
    else:
        if not isinstance(init_idx, torch.Tensor) or init_idx.shape != (B, P):
            shape = tuple(init_idx.shape) if isinstance(init_idx, torch.Tensor) else type(init_idx).__name__
            raise ValueError(f"match_projective: expected init_idx of shape ({B}, {P}), got {shape}")
        if init_idx.dtype.is_floating_point or init_idx.dtype == torch.bool:
            raise TypeError(f"match_projective: expected integer init_idx, got {init_idx.dtype}")
        if init_idx.device != like.device:  # a silent copy would be a host-device sync on CUDA
            raise ValueError(
                f"match_projective: init_idx is on {init_idx.device}, the pointmaps on {like.device}"
            )
        n = init_idx.to(torch.int64)
    # Out-of-range indices are not an error (that would need a sync): the clamp below absorbs them.
    u = (n % W).to(like.dtype)
    v = torch.div(n, W, rounding_mode="floor").to(like.dtype)
    return u.clamp(0, W - 1), v.clamp(0, H - 1)


def _sample(image: Tensor, u: Tensor, v: Tensor) -> Tensor:
    """Bilinear sample of image (B, C, H, W) at continuous pixels u, v (B, P) -> (B, C, P).

    With align_corners=True, pixel centre k maps to 2k/(size−1) − 1, so sampling is exactly bilinear
    between integer pixel centres; 'border' padding keeps the last row/column reachable without
    mixing in zeros when rounding puts a coordinate a hair past the edge.
    """
    H, W = image.shape[-2:]
    grid = torch.stack([u * (2.0 / (W - 1)) - 1.0, v * (2.0 / (H - 1)) - 1.0], dim=-1)
    out = F.grid_sample(image, grid.unsqueeze(1), mode="bilinear", padding_mode="border", align_corners=True)
    return out.squeeze(2)


def _normal_equation_terms(sample: Tensor, targets: Tensor) -> Tensor:
    """Everything LM needs from one sample, so that accept/reject selects 6 numbers, not 9 channels.

    sample (B, 9, P) bilinear samples of [ray, ∂ray/∂u, ∂ray/∂v], targets (B, 3, P) unit rays ->
    (B, 6, P) = [cost, JᵀJ_uu, JᵀJ_uv, JᵀJ_vv, Jᵀe_u, Jᵀe_v] with e = r̂ − t, r̂ the re-normalised
    sampled ray, cost = ‖e‖² and J = [∂ray/∂u ∂ray/∂v] (3×2; the derivative of the re-normalisation
    is ignored, spec §5.2). A zero sampled ray (all four neighbours invalid) stays zero, so its cost
    is ~1 and it never converges.

    Channel sums are written as (x·y).sum(1), not vector_norm: torch's generic norm reduction over
    a 3-long strided axis is an order of magnitude slower on CPU.
    """
    ray, gu, gv = sample[:, 0:3], sample[:, 3:6], sample[:, 6:9]
    norm = (ray * ray).sum(dim=1, keepdim=True).sqrt()
    e = ray / norm.clamp_min(torch.finfo(ray.dtype).tiny) - targets
    terms = [e * e, gu * gu, gu * gv, gv * gv, gu * e, gv * e]
    return torch.stack([t.sum(dim=1) for t in terms], dim=1)


def _damped_step(terms: Tensor, lam: Tensor) -> tuple[Tensor, Tensor]:
    """Solve (JᵀJ + λI)·δ = −Jᵀe per pixel in closed form (2×2 inverse by the determinant).

    terms (B, 6, P) from `_normal_equation_terms`, lam (B, P) -> (δu, δv), each (B, P). Where the
    determinant is not positive (no texture in the ray field, or float rounding of a near-singular
    system) the step is zero rather than inf/NaN.
    """
    _, a, b, c, ru, rv = terms.unbind(dim=1)
    a = a + lam
    c = c + lam
    det = a * c - b * b
    solvable = det > 0
    inv_det = torch.where(solvable, det.reciprocal(), 0.0)  # inf where det == 0 is discarded here
    du = -(c * ru - b * rv) * inv_det
    dv = -(a * rv - b * ru) * inv_det
    return du, dv


def _levenberg_marquardt(
    image: Tensor, targets: Tensor, u: Tensor, v: Tensor, cfg: MatchingConfig
) -> tuple[Tensor, Tensor, Tensor]:
    """Per-pixel LM over a fixed number of iterations (spec §5.2).

    image (B, 9, H, W), targets (B, 3, P), u, v (B, P) start -> (u, v, cost), each (B, P); cost is
    the squared ray error at the returned position. The terms at the current position are carried
    over from the previous candidate evaluation, so each iteration costs one grid_sample instead of
    two, with identical arithmetic.
    """
    H, W = image.shape[-2:]
    terms = _normal_equation_terms(_sample(image, u, v), targets)
    lam = torch.full_like(u, cfg.lambda_init)
    for _ in range(cfg.max_iter):  # fixed count: no data-dependent exit, hence no host sync
        du, dv = _damped_step(terms, lam)
        u_new = (u + du).clamp(0, W - 1)
        v_new = (v + dv).clamp(0, H - 1)
        terms_new = _normal_equation_terms(_sample(image, u_new, v_new), targets)
        accept = terms_new[:, 0] < terms[:, 0]
        u = torch.where(accept, u_new, u)
        v = torch.where(accept, v_new, v)
        terms = torch.where(accept.unsqueeze(1), terms_new, terms)
        lam = torch.where(accept, lam * _LAMBDA_ON_ACCEPT, lam * _LAMBDA_ON_REJECT)
    return u, v, terms[:, 0]


# --------------------------------------------------------------------------------------------------
# public entry point
# --------------------------------------------------------------------------------------------------


def _gather_points(points_flat: Tensor, idx: Tensor) -> Tensor:
    """points_flat (B, P, C) at linear indices idx (B, Q) -> (B, Q, C)."""
    return torch.gather(points_flat, 1, idx.unsqueeze(-1).expand(-1, -1, points_flat.shape[-1]))


def match_projective(
    X11: Tensor, X21: Tensor, cfg: MatchingConfig, init_idx: Tensor | None = None
) -> Matches:
    """Match every pixel of image 2 to a pixel of image 1 by projective search in ray space.

    Args:
        X11: (B, H, W, 3) image 1's pointmap in frame 1.
        X21: (B, H, W, 3) image 2's pointmap expressed in frame 1 (same dtype, device and H, W).
        cfg: iterations, initial damping, convergence threshold (squared ray error) and 3D gate (m).
        init_idx: (B, P) int64 warm start, P = H·W: for each pixel of image 2 a linear index into
            image 1 (tracking passes the previous frame's ``Matches.idx``); None = identity mapping.

    Returns:
        `Matches` with idx (B, P) int64, valid (B, P) bool, uv (B, P, 2) in X11's dtype and
        converged (B, P) bool, all on X11's device. No host-device synchronisation happens inside.
    """
    _check_pointmap("match_projective: X11", X11)
    _check_pointmap("match_projective: X21", X21)
    if X21.shape != X11.shape:
        raise ValueError(
            f"match_projective: X11 {tuple(X11.shape)} and X21 {tuple(X21.shape)} differ in shape"
        )
    if X21.dtype != X11.dtype or X21.device != X11.device:
        raise ValueError(
            f"match_projective: X11 ({X11.dtype}, {X11.device}) and X21 ({X21.dtype}, {X21.device}) "
            "must share dtype and device"
        )
    B, H, W, _ = X11.shape
    P = H * W

    points1, rays1, ok1 = _sanitised_points(X11.reshape(B, P, 3))
    points2, rays2, ok2 = _sanitised_points(X21.reshape(B, P, 3))
    image = _ray_gradients(rays1.transpose(1, 2).reshape(B, 3, H, W))
    targets = rays2.transpose(1, 2).contiguous()  # (B, 3, P): channel-first like grid_sample's output

    u0, v0 = _initial_position(init_idx, B, H, W, like=rays1)
    u, v, cost = _levenberg_marquardt(image, targets, u0, v0, cfg)

    # Pixel centres are at integers, so the nearest pixel is the rounded position (not floor).
    idx = torch.round(v).long() * W + torch.round(u).long()
    converged = cost < cfg.converged
    distance = torch.linalg.vector_norm(_gather_points(points1, idx) - points2, dim=-1)
    point1_ok = torch.gather(ok1, 1, idx)
    valid = converged & ok2 & point1_ok & (distance < cfg.max_distance)
    return Matches(idx=idx, valid=valid, uv=torch.stack([u, v], dim=-1), converged=converged)
