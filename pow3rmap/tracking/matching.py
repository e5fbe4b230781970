"""Projective pointmap matching in ray space (paper Sec. III-C; docs/tracking.md §Projective matching).

For every pixel n of image 2 we look for the continuous position p in image 1 whose ray
ψ(X11(p)) = X11(p)/‖X11(p)‖ best matches the target ray ψ(X21[n]):

    p*(n) = argmin_p ‖ψ(X11(p)) − ψ(X21[n])‖²,

solved by a per-pixel 2-DoF Levenberg–Marquardt on a bilinearly sampled 9-channel image (unit ray
and its ∂/∂u, ∂/∂v), all pixels in parallel and with a fixed iteration count, so the whole call is
a handful of batched kernels with no device-to-host synchronisation.

Deliberate departures from the reference implementation (docs/design.md §Known upstream bugs):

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

CPU performance (the arithmetic is that of the plain formulas, bit for bit; only the way torch is
driven differs, see the comments at each place):

- Bool-masked selects (``torch.where``, ``masked_fill``) are scalar loops on the CPU, several times
  slower than a vectorised multiply; selections are exact arithmetic on finite operands instead: ``lerp``
  by a 0/1 weight returns exactly one of its ends, ``nan_to_num`` then a 0/1 multiply zeroes.
- The gradient image is channels-last, which grid_sample gathers faster.
- On the CPU the LM runs in chunks of pixels small enough to stay in cache, each chunk split into
  one batch row per thread (grid_sample parallelises over the batch only), with every buffer
  allocated once per chunk (`_Workspace`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..config import MatchingConfig

Tensor = torch.Tensor

__all__ = ["Matches", "ray_gradient_image", "match_projective"]

# Scharr-like derivative kernel (docs/tracking.md §Projective matching): x rows [-3 0 3], [-10 0 10], [-3 0 3], /32;
# separable as smoothing (3, 10, 3) ⊗ central difference (-1, 0, 1). Exactly the unit derivative on a
# linear ramp: (3 + 10 + 3)·2/32 = 1. The outer taps are equal, which `_scharr` uses.
_SMOOTH_OUTER, _SMOOTH_CENTRE = 3.0, 10.0
_SCHARR_NORM = 1.0 / 32.0

# Pixels per LM chunk and CPU thread (see `_cpu_blocking`; every core has its own L2 cache): the best of the
# sizes timed at 512×384 with 1 and 2 threads (a broad optimum; much smaller chunks lose to the per-kernel
# overhead; docs/performance.md §Figures behind the code).
_CPU_CHUNK_PIXELS_PER_THREAD = 32768

# LM damping schedule (docs/tracking.md §Projective matching).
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


def _unit_rays(X: Tensor, out: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Unit rays of the points, zero where a point is non-finite or has zero norm.

    X (..., 3) -> (rays (..., 3), ok (...) bool); the rays are written into ``out`` if given (any
    strides: the ray channels of the gradient image, or a transposed view of the (B, 3, P) targets,
    so that no separate copy is needed). A non-finite coordinate makes the norm NaN or inf, so
    ``ok`` (0 < ‖X‖ < inf) also rejects those points, and huge finite points whose norm overflows.

    On ok points the ray is exactly X/‖X‖. The others are divided by ‖X‖/0 = inf or NaN, which makes
    them ±0 or NaN, and ``nan_to_num`` zeroes the NaN: two passes and no bool-masked select (a slow
    scalar loop on the CPU). |X/‖X‖| <= 1, so no ok ray is touched by ``nan_to_num``.
    """
    norm = torch.linalg.vector_norm(X, dim=-1)
    ok = (norm > 0) & (norm < float("inf"))
    rays = torch.div(X, (norm / ok).unsqueeze(-1), out=out).nan_to_num_(0.0, 0.0, 0.0)
    return rays, ok


