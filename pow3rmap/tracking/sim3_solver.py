"""Sim(3) frame-to-keyframe pose from matched pointmaps on their rays (paper III-D; docs/tracking.md §Sim(3) solve).

Unknown: ``T_kf`` (maps frame-camera points into the keyframe camera). For every keyframe pixel n with
a match, the frame's point ``X_f[n]`` is moved into the keyframe, ``P_n = T_kf · X_f[n]``, and compared
with the keyframe's own point ``X_k[n]`` in the calibrated measurement space (u, v, log z):

    r_n = [Π_K(X_k[n]) − Π_K(P_n);  log z(X_k[n]) − log z(P_n)]          (paper Eq. 3)

whitened by 1/σ_px on u, v and 1/σ_z on log z (match confidence q ≡ 1), with an IRLS Huber weight per
whitened component. Gauss-Newton on the LEFT perturbation ``T ← Exp(δ)·T`` (conventions in
:mod:`pow3rmap.geometry`), with the rows of
:func:`~pow3rmap.testing.project_log_depth_jacobian_left_sim3` (docs/design.md §Geometry formulas)
evaluated in a structure-of-arrays layout (see ``_Problem``). Pixels are invalid where either point is non-finite
or has z <= ``cfg.min_depth``, or the prediction lands more than ``PROJECTION_MARGIN_PX`` outside
the image. Lost (ok=False, never an exception): fewer than ``cfg.min_match_fraction`` usable pixels
before solving or at the result, normal equations that do not factorise (or are singular to working
precision), a non-finite pose.

Precision: the per-pixel work runs in the inputs' dtype (float32 in the pipeline); the 7×7 normal
equations are accumulated and solved in float64, and the pose itself is kept in float64 while
iterating so that fifty float32 retractions do not add up rounding. The result has the inputs'
dtype and device.

CPU performance: the per-pixel arithmetic is that of the plain formulas, bit for bit, but driven
differently: no bool-masked selects (a scalar loop on the CPU), masks applied as exact 0/1
multiplies; the weighted Jacobian entries written straight into one float64 matrix whose Gram
matrix gives H and g; the pixels processed in cache-sized chunks (see ``_Problem``).

Host syncs (CUDA): the loop never reads a device value per iteration. Convergence and failure are
tracked as device-side flags; once the solve is done (converged or failed) the remaining iterations
leave the pose untouched, and the host reads the ``done`` flag only every ``cfg.check_every``
iterations to leave the loop. So a solve costs one sync for the lost test before solving, one per
``check_every`` iterations, and one to read the result. Because finished iterations are frozen, the
pose, ``iterations`` and ``cost`` do not depend on ``check_every``; only the wasted work does (at most
``check_every − 1`` frozen iterations). On the CPU, where reading the flag costs nothing, it is read
after every iteration whatever ``check_every`` says (as ``TrackingConfig.check_every`` documents).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import torch

import pow3rmap.device as device_module  # the module (the tests patch its functions), not the root package
from ..config import TrackingConfig
from ..geometry.camera import project
from ..geometry.lie import Sim3
from ..geometry.measurement_rows import entry_selection_matrix, write_weighted_jacobian
from ..geometry.robust import huber_cost, huber_sqrt_weight

Tensor = torch.Tensor

__all__ = ["Sim3Solution", "solve_frame_to_keyframe"]

# Predictions may land this many pixels outside the image and still count (as in the reference
# tracker): the measurement is the keyframe pixel itself, nothing is sampled at the predicted
# location, so a point that drifts slightly out during the early iterations still carries information.
PROJECTION_MARGIN_PX = 10

# Smallest Cholesky pivot² of the Jacobi-scaled (unit-diagonal) normal matrix that we accept. Its
# square root bounds σ_min/σ_max of the scaled Jacobian: 1e-5 is far below any observable geometry
# and far above the ~1e-7 float32 rounding that makes an exactly degenerate (rank-deficient) system
# look "positive definite" to a plain Cholesky.
MIN_SCALED_PIVOT_SQ = 1e-10

REASON_NOT_PD = "normal equations not positive definite"


@dataclass(frozen=True)
class Sim3Solution:
    """Outcome of one frame-to-keyframe solve.

    Attributes:
        T_kf: relative pose (unbatched Sim3, inputs' dtype and device); maps frame points into the
            keyframe camera. On failure: the last pose reached before the failure (T_init if lost
            before solving).
        ok: False when the frame is lost (too few pixels, normal equations not positive definite,
            non-finite pose).
        reason: why ``ok`` is False ('' when ok).
        iterations: Gauss-Newton iterations run (linearisations), 0 when lost before solving.
        cost: robust (Huber) cost at the returned pose, Σρ(whitened residual component); NaN when
            lost before solving.
        valid_fraction: fraction of all P pixels that contribute at the returned pose (0..1).
        T_kf_host: (4, 4) float64 numpy matrix of ``T_kf``, read with the rest of the summary.
        also: the values of the solve's ``also_read`` tensor, read in the same transfer (() without one).
    """

    T_kf: Sim3
    ok: bool
    reason: str
    iterations: int
    cost: float
    valid_fraction: float
    T_kf_host: np.ndarray | None = None
    also: tuple[float, ...] = ()


# --------------------------------------------------------------------------------------------------
# public entry point
# --------------------------------------------------------------------------------------------------


@torch.no_grad()  # a pose estimate, not a differentiable layer: no graph over fifty iterations
def solve_frame_to_keyframe(
    X_f: Tensor,
    X_k: Tensor,
    valid: Tensor,
    K: Tensor,
    H: int,
    W: int,
    T_init: Sim3,
    cfg: TrackingConfig,
    also_read: Tensor | None = None,
) -> Sim3Solution:
    """Robust Gauss-Newton for T_kf from per-keyframe-pixel correspondences.

    Host reads: on an accelerator, at most one per ``cfg.check_every`` iterations inside the loop and one for
    the result (its pose, cost, counts and ``also_read`` in one transfer); a frame with too few usable pixels
    is found in that result, after a solve whose outcome is then discarded. On the CPU, where a read costs
    nothing, that frame returns before solving and convergence is tested every iteration.

    Args:
        X_f: (P, 3) the frame's ray-constrained point matched to keyframe pixel n, frame coordinates.
        X_k: (P, 3) the keyframe's canonical ray-constrained point at pixel n, keyframe coordinates.
        valid: (P,) bool, matched pixels. Pixels with non-finite points or z <= cfg.min_depth in
            either camera are dropped as well.
        K: (3, 3) keyframe intrinsics at (H, W); P must equal H·W (n = v·W + u).
        H, W: keyframe image size, for the "projects into the image" test.
        T_init: unbatched Sim3 initial guess (e.g. the previous frame's T_kf).
        cfg: tracking settings (σ's, Huber threshold, iteration limits, tolerances, lost threshold).
        also_read: optional (k,) tensor of the caller's, brought to the host in the result's transfer
            (`Sim3Solution.also`), so that the caller needs no read of its own.

    Returns:
        Sim3Solution. Lost frames are reported with ok=False and a reason, never raised.

    Raises:
        ValueError/TypeError: malformed arguments (shapes, dtypes, a config that cannot run).
    """
    _check_arguments(X_f, X_k, valid, K, H, W, T_init, cfg)
    dtype, device = X_f.dtype, X_f.device
    X_k = X_k.to(device=device, dtype=dtype)
    K = K.to(device=device, dtype=dtype)
    num_pixels = X_f.shape[0]

    usable, X_f, X_k = _usable_pixels(X_f, X_k, valid.to(device), cfg.min_depth)
    usable_count = usable.sum()
    extra = torch.zeros(0, dtype=torch.float64, device=device) if also_read is None else \
        also_read.to(device=device, dtype=torch.float64).reshape(-1)

    T_init_matrix = T_init.to(device=device, dtype=dtype).matrix().to(torch.float64).reshape(16)

    if device_module.host_reads_are_free(device):  # skip the solve of a frame that cannot track
        start_fraction = float(usable_count) / num_pixels if num_pixels else 0.0
        if start_fraction < cfg.min_match_fraction:
            return _too_few(T_init.to(device=device, dtype=dtype), start_fraction, T_init_matrix.tolist(),
                            tuple(extra.tolist()), cfg)

    problem = _Problem(X_f, X_k, usable, K, H, W, cfg)
    T_data, iterations, failed = _gauss_newton(problem, T_init.data.to(device=device, dtype=torch.float64), cfg)

    final_cost, final_used = problem.cost_at(Sim3(T_data))
    T_kf = Sim3(T_data.to(dtype))
    summary = torch.cat([torch.stack([iterations.double(), failed.double(), final_cost, final_used.double(),
                                      torch.isfinite(T_data).all().double(), usable_count.double()]),
                         T_kf.matrix().to(torch.float64).reshape(16), T_init_matrix, extra]).tolist()  # the one read
    n_iter, was_failed, cost, used, pose_finite, start_count = summary[:6]
    T_host = np.array(summary[6:22], dtype=np.float64).reshape(4, 4)
    also = tuple(summary[38:])
    start_fraction = start_count / num_pixels if num_pixels else 0.0
    if start_fraction < cfg.min_match_fraction:
        return _too_few(T_init.to(device=device, dtype=dtype), start_fraction, summary[22:38], also, cfg)
    fraction = used / num_pixels
    reason = _failure_reason(bool(was_failed), bool(pose_finite), fraction, cfg)
    return Sim3Solution(T_kf, reason == "", reason, int(n_iter), cost, fraction, T_host, also)


def _too_few(T_init: Sim3, start_fraction: float, T_init_host: list[float], also: tuple[float, ...],
             cfg: TrackingConfig) -> Sim3Solution:
    """The lost result of a frame with too few usable pixels to start from: its pose stays ``T_init``."""
    reason = (f"too few matched pixels: {100 * start_fraction:.1f} % usable < "
              f"{100 * cfg.min_match_fraction:.1f} % required")
    return Sim3Solution(T_init, False, reason, 0, float("nan"), start_fraction,
                        np.array(T_init_host, dtype=np.float64).reshape(4, 4), also)


def _failure_reason(failed: bool, pose_finite: bool, fraction: float, cfg: TrackingConfig) -> str:
    """Why a finished solve is lost ('' when it is not): a system that was not positive definite, a
    non-finite pose, or too few pixels that project into the keyframe at the solved pose."""
    if failed:
        return REASON_NOT_PD
    if not pose_finite:
        return "non-finite pose"
    if fraction < cfg.min_match_fraction:
        return (f"too few pixels project into the keyframe after solving: {100 * fraction:.1f} % < "
                f"{100 * cfg.min_match_fraction:.1f} %")
    return ""


# --------------------------------------------------------------------------------------------------
# inputs
# --------------------------------------------------------------------------------------------------


def _check_arguments(X_f, X_k, valid, K, H, W, T_init, cfg) -> None:
    """Shape/type checks only (no device reads)."""
    for name, X in (("X_f", X_f), ("X_k", X_k)):
        if not isinstance(X, torch.Tensor) or X.dim() != 2 or X.shape[-1] != 3 or not X.is_floating_point():
            got = tuple(X.shape) if isinstance(X, torch.Tensor) else type(X).__name__
            raise ValueError(f"solve_frame_to_keyframe: expected {name} floating (P, 3), got {got}")
    if X_k.shape != X_f.shape:
        raise ValueError(f"solve_frame_to_keyframe: X_f {tuple(X_f.shape)} and X_k {tuple(X_k.shape)} differ")
    if not isinstance(valid, torch.Tensor) or valid.dtype != torch.bool or valid.shape != X_f.shape[:1]:
        got = (valid.dtype, tuple(valid.shape)) if isinstance(valid, torch.Tensor) else type(valid).__name__
        raise ValueError(f"solve_frame_to_keyframe: expected valid bool ({X_f.shape[0]},), got {got}")
    if not isinstance(K, torch.Tensor) or K.shape != (3, 3):
        raise ValueError("solve_frame_to_keyframe: expected K of shape (3, 3)")
    if int(H) * int(W) != X_f.shape[0]:
        raise ValueError(f"solve_frame_to_keyframe: P = {X_f.shape[0]} points but H·W = {int(H) * int(W)}")
    if not isinstance(T_init, Sim3) or T_init.shape != ():
        raise TypeError("solve_frame_to_keyframe: T_init must be an unbatched Sim3")
    if cfg.check_every < 1 or cfg.max_iter < 0:
        raise ValueError(f"solve_frame_to_keyframe: need check_every >= 1 and max_iter >= 0, "
                         f"got {cfg.check_every} and {cfg.max_iter}")


def _usable_pixels(X_f: Tensor, X_k: Tensor, valid: Tensor, min_depth: float) -> tuple[Tensor, Tensor, Tensor]:
    """Pixels that can ever contribute, and copies of the points with the others replaced by a
    harmless (0, 0, 1): a zero weight does not cancel a NaN or inf (0·NaN = NaN) in the sums.

    (P, 3), (P, 3), (P,) -> usable (P,) bool, X_f (P, 3), X_k (P, 3).

    Written without bool-masked selects (``torch.where`` is a scalar loop on the CPU): a point is
    finite iff (0·X)·1 = 0 (0·inf and 0·NaN are NaN; one small matmul sums the three coordinates),
    and the replacement multiplies the ``nan_to_num``-cleaned points by the 0/1 mask, which is exact.
    """
    ones = torch.ones(3, dtype=X_f.dtype, device=X_f.device)
    finite = (((X_f * 0.0) @ ones) == 0) & (((X_k * 0.0) @ ones) == 0)
    usable = valid & finite & (X_k[:, 2] > min_depth) & (X_f[:, 2] > min_depth)
    return usable, _harmless_where_unusable(X_f, usable), _harmless_where_unusable(X_k, usable)


def _harmless_where_unusable(X: Tensor, usable: Tensor) -> Tensor:
    """X (P, 3) where usable, (0, 0, 1) elsewhere: X·1 + 0 = X exactly, and cleaned·0 + (0, 0, 1)."""
    out = X.nan_to_num(0.0, 0.0, 0.0).mul_(usable.unsqueeze(-1))
    out[:, 2] += ~usable
    return out


def _vector3(a: float, b: float, c: float, like: Tensor) -> Tensor:
    """(3,) constant with ``like``'s dtype and device, made by fill kernels: ``torch.tensor([...],
    device=like.device)`` on an accelerator would be a pageable host-to-device copy, which synchronises the stream."""
    out = torch.full((3,), a, dtype=like.dtype, device=like.device)
    out[1] = b
    out[2] = c
    return out


# --------------------------------------------------------------------------------------------------
# residuals, robust weights, normal equations
# --------------------------------------------------------------------------------------------------
#
# CPU performance notes (the arithmetic per pixel is unchanged, bit for bit): ``torch.where`` with a
# bool mask is a scalar loop on the CPU, several times slower than a vectorised multiply, so masking is done
# by multiplying with the 0/1 mask after ``nan_to_num`` has made the operand finite (exact: x·1 = x,
# finite·0 = 0). The per-pixel rows are written straight into the float64 matrix of the normal
# equations (no 21-row stack, no separate conversion pass): a (3, 6, n) matrix of contiguous float64
# rows holding only the structurally non-zero entries, whose Gram matrix is one batched (6, n)·(n, 6)
# product (a (n, 6)-strided layout is slower to fill).


# Pixels per chunk of the per-pixel work on the CPU (see `_Problem`): small enough that the ~20
# intermediates of one chunk stay in the L2 cache (the full 512×384 image's do not, and every kernel
# then streams from memory), large enough that the per-kernel overhead does not dominate.
_CPU_CHUNK_PIXELS = 65536


class _Problem:
    """The fixed data of one solve and the per-iteration linearisation. All tensors on one device.

    Layout: per-pixel quantities are kept as rows of (3, P) tensors ("structure of arrays"), so every
    elementwise op runs over contiguous (P,) vectors. The (P, 3, 7) layout of
    :func:`~pow3rmap.testing.project_log_depth_jacobian_left_sim3` would cost a strided
    21-way stack per iteration (the whole solve was markedly slower on CPU with it); the rows
    below are that function's rows (docs/design.md §Geometry formulas), checked against it in the tests.

    On the CPU the pixels are processed in chunks of `_CPU_CHUNK_PIXELS` whose partial sums (float64)
    are added up: the same per-pixel arithmetic, faster for the cache (most with 1 thread; less
    with 2). Elsewhere one chunk.
    """

    def __init__(self, X_f: Tensor, X_k: Tensor, usable: Tensor, K: Tensor, H: int, W: int, cfg: TrackingConfig):
        self.points_f = X_f.T  # (3, P) view: addmm reads the transposed operand directly
        self.usable = usable
        self.focal = torch.diagonal(K)[:2].unsqueeze(-1)  # (2, 1) = (fx, fy), views: no host read
        self.centre = K[:2, 2:]  # (2, 1) = (cx, cy)
        # predictions may sit PROJECTION_MARGIN_PX outside the image: lo < u < u_hi, lo < v < v_hi
        self.lo = -float(PROJECTION_MARGIN_PX)
        u_hi, v_hi = W - 1.0 + PROJECTION_MARGIN_PX, H - 1.0 + PROJECTION_MARGIN_PX
        self.hi = torch.full_like(self.centre, u_hi)  # (2, 1) = (u_hi, v_hi), by fill kernels
        self.hi[1] = v_hi
        self.min_depth, self.huber = cfg.min_depth, cfg.huber
        uv_k, z_k = project(X_k, K)
        self.measurement = torch.cat([uv_k, torch.log(z_k)[:, None]], dim=-1).T.contiguous()  # (3, P)
        # (3, 1) square-root information on (u, v, log z) with q ≡ 1 (paper Sec. III-D)
        self.sqrt_info = _vector3(1.0 / cfg.sigma_pixel, 1.0 / cfg.sigma_pixel, 1.0 / cfg.sigma_log_depth, X_f)[:, None]
        self.focal3 = torch.cat([self.focal, torch.ones_like(self.focal[:1])])  # (3, 1) = (fx, fy, 1)
        P = X_f.shape[0]
        step = min(P, _CPU_CHUNK_PIXELS) if X_f.device.type == "cpu" else P
        self._chunks = [slice(i, min(i + step, P)) for i in range(0, P, max(step, 1))] or [slice(0, 0)]
        # Written in place every iteration (one chunk at a time); the unused slot of the log z row
        # is zeroed once.
        self._E = torch.empty(3, 6, step, dtype=torch.float64, device=X_f.device)
        self._E[2, 4] = 0.0
        self._select = entry_selection_matrix(X_f.device)

    def _residuals(self, M: Tensor, chunk: slice) -> tuple[Tensor, Tensor, Tensor]:
        """Residuals r = m − h of the pixels ``chunk`` at the pose M = [[sR, t], [0, 1]] (zero where
        unused). -> used (n,) float 0/1, residual (3, n), geometry (3, n) = (x̄, ȳ, 1/z), zero where
        unused (so that the Jacobian stays finite there).

        Every quantity of a used pixel is computed exactly as by the plain formulas; unused pixels
        (behind the camera, out of the image, non-finite) get garbage that ``nan_to_num`` and the 0/1
        mask turn into zeros, instead of being routed around by ``torch.where``.
        """
        xyz = torch.addmm(M[:3, 3:], M[:3, :3], self.points_f[:, chunk])  # P = s·R·X_f + t, rows (3, n)
        z = xyz[2]
        # isfinite(z): a huge but finite input can overflow to z = inf, whose u, v still land in the image
        in_front = (z > self.min_depth) & (z < float("inf"))  # NaN fails both
        geometry = torch.empty_like(xyz)
        inv_z = torch.reciprocal(z, out=geometry[2])  # = 1.0 / z (Tensor.__rtruediv__ is reciprocal)
        xyb = torch.mul(xyz[:2], inv_z, out=geometry[:2])  # (x̄, ȳ)
        uv = (xyb * self.focal).add_(self.centre)  # fx·x̄ + cx, fy·ȳ + cy
        inside = (uv > self.lo) & (uv < self.hi)  # NaN fails too
        used = (self.usable[chunk] & in_front & inside[0] & inside[1]).to(z.dtype)
        measurement = self.measurement[:, chunk]
        residual = torch.empty_like(xyz)
        torch.sub(measurement[:2], uv, out=residual[:2])
        torch.sub(measurement[2], torch.log(z), out=residual[2])
        residual.nan_to_num_(0.0, 0.0, 0.0).mul_(used)
        geometry.nan_to_num_(0.0, 0.0, 0.0).mul_(used)
        return used, residual, geometry

    def _pose_matrix(self, T: Sim3) -> Tensor:
        return T.to(self.points_f.dtype).matrix()  # (4, 4) [[sR, t], [0, 1]]

    def cost_at(self, T: Sim3) -> tuple[Tensor, Tensor]:
        """Robust cost () float64 and number of used pixels () int64 at T (device tensors)."""
        M = self._pose_matrix(T)
        cost, count = 0.0, 0
        for chunk in self._chunks:
            used, residual, _ = self._residuals(M, chunk)
            cost = cost + huber_cost((self.sqrt_info * residual).abs_(), self.huber)
            count = count + used.sum(dtype=torch.int64)
        return cost, count

    def linearise(self, T: Sim3) -> tuple[Tensor, Tensor, Tensor]:
        """IRLS normal equations at T. -> H (7, 7) float64, g (7,) float64, robust cost () float64.

        With A = s'·J_h (J_h = ∂h/∂ξ of the prediction h = (u, v, log z), s' the robust sqrt-
        information, zero on unused pixels) and b = s'·r, the residual's Jacobian is −A, so GN solves
        (AᵀA)·δ = Aᵀb. Both come out of one Gram matrix EᵀE of the float64 entries (see
        `write_weighted_jacobian`), accumulated in float64 like A·Aᵀ before.
        """
        M = self._pose_matrix(T)
        gram, cost = 0.0, 0.0
        for chunk in self._chunks:
            used, residual, geometry = self._residuals(M, chunk)
            abs_whitened = (self.sqrt_info * residual).abs_()
            # unused pixels have r = 0, which alone gives weight 1: the 0/1 mask zeroes them
            robust = huber_sqrt_weight(abs_whitened, self.huber).mul_(self.sqrt_info).mul_(used)  # (3, n)
            E = self._E[..., : residual.shape[1]]
            write_weighted_jacobian(E, geometry, robust * self.focal3)
            torch.mul(robust, residual, out=E[:, 5])  # b = s'·r
            gram = gram + torch.bmm(E, E.transpose(1, 2))  # (3, 6, 6): Σ_p E[r, :, p] E[r, :, p]ᵀ
            cost = cost + huber_cost(abs_whitened, self.huber)
        full = torch.einsum("rai,rab,rbj->ij", self._select, gram, self._select)  # (8, 8) over [ξ, b]
        return full[:7, :7], full[:7, 7], cost


def _solve_normal_equations(H: Tensor, g: Tensor) -> tuple[Tensor, Tensor]:
    """δ with H·δ = g by Cholesky of the Jacobi-scaled H (unit diagonal, so the pivot test is
    independent of the units of τ, ω and σ). Never raises and never syncs: the factorisation's
    ``info`` stays on the device and the two triangular solves are plain BLAS calls.

    H (7, 7) float64, g (7,) float64 -> δ (7,) (zeros when bad), bad () bool.
    """
    tiny = torch.finfo(H.dtype).tiny
    d = torch.rsqrt(torch.diagonal(H).clamp_min(tiny))  # a zero column gives a zero pivot below
    H_scaled = d[:, None] * H * d[None, :]
    L, info = torch.linalg.cholesky_ex(H_scaled)
    y = torch.linalg.solve_triangular(L, (d * g)[:, None], upper=False)
    delta = d * torch.linalg.solve_triangular(L.T, y, upper=True)[:, 0]
    min_pivot_sq = torch.diagonal(L).square().min()
    good = (info == 0) & (min_pivot_sq > MIN_SCALED_PIVOT_SQ) & torch.isfinite(delta).all()
    return torch.where(good, delta, torch.zeros_like(delta)), ~good


# --------------------------------------------------------------------------------------------------
# the loop
# --------------------------------------------------------------------------------------------------


def _gauss_newton(problem: _Problem, T_data: Tensor, cfg: TrackingConfig) -> tuple[Tensor, Tensor, Tensor]:
    """Iterate T ← Exp(δ)·T with device-side stopping (see the module docstring).

    Stopping rule (docs/tracking.md §Sim(3) solve), after every applied step: |c_prev − c|/c_prev < rel_cost_tol
    (c = cost at this step's linearisation point, c_prev the previous one; never true on the first
    step) or ‖δ‖ < step_tol. A failed factorisation stops with the pose before that step.

    T_data (8,) float64 -> (T_data (8,) float64, iterations () int64, failed () bool).
    """
    device = T_data.device
    done = torch.zeros((), dtype=torch.bool, device=device)
    failed = torch.zeros((), dtype=torch.bool, device=device)
    iterations = torch.zeros((), dtype=torch.int64, device=device)
    cost_prev = torch.full((), float("inf"), dtype=torch.float64, device=device)
    # Reading ``done`` costs a sync only on an accelerator; on the CPU it is free, so test every
    # iteration there and never run the frozen iterations (TrackingConfig.check_every).
    check_every = 1 if device_module.host_reads_are_free(device) else cfg.check_every

    for it in range(cfg.max_iter):
        H, g, cost = problem.linearise(Sim3(T_data))
        delta, bad = _solve_normal_equations(H, g)
        active = ~done
        step = active & ~bad
        T_data = torch.where(step, Sim3(T_data).retr(delta).data, T_data)
        iterations = iterations + active.long()
        failed = failed | (active & bad)
        small_change = (cost_prev - cost).abs() < cfg.rel_cost_tol * cost_prev  # inf − c = inf: False
        small_step = torch.linalg.vector_norm(delta) < cfg.step_tol
        done = done | failed | (step & (small_change | small_step))
        cost_prev = torch.where(step, cost, cost_prev)
        if (it + 1) % check_every == 0 and it + 1 < cfg.max_iter and bool(done):  # the loop's only host read
            break
    return T_data, iterations, failed