def _pad_linear(x: Tensor) -> Tensor:
    """Pad (B, H, W, C) by one pixel on H and W with linear extrapolation: x[-1] = 2·x[0] − x[1].

    Equals 2·replicate − reflect (also at the corners: 2·x[0, 0] − x[1, 1]). Reflect padding
    (upstream's choice) makes the derivative normal to the border exactly zero on the border row/column, so
    a pixel that starts there (identity start on column 0) can never leave it and one converging
    onto it gets half the true Jacobian. Linear extrapolation keeps the kernel unbiased on a ramp up
    to and including the border; interior pixels are unaffected. Written on slices of the channels-
    last layout, so the (B, H, W, 9) image is built without any transpose copy.
    """
    B, H, W, C = x.shape
    out = x.new_empty(B, H + 2, W + 2, C)
    out[:, 1:-1, 1:-1] = x
    out[:, 0, 1:-1] = 2.0 * x[:, 0] - x[:, 1]
    out[:, -1, 1:-1] = 2.0 * x[:, -1] - x[:, -2]
    out[:, 1:-1, 0] = 2.0 * x[:, :, 0] - x[:, :, 1]
    out[:, 1:-1, -1] = 2.0 * x[:, :, -1] - x[:, :, -2]
    out[:, 0, 0] = 2.0 * x[:, 0, 0] - x[:, 1, 1]
    out[:, 0, -1] = 2.0 * x[:, 0, -1] - x[:, 1, -2]
    out[:, -1, 0] = 2.0 * x[:, -1, 0] - x[:, -2, 1]
    out[:, -1, -1] = 2.0 * x[:, -1, -1] - x[:, -2, -2]
    return out


def _scharr(padded: Tensor, along: int, out: Tensor) -> Tensor:
    """Scharr derivative of (B, H+2, W+2, C) padded by one, along dim ``along`` (1 = v, 2 = u).

    -> out (B, H, W, C). The separable kernel on shifted slices rather than a conv2d: no kernel
    tensor has to be copied to the device (a blocking host-to-device copy on CUDA), and it is the
    same cross-correlation term for term: central difference d along ``along``, then
    ((3·d₋ + 10·d₀) + 3·d₊)/32 across.

    Two savings, both exact: the 1/32 is folded into the weights (a power of two, so scaling
    commutes with rounding, barring subnormal derivatives), and 3/32·d is computed once for both
    outer taps, which are the same array shifted: 4 full-image kernels instead of 6.
    """
    across = 3 - along
    n = padded.shape[along]
    diff = padded.narrow(along, 2, n - 2) - padded.narrow(along, 0, n - 2)
    m = diff.shape[across]
    outer = (_SMOOTH_OUTER * _SCHARR_NORM) * diff
    centre = (_SMOOTH_CENTRE * _SCHARR_NORM) * diff
    torch.add(outer.narrow(across, 0, m - 2), centre.narrow(across, 1, m - 2), out=out)
    return out.add_(outer.narrow(across, 2, m - 2))


def ray_gradients_into(image: Tensor) -> Tensor:
    """Fill channels 3-8 of image (B, H, W, 9) with ∂/∂u and ∂/∂v of its unit rays (channels 0-2).

    Channels last: ``.permute(0, 3, 1, 2)`` of it is a channels-last (B, 9, H, W) image, whose nine
    values per pixel are adjacent, which makes grid_sample's CPU kernel faster. The
    derivatives are written straight into their channels (no concatenation pass).
    """
    padded = _pad_linear(image[..., 0:3])
    _scharr(padded, along=2, out=image[..., 3:6])
    _scharr(padded, along=1, out=image[..., 6:9])
    return image


def ray_gradient_image(X: Tensor) -> Tensor:
    """Unit rays of a pointmap and their image derivatives.

    X (B, H, W, 3) -> (B, 9, H, W): channels 0-2 the unit ray X/‖X‖, 3-5 its ∂/∂u (along columns),
    6-8 its ∂/∂v (along rows), by the 1/32-normalised Scharr-like kernels (docs/tracking.md §Projective matching).
    The one-pixel padding extrapolates linearly instead of reflecting (see `_pad_linear`: reflection zeroes the
    border derivative); interior pixels are exactly those kernels'. Non-finite or zero-norm points are
    given a zero ray before differentiation.
    """
    _check_pointmap("ray_gradient_image", X)
    image = X.new_empty(*X.shape[:3], 9)
    _unit_rays(X, out=image[..., 0:3])
    return ray_gradients_into(image).permute(0, 3, 1, 2).contiguous()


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
    row = torch.div(n, W, rounding_mode="floor")
    u = (n - row * W).to(like.dtype)  # = n mod W (floor convention), without a second integer division
    v = row.to(like.dtype)
    return u.clamp(0, W - 1), v.clamp(0, H - 1)


def _cpu_blocking(B: int, P: int, device: torch.device) -> tuple[int, int]:
    """(k, C): each image's pixels are cut into k parallel rows, processed in C sequential chunks.

    Two CPU-only reasons, neither of which changes a value (pixels never interact in the LM):
    - k: grid_sample's CPU kernel parallelises over the batch dimension only, so one image samples
      on one core. With k rows per image (one per thread, all sampling the same image through a
      stride-0 view) every thread works.
    - C: one LM iteration is ~40 elementwise kernels, all memory-bound; on the full 512×384 image
      their working set (~40 MB) streams from memory, on chunks of ~32k pixels per thread it mostly
      stays in the L2 caches, and the matching runs faster. Smaller chunks lose to kernel
      overhead.
    On CUDA (and for B > 1, where the batch already feeds grid_sample's threads) k = 1, and C = 1
    everywhere but the CPU.
    """
    if device.type != "cpu":
        return 1, 1
    threads = torch.get_num_threads()
    k = threads if B == 1 and threads > 1 else 1
    C = max(1, -(-B * P // (_CPU_CHUNK_PIXELS_PER_THREAD * threads)))
    return k, C


def _sample(image: Tensor, grid: Tensor) -> Tensor:
    """Bilinear sample of image (N, C, H, W) at the normalised grid (N, 2, Q) -> (N, C, Q).

    With align_corners=True, pixel centre k maps to 2k/(size−1) − 1 (see `_Workspace.grid_of`), so
    sampling is exactly bilinear between integer pixel centres; 'border' padding keeps the last
    row/column reachable without mixing in zeros when rounding puts a coordinate a hair past the
    edge. The grid is passed planar ((N, 1, Q, 2) with the coordinate axis strided), which
    grid_sample reads as fast as an interleaved one, so u and v are never interleaved.
    """
    planar = grid.transpose(1, 2).unsqueeze(1)  # (N, 1, Q, 2) view
    out = F.grid_sample(image, planar, mode="bilinear", padding_mode="border", align_corners=True)
    return out.squeeze(2)


# Rows of the per-pixel LM terms (N, 7, Q), ordered so that every use is a block of adjacent rows:
# (b, c) and (cost, ru, rv) are produced by one product each, (c, a) pairs with (ru, rv) and b with
# (rv, ru) in the 2×2 solve (ru is stored twice for that).
_B, _C, _A, _COST, _RU, _RV, _RU2 = range(7)


class _Workspace:
    """Every per-pixel buffer of one LM run over (N, Q) pixels, allocated once and reused by all
    iterations through ``out=`` and in-place ops.

    Why: one LM iteration is ~40 small kernels; allocating each result anew hands them cold memory,
    reused buffers stay in the cache (a measurable share of the CPU matching). Only grid_sample's output is
    allocated per call (it has no ``out=``).
    """

    def __init__(self, image: Tensor, uv: Tensor, lambda_init: float):
        N, _, Q = uv.shape
        H, W = image.shape[-2:]
        self.upper = (W - 1, H - 1)  # clamp bounds of u and v
        self.scale = _pair(2.0 / (W - 1), 2.0 / (H - 1), uv)  # pixel -> normalised grid coordinates
        empty = uv.new_empty
        self.grid = empty(N, 2, Q)
        self.scratch = empty(N, 3, 3, Q)  # channel products before their sums
        self.norm = empty(N, 1, Q)
        self.terms, self.terms_new = empty(N, 7, Q), empty(N, 7, Q)
        self.uv_new = empty(N, 2, Q)
        self.step_tmp = empty(N, 2, Q)
        self.ca, self.det, self.det_tmp = empty(N, 2, Q), empty(N, Q), empty(N, Q)
        self.lam = torch.full_like(uv[:, 0], lambda_init)
        self.on_accept = torch.full_like(self.lam, _LAMBDA_ON_ACCEPT)
        self.on_reject = torch.full_like(self.lam, _LAMBDA_ON_REJECT)
        self.factor = empty(N, Q)
        self.accept = empty(N, Q)  # 1.0 where the candidate lowers the cost, else 0.0

    def grid_of(self, uv: Tensor) -> Tensor:
        """uv (N, 2, Q) pixels -> grid (N, 2, Q) = uv·2/(size−1) − 1 (into the grid buffer)."""
        return torch.mul(uv, self.scale, out=self.grid).sub_(1.0)


def _normal_equation_terms(sample: Tensor, targets: Tensor, out: Tensor, ws: _Workspace) -> Tensor:
    """Everything LM needs from one sample, so that accept/reject selects 7 numbers, not 9 channels.

    sample (N, 9, Q) bilinear samples of [ray, ∂ray/∂u, ∂ray/∂v] (CONSUMED: its ray channels are
    overwritten by the error), targets (N, 3, Q) unit rays -> out (N, 7, Q) = [JᵀJ_uv, JᵀJ_vv,
    JᵀJ_uu, cost, Jᵀe_u, Jᵀe_v, Jᵀe_u] (rows `_B` …) with e = r̂ − t, r̂ the re-normalised sampled
    ray, cost = ‖e‖² and J = [∂ray/∂u ∂ray/∂v] (3×2; the derivative of the re-normalisation is
    ignored, docs/tracking.md §Projective matching). A zero sampled ray (all four neighbours invalid) stays zero,
    so its cost is ~1 and it never converges.

    With e written over the ray channels, the sample is the 3-vector block [e, ∂ray/∂u, ∂ray/∂v], so
    e·[e, gu, gv] and gv·[gu, gv] are one broadcast product and one channel sum each, landing
    directly in their rows of the output (no stack).
    """
    N, _, Q = sample.shape
    scratch = ws.scratch  # (N, 3, 3, Q): products, before their channel sums
    ray = sample[:, 0:3]
    norm = _channel_sum(torch.mul(ray, ray, out=scratch[:, 0]), out=ws.norm[:, 0]).sqrt_()
    e = ray.div_(norm.clamp_min_(torch.finfo(ray.dtype).tiny).unsqueeze(1)).sub_(targets)
    vectors = sample.view(N, 3, 3, Q)  # [e, gu, gv]
    gu, gv = vectors[:, 1], vectors[:, 2]
    products = torch.mul(vectors[:, 1:], gv.unsqueeze(1), out=scratch[:, 0:2])
    _channel_sum(products, out=out[:, _B : _C + 1])  # gu·gv, gv·gv
    _channel_sum(torch.mul(gu, gu, out=scratch[:, 0]), out=out[:, _A])
    products = torch.mul(vectors, e.unsqueeze(1), out=scratch)
    _channel_sum(products, out=out[:, _COST : _RV + 1])  # e·e, gu·e, gv·e
    out[:, _RU2] = out[:, _RU]
    return out


def _channel_sum(products: Tensor, out: Tensor) -> Tensor:
    """Sum over the 3-long channel axis (dim −2) of (…, 3, Q) into out (…, Q).

    Written as (p0 + p1) + p2, the order in which ``sum(dim=-2)`` adds them (bit-identical), because
    torch's reduction kernel over a 3-long outer axis is slower than two elementwise adds on the CPU (and
    vector_norm over it much slower still).
    """
    return torch.add(products[..., 0, :], products[..., 1, :], out=out).add_(products[..., 2, :])


def _damped_step(terms: Tensor, lam: Tensor, out: Tensor, ws: _Workspace) -> Tensor:
    """Solve (JᵀJ + λI)·δ = −Jᵀe per pixel in closed form (2×2 inverse by the determinant).

    terms (N, 7, Q) from `_normal_equation_terms`, lam (N, Q) -> out = δ = (δu, δv) (N, 2, Q).
    Where the determinant is not positive (no texture in the ray field, or float rounding of a
    near-singular system) the step is zero rather than inf/NaN. Both components are computed as one
    two-row block: δ = [b·rv − (c+λ)·ru, b·ru − (a+λ)·rv]/det (= −(…)/det exactly: IEEE subtraction
    is antisymmetric, so the negation costs no kernel).
    """
    b = terms[:, _B]
    ca = torch.add(terms[:, _C : _A + 1], lam.unsqueeze(1), out=ws.ca)  # (c + λ, a + λ)
    det = torch.mul(ca[:, 1], ca[:, 0], out=ws.det).sub_(torch.mul(b, b, out=ws.det_tmp))
    torch.mul(b.unsqueeze(1), terms[:, _RV : _RU2 + 1], out=out)
    out.sub_(torch.mul(ca, terms[:, _RU : _RV + 1], out=ws.step_tmp))
    return out.mul_(_inverse_where_positive(det, out=ws.det_tmp).unsqueeze(1))


def _inverse_where_positive(det: Tensor, out: Tensor) -> Tensor:
    """1/det where det > 0, else 0: ``torch.where(det > 0, 1/det, 0)`` without its scalar CPU loop.

    (det > 0)/det, with the comparison written as 1.0/0.0 floats (a bool result is slower), is
    1/det where positive, ±0 where negative and NaN where det is ±0 or NaN, which ``nan_to_num``
    zeroes (keeping ±inf, as 1/det of a subnormal det would be).
    """
    positive = torch.gt(det, 0.0, out=out)
    return positive.div_(det).nan_to_num_(nan=0.0, posinf=float("inf"), neginf=float("-inf"))


def _levenberg_marquardt(
    image: Tensor, targets: Tensor, uv: Tensor, cfg: MatchingConfig
) -> tuple[Tensor, Tensor]:
    """Per-pixel LM over a fixed number of iterations (docs/tracking.md §Projective matching).

    image (N, 9, H, W), targets (N, 3, Q), uv (N, 2, Q) start (updated in place) -> (uv, cost (N, Q));
    cost is the squared ray error at the returned position. The N rows are images or blocks of one
    image's pixels (`_cpu_blocking`); pixels never interact. The terms at the current position are
    carried over from the previous candidate evaluation, so each iteration costs one grid_sample
    instead of two, with identical arithmetic.

    Accept/reject selects with ``lerp`` by an exact 0/1 weight (every operand is finite) instead of
    ``torch.where``: bit-identical, and vectorised on the CPU, where ``where`` is a scalar loop.
    """
    ws = _Workspace(image, uv, cfg.lambda_init)
    terms, terms_new, lam, accept = ws.terms, ws.terms_new, ws.lam, ws.accept
    _normal_equation_terms(_sample(image, ws.grid_of(uv)), targets, terms, ws)
    for _ in range(cfg.max_iter):  # fixed count: no data-dependent exit, hence no host sync
        uv_new = _damped_step(terms, lam, ws.uv_new, ws).add_(uv)  # uv + δ, clamped to the image:
        uv_new[:, 0].clamp_(0, ws.upper[0])
        uv_new[:, 1].clamp_(0, ws.upper[1])
        _normal_equation_terms(_sample(image, ws.grid_of(uv_new)), targets, terms_new, ws)
        torch.lt(terms_new[:, _COST], terms[:, _COST], out=accept)
        uv.lerp_(uv_new, accept.unsqueeze(1))
        terms.lerp_(terms_new, accept.unsqueeze(1))
        lam.mul_(torch.lerp(ws.on_reject, ws.on_accept, accept, out=ws.factor))  # λ·0.1 / λ·10
    return uv, terms[:, _COST]


def _pair(a: float, b: float, like: Tensor) -> Tensor:
    """(1, 2, 1) constant [a, b] in ``like``'s dtype/device, made by fill kernels: ``torch.tensor``
    on CUDA would be a pageable host-to-device copy, which synchronises."""
    out = torch.full((1, 2, 1), a, dtype=like.dtype, device=like.device)
    out[:, 1] = b
    return out


def _blocked_lm(
    image: Tensor, targets: Tensor, uv: Tensor, cfg: MatchingConfig
) -> tuple[Tensor, Tensor]:
    """`_levenberg_marquardt` on all pixels, in the CPU blocking of `_cpu_blocking`.

    image (B, 9, H, W), targets (B, 3, P), uv (B, 2, P) (updated in place) -> (uv (B, 2, P), cost
    (B, P)). Chunk c, row j of image b holds the pixels (c·k + j)·q + i, i < q, so every chunk is a
    strided VIEW of the full arrays (no copies; uv is updated through it). P is padded with copies of
    pixel 0 to k·C·q pixels where it does not divide.
    """
    B, _, P = targets.shape
    k, C = _cpu_blocking(B, P, targets.device)
    if k == 1 and C == 1:
        return _levenberg_marquardt(image, targets, uv, cfg)
    q = -(-P // (k * C))
    pad = k * C * q - P
    if pad:
        targets = torch.cat([targets, targets[..., :1].expand(-1, -1, pad)], dim=-1)
        uv = torch.cat([uv, uv[..., :1].expand(-1, -1, pad)], dim=-1)
    if k > 1:  # B == 1: every row samples the same image (a stride-0 view, no copy)
        image = image.expand(k, -1, -1, -1)
    cost = uv.new_empty(B, 1, k * C * q)

    def chunk(x: Tensor, c: int) -> Tensor:  # (B, ch, k·C·q) -> (B·k, ch, q) view (B == 1 or k == 1)
        return x.view(B, x.shape[1], C, k, q)[:, :, c].transpose(1, 2).view(B * k, x.shape[1], q)

    for c in range(C):
        _, cost_c = _levenberg_marquardt(image, chunk(targets, c), chunk(uv, c), cfg)
        chunk(cost, c)[:, 0] = cost_c
    return uv[..., :P], cost[:, 0, :P]


# --------------------------------------------------------------------------------------------------
# public entry point
# --------------------------------------------------------------------------------------------------


def _gather_points(points_flat: Tensor, idx: Tensor) -> Tensor:
    """points_flat (B, P, C) at linear indices idx (B, Q) -> (B, Q, C).

    As one row gather (index_select) on the flattened (B·P, C) table: the same values as
    ``torch.gather`` with an expanded index, faster on CPU.
    """
    B, P, C = points_flat.shape
    if B > 1:
        idx = idx + torch.arange(B, device=idx.device).unsqueeze(1) * P
    return points_flat.reshape(B * P, C).index_select(0, idx.reshape(-1)).view(B, -1, C)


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
    points1, points2 = X11.reshape(B, P, 3), X21.reshape(B, P, 3)

    image = X11.new_empty(B, H, W, 9)  # [ray, ∂ray/∂u, ∂ray/∂v] per pixel
    _, ok1 = _unit_rays(points1, out=image[..., 0:3].view(B, P, 3))
    image = ray_gradients_into(image).permute(0, 3, 1, 2)  # channels-last (B, 9, H, W)
    targets = X21.new_empty(B, 3, P)  # channel-first like grid_sample's output
    _, ok2 = _unit_rays(points2, out=targets.transpose(1, 2))

    u0, v0 = _initial_position(init_idx, B, H, W, like=X11)
    uv, cost = _blocked_lm(image, targets, torch.stack([u0, v0], dim=1), cfg)
    u, v = uv.unbind(dim=1)

    # Pixel centres are at integers, so the nearest pixel is the rounded position (not floor).
    idx = torch.round(v).long() * W + torch.round(u).long()
    converged = cost < cfg.converged
    # The raw points serve the 3D gate: where either is not ok (the only place they could be
    # non-finite) the match is invalid whatever the distance.
    distance = torch.linalg.vector_norm(_gather_points(points1, idx) - points2, dim=-1)
    point1_ok = torch.gather(ok1, 1, idx)
    valid = converged & ok2 & point1_ok & (distance < cfg.max_distance)
    return Matches(idx=idx, valid=valid, uv=torch.stack([u, v], dim=-1), converged=converged)
