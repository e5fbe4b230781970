"""Lie groups SO(3), SE(3) and Sim(3) on batched torch tensors.

Conventions (storage layouts, tangent ordering, LEFT updates, T_AB naming, Open3D's extrinsic) are
defined once in :mod:`pow3rmap.geometry`; the Sim(3) formulas are summarised in
docs/design.md §Geometry formulas and were implemented from the math.

Every function is pure torch, works for float32 and float64 on any device and broadcasts over any
number of leading ("batch") dimensions without Python loops.

Broadcasting rules
------------------
- Group-group operations (``T1 * T2``) broadcast batch shapes the usual (right-aligned) torch way.
- ``T.act(X)`` aligns the pose batch dims with the LEADING dims of ``X``: a pose of batch shape
  ``(B,)`` acts on points ``(B, 3)``, ``(B, N, 3)`` or ``(B, H, W, 3)``; the remaining point dims are
  broadcast over. If ``X`` has fewer leading dims than the pose batch, ordinary broadcasting applies
  (e.g. poses ``(B,)`` acting on one point ``(3,)`` give ``(B, 3)``).
"""

from __future__ import annotations

from typing import Union

import numpy as np
import torch

Tensor = torch.Tensor

__all__ = [
    "quat_multiply",
    "quat_conjugate",
    "quat_rotate",
    "quat_to_matrix",
    "matrix_to_quat",
    "skew",
    "so3_exp",
    "so3_log",
    "sim3_W_coefficients",
    "SE3",
    "Sim3",
    "act_jacobian_left",
    "open3d_extrinsic",
    "pose_from_open3d_extrinsic",
]


# --------------------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------------------


def _check_last_dims(name: str, x: Tensor, expected: tuple[int, ...], what: str) -> None:
    """Raise ValueError unless ``x.shape`` ends with ``expected`` (cheap: shapes only)."""
    n = len(expected)
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor for {what}, got {type(x).__name__}")
    if x.dim() < n or tuple(x.shape[-n:]) != expected:
        exp = "(..., " + ", ".join(str(e) for e in expected) + ")"
        raise ValueError(f"{name}: expected {what} of shape {exp}, got {tuple(x.shape)}")


def _branch_eps(dtype: torch.dtype) -> float:
    """Threshold below which the closed forms are replaced by their series expansions.

    eps^(1/3) (6e-6 in float64, 5e-3 in float32): below it the O(θ²) truncation of the series,
    weighted by the θ that multiplies the coefficient in W, stays under eps; above it the closed
    forms lose at most eps in W·τ (the cancellation error is scaled back by θ and θ²).
    """
    return float(torch.finfo(dtype).eps) ** (1.0 / 3.0)


def _cross(a: Tensor, b: Tensor) -> Tensor:
    """Broadcasting cross product over the last dim (..., 3)."""
    a, b = torch.broadcast_tensors(a, b)
    return torch.linalg.cross(a, b, dim=-1)


def _dot(a: Tensor, b: Tensor) -> Tensor:
    """Broadcasting dot product over the last dim, keeping it: (..., 1)."""
    return (a * b).sum(dim=-1, keepdim=True)


# --------------------------------------------------------------------------------------------------
# quaternions (Hamilton, x y z w)
# --------------------------------------------------------------------------------------------------


def quat_multiply(q1_xyzw: Tensor, q2_xyzw: Tensor) -> Tensor:
    """Hamilton product ``q1 ⊗ q2`` (rotation by q2 first, then q1). (..., 4) x (..., 4) -> (..., 4)."""
    _check_last_dims("quat_multiply", q1_xyzw, (4,), "q1_xyzw")
    _check_last_dims("quat_multiply", q2_xyzw, (4,), "q2_xyzw")
    v1, w1 = q1_xyzw[..., :3], q1_xyzw[..., 3:]
    v2, w2 = q2_xyzw[..., :3], q2_xyzw[..., 3:]
    w = w1 * w2 - _dot(v1, v2)
    v = w1 * v2 + w2 * v1 + _cross(v1, v2)
    return torch.cat([v, w], dim=-1)


def quat_conjugate(q_xyzw: Tensor) -> Tensor:
    """Conjugate (= inverse for unit quaternions). (..., 4) -> (..., 4)."""
    _check_last_dims("quat_conjugate", q_xyzw, (4,), "q_xyzw")
    return torch.cat([-q_xyzw[..., :3], q_xyzw[..., 3:]], dim=-1)


def quat_rotate(q_xyzw: Tensor, v: Tensor) -> Tensor:
    """Rotate vectors by UNIT quaternions: R(q)·v. (..., 4), (..., 3) -> (..., 3), broadcasting.

    Uses v' = v + w·t + u×t with t = 2·u×v (two cross products, no 3x3 matrix).
    """
    _check_last_dims("quat_rotate", q_xyzw, (4,), "q_xyzw")
    _check_last_dims("quat_rotate", v, (3,), "v")
    u, w = q_xyzw[..., :3], q_xyzw[..., 3:]
    t = 2.0 * _cross(u, v)
    return v + w * t + _cross(u, t)


def quat_to_matrix(q_xyzw: Tensor) -> Tensor:
    """Rotation matrix of a quaternion. (..., 4) -> (..., 3, 3).

    The quaternion need not be exactly unit: dividing by |q|² makes R orthonormal for any q ≠ 0.
    """
    _check_last_dims("quat_to_matrix", q_xyzw, (4,), "q_xyzw")
    x, y, z, w = q_xyzw.unbind(dim=-1)
    s = 2.0 / (q_xyzw * q_xyzw).sum(dim=-1)
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz = s * x * y, s * x * z, s * y * z
    wx, wy, wz = s * w * x, s * w * y, s * w * z
    rows = [
        1.0 - (yy + zz), xy - wz, xz + wy,
        xy + wz, 1.0 - (xx + zz), yz - wx,
        xz - wy, yz + wx, 1.0 - (xx + yy),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(q_xyzw.shape[:-1] + (3, 3))


def matrix_to_quat(R: Tensor) -> Tensor:
    """Unit quaternion of a rotation matrix, with w >= 0. (..., 3, 3) -> (..., 4).

    Shepperd's method: of the four algebraically equivalent formulas, use per element the one whose
    divisor (4·max(|w|, |x|, |y|, |z|)) is largest, so no division by a small number ever happens.
    Slightly non-orthonormal inputs are tolerated (the result is renormalised).
    """
    _check_last_dims("matrix_to_quat", R, (3, 3), "R")
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]

    # 4·w², 4·x², 4·y², 4·z² (up to the non-orthonormality of R)
    four_sq = torch.stack(
        [
            1.0 + r00 + r11 + r22,
            1.0 + r00 - r11 - r22,
            1.0 - r00 + r11 - r22,
            1.0 - r00 - r11 + r22,
        ],
        dim=-1,
    )
    # Row k of `candidates` is 4·q_k·q (xyzw), built from the entries of R without any division;
    # dividing by 2·|q_k| gives ±q. Rows are named after the component k that is divided out.
    tiny = torch.finfo(R.dtype).tiny
    root = torch.sqrt(four_sq.clamp_min(tiny))  # 2·|q_k|; clamped so unselected branches stay finite
    cand_w = torch.stack([r21 - r12, r02 - r20, r10 - r01, four_sq[..., 0]], dim=-1)
    cand_x = torch.stack([four_sq[..., 1], r01 + r10, r02 + r20, r21 - r12], dim=-1)
    cand_y = torch.stack([r01 + r10, four_sq[..., 2], r12 + r21, r02 - r20], dim=-1)
    cand_z = torch.stack([r02 + r20, r12 + r21, four_sq[..., 3], r10 - r01], dim=-1)
    candidates = torch.stack([cand_w, cand_x, cand_y, cand_z], dim=-2)  # (..., 4 branches, 4 xyzw)
    candidates = candidates / root.unsqueeze(-1)  # each row is now 2·sign·q

    best = four_sq.argmax(dim=-1, keepdim=True)  # (..., 1)
    index = best.unsqueeze(-1).expand(best.shape[:-1] + (1, 4))
    q = torch.gather(candidates, -2, index).squeeze(-2)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., 3:] < 0, -q, q)


def skew(v: Tensor) -> Tensor:
    """Cross-product matrix [v]× with [v]×·a = v × a. (..., 3) -> (..., 3, 3)."""
    _check_last_dims("skew", v, (3,), "v")
    x, y, z = v.unbind(dim=-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(v.shape[:-1] + (3, 3))


# --------------------------------------------------------------------------------------------------
# SO(3) exp / log on quaternions
# --------------------------------------------------------------------------------------------------


def so3_exp(omega: Tensor) -> Tensor:
    """Quaternion of the rotation vector ω (angle |ω|, axis ω/|ω|). (..., 3) -> (..., 4) q_xyzw."""
    _check_last_dims("so3_exp", omega, (3,), "omega")
    eps = _branch_eps(omega.dtype)
    theta2 = (omega * omega).sum(dim=-1, keepdim=True)
    small = theta2 < eps * eps
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))  # safe for autograd
    half = 0.5 * theta
    imag_exact = torch.sin(half) / theta
    real_exact = torch.cos(half)
    # Taylor series of sin(θ/2)/θ and cos(θ/2) (docs/design.md §Geometry formulas), exact to eps below the threshold
    imag_series = 0.5 - theta2 / 48.0 + theta2 * theta2 / 3840.0
    real_series = 1.0 - theta2 / 8.0 + theta2 * theta2 / 384.0
    imag = torch.where(small, imag_series, imag_exact)
    real = torch.where(small, real_series, real_exact)
    return torch.cat([imag * omega, real], dim=-1)


def so3_log(q_xyzw: Tensor) -> Tensor:
    """Rotation vector of a quaternion, angle in [0, π]. (..., 4) -> (..., 3).

    q and -q give the same result (w is made non-negative first). The quaternion need not be exactly
    unit: atan2 and the ratio below are invariant to its norm.
    """
    _check_last_dims("so3_log", q_xyzw, (4,), "q_xyzw")
    q = torch.where(q_xyzw[..., 3:] < 0, -q_xyzw, q_xyzw)
    v, w = q[..., :3], q[..., 3:]
    eps = _branch_eps(q.dtype)
    n2 = (v * v).sum(dim=-1, keepdim=True)
    small = n2 < (eps * eps) * (n2 + w * w)
    n = torch.sqrt(torch.where(small, torch.ones_like(n2), n2))  # safe for autograd
    factor_exact = 2.0 * torch.atan2(n, w) / n
    # 2·atan(n/w)/n = (2/w)·(1 - n²/(3w²) + ...) for small n/w (w ≈ |q| there, never 0)
    w_safe = torch.where(small, w, torch.ones_like(w))
    factor_series = (2.0 / w_safe) * (1.0 - n2 / (3.0 * w_safe * w_safe))
    return torch.where(small, factor_series, factor_exact) * v


# --------------------------------------------------------------------------------------------------
# Sim(3)/SE(3) translation Jacobian W = C·I + A·[φ]× + B·[φ]×²
# --------------------------------------------------------------------------------------------------


def sim3_W_coefficients(sigma: Tensor, theta2: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Coefficients (A, B, C) of W(σ, φ) = C·I + A·[φ]× + B·[φ]×² (docs/design.md §Geometry formulas).

    ``theta2`` is |φ|² (squared so that no sqrt is needed at 0). W = ∫₀¹ e^{σu}·exp(u[φ]×) du maps
    the tangent translation τ to the group translation t = W·τ. Four regions:
    θ≈0 and σ≈0: Taylor series in both; θ≈0: closed forms in σ; σ≈0: the general A, B (regular at
    σ = 0 when θ > 0) with C's Taylor series; general: closed forms. ``1 - s·cosθ`` is evaluated as
    ``2·sin²(θ/2) - expm1(σ)·cosθ`` to avoid cancellation near the origin. (...), (...) -> 3 x (...).
    """
    eps = _branch_eps(sigma.dtype)
    one = torch.ones_like(sigma)
    small_sigma = sigma.abs() < eps
    small_theta = theta2 < eps * eps
    sigma2 = sigma * sigma
    sigma_s = torch.where(small_sigma, one, sigma)  # safe divisors: unselected branches stay finite
    theta2_s = torch.where(small_theta, one, theta2)
    theta = torch.sqrt(theta2_s)

    expm1 = torch.expm1(sigma_s)  # s - 1, accurate for small σ
    s = expm1 + 1.0
    C_series = 1.0 + sigma / 2.0 + sigma2 / 6.0 + sigma2 * sigma / 24.0
    C = torch.where(small_sigma, C_series, expm1 / sigma_s)

    # general closed forms (need θ > 0; σ may be 0, so the unguarded σ is used)
    expm1_full = torch.expm1(sigma)
    sin_t, cos_t = torch.sin(theta), torch.cos(theta)
    a = (expm1_full + 1.0) * sin_t  # s·sinθ
    one_minus_b = 2.0 * torch.sin(0.5 * theta) ** 2 - expm1_full * cos_t  # 1 - s·cosθ
    c = theta2_s + sigma2
    A_general = (a * sigma + one_minus_b * theta) / (theta * c)
    B_general = (C - (a * theta - one_minus_b * sigma) / c) / theta2_s

    # θ → 0 limits (σ not small)
    A_theta0 = (sigma_s * s - expm1) / (sigma_s * sigma_s)
    B_theta0 = (0.5 * s * sigma_s * sigma_s + expm1 - sigma_s * s) / (sigma_s**3)

    # θ → 0 and σ → 0: ∫ e^{σu} sin(uθ)/θ du and ∫ e^{σu}(1 - cos uθ)/θ² du to second order
    A_series = 0.5 + sigma / 3.0 + sigma2 / 8.0 - theta2 / 24.0
    B_series = 1.0 / 6.0 + sigma / 8.0 + sigma2 / 20.0 - theta2 / 120.0

    A = torch.where(small_theta, torch.where(small_sigma, A_series, A_theta0), A_general)
    B = torch.where(small_theta, torch.where(small_sigma, B_series, B_theta0), B_general)
    return A, B, C


def _W_apply(sigma: Tensor, phi: Tensor, tau: Tensor) -> Tensor:
    """W(σ, φ)·τ without forming W. (...), (..., 3), (..., 3) -> (..., 3)."""
    A, B, C = sim3_W_coefficients(sigma, (phi * phi).sum(dim=-1))
    phi_x_tau = _cross(phi, tau)
    return C[..., None] * tau + A[..., None] * phi_x_tau + B[..., None] * _cross(phi, phi_x_tau)


def _W_solve(sigma: Tensor, phi: Tensor, t: Tensor) -> Tensor:
    """τ with W(σ, φ)·τ = t. W is invertible for |φ| < 2π, and log returns |φ| <= π."""
    A, B, C = sim3_W_coefficients(sigma, (phi * phi).sum(dim=-1))
    K = skew(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    W = C[..., None, None] * eye + A[..., None, None] * K + B[..., None, None] * (K @ K)
    batch = torch.broadcast_shapes(W.shape[:-2], t.shape[:-1])
    return torch.linalg.solve(W.expand(batch + (3, 3)), t.expand(batch + (3,)))


# --------------------------------------------------------------------------------------------------
# SE(3) and Sim(3)
# --------------------------------------------------------------------------------------------------


def _batch_shape_from_args(batch_shape: tuple) -> tuple[int, ...]:
    """Accept ``identity(2, 3)`` as well as ``identity((2, 3))``."""
    if len(batch_shape) == 1 and isinstance(batch_shape[0], (tuple, list, torch.Size)):
        return tuple(batch_shape[0])
    return tuple(int(b) for b in batch_shape)


class _SimilarityBase:
    """Shared storage handling: ``data`` (..., storage_size) = [t (3), q_xyzw (4), (s)]."""

    storage_size: int = 0
    dof: int = 0

    def __init__(self, data: Tensor):
        name = type(self).__name__
        _check_last_dims(name, data, (self.storage_size,), "data")
        if not data.is_floating_point():
            raise ValueError(f"{name}: expected floating-point data, got {data.dtype}")
        self.data = data

    # --- storage views ----------------------------------------------------------------------------
    @property
    def translation(self) -> Tensor:
        """(..., 3); since T·0 = t this is the position of the frame's origin."""
        return self.data[..., 0:3]

    @property
    def quat_xyzw(self) -> Tensor:
        """(..., 4) unit quaternion, Hamilton, w last."""
        return self.data[..., 3:7]

    @property
    def scale(self) -> Tensor:
        """(...) scale s (ones for SE3)."""
        raise NotImplementedError

    @property
    def rotation_matrix(self) -> Tensor:
        """(..., 3, 3)."""
        return quat_to_matrix(self.quat_xyzw)

    @property
    def shape(self) -> torch.Size:
        """Batch shape (storage dim excluded)."""
        return self.data.shape[:-1]

    @property
    def dtype(self) -> torch.dtype:
        return self.data.dtype

    @property
    def device(self) -> torch.device:
        return self.data.device

    def __len__(self) -> int:
        if self.data.dim() == 1:
            raise TypeError(f"len() of an unbatched {type(self).__name__}")
        return self.data.shape[0]

    def __getitem__(self, index):
        """Index the batch dims, e.g. ``T[0]``, ``T[:, 1:]``, ``T[mask]``, ``T[..., 0]``."""
        if not isinstance(index, tuple):
            index = (index,)
        return type(self)(self.data[index + (slice(None),)])

    def to(self, *args, **kwargs):
        """Same as ``Tensor.to`` (device and/or dtype)."""
        return type(self)(self.data.to(*args, **kwargs))

    def __repr__(self) -> str:
        head = f"{type(self).__name__}(shape={tuple(self.shape)}, dtype={self.dtype}, device={self.device}"
        if self.data[..., 0].numel() <= 4:  # small enough to print
            return head + f", data={self.data.tolist()})"
        return head + ")"

    # --- parts -------------------------------------------------------------------------------------
    def _scale_keepdim(self) -> Tensor:
        return self.scale.unsqueeze(-1)

    @classmethod
    def _from_parts(cls, t: Tensor, q_xyzw: Tensor, s: Tensor):
        """Build from t (..., 3), q (..., 4), s (..., 1) (ignored by SE3)."""
        raise NotImplementedError

    # --- group operations --------------------------------------------------------------------------
    def __mul__(self, other):
        """Composition ``self · other`` (apply other first). Batch shapes broadcast."""
        if type(other) is not type(self):
            return NotImplemented
        q1, s1 = self.quat_xyzw, self._scale_keepdim()
        q = quat_multiply(q1, other.quat_xyzw)
        t = self.translation + s1 * quat_rotate(q1, other.translation)
        return self._from_parts(t, q, s1 * other._scale_keepdim())

    def inv(self):
        """Inverse: q⁻¹ = q*, s⁻¹ = 1/s, t⁻¹ = -(1/s)·R⁻¹·t."""
        q_inv = quat_conjugate(self.quat_xyzw)
        s_inv = 1.0 / self._scale_keepdim()
        t_inv = -s_inv * quat_rotate(q_inv, self.translation)
        return self._from_parts(t_inv, q_inv, s_inv)

    def act(self, X: Tensor) -> Tensor:
        """Transform points: s·R·X + t. X (..., 3) -> (..., 3).

        Pose batch dims align with the LEADING dims of X (see the module docstring): poses (B,) act
        on X (B, N, 3) or (B, H, W, 3) without any unsqueeze by the caller.
        """
        _check_last_dims(f"{type(self).__name__}.act", X, (3,), "X")
        data = self.data
        extra = X.dim() - data.dim()  # number of point dims beyond the pose batch dims
        if extra > 0:
            data = data.reshape(data.shape[:-1] + (1,) * extra + data.shape[-1:])
        T = type(self)(data)
        return T._scale_keepdim() * quat_rotate(T.quat_xyzw, X) + T.translation

    def matrix(self) -> Tensor:
        """Homogeneous matrix [[s·R, t], [0, 1]]. -> (..., 4, 4)."""
        sR = self._scale_keepdim().unsqueeze(-1) * self.rotation_matrix
        top = torch.cat([sR, self.translation.unsqueeze(-1)], dim=-1)  # (..., 3, 4)
        bottom = torch.zeros_like(top[..., :1, :])
        bottom[..., 0, 3] = 1.0
        return torch.cat([top, bottom], dim=-2)

    def retr(self, delta: Tensor):
        """LEFT retraction ``Exp(delta) · self`` with the quaternion renormalised. delta (..., dof)."""
        out = type(self).exp(delta) * self
        q = out.quat_xyzw
        q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
        return self._from_parts(out.translation, q, out._scale_keepdim())


class SE3(_SimilarityBase):
    """Rigid transforms, ``data`` (..., 7) = [t (3), q_xyzw (4)]; tangent [τ (3), ω (3)]."""

    storage_size = 7
    dof = 6

    @property
    def scale(self) -> Tensor:
        """(...) ones: a rigid transform has unit scale."""
        return torch.ones_like(self.data[..., 0])

    @classmethod
    def _from_parts(cls, t: Tensor, q_xyzw: Tensor, s: Tensor) -> "SE3":
        shape = torch.broadcast_shapes(t.shape[:-1], q_xyzw.shape[:-1])
        return cls(torch.cat([t.expand(shape + (3,)), q_xyzw.expand(shape + (4,))], dim=-1))

    @classmethod
    def identity(cls, *batch_shape, dtype: torch.dtype = torch.float32, device=None) -> "SE3":
        """Identity of the given batch shape, e.g. ``SE3.identity(2, 3, dtype=torch.float64)``."""
        shape = _batch_shape_from_args(batch_shape)
        data = torch.zeros(shape + (7,), dtype=dtype, device=device)
        data[..., 6] = 1.0
        return cls(data)

    @classmethod
    def from_matrix(cls, M: Tensor) -> "SE3":
        """From a rigid homogeneous matrix (..., 4, 4); the 3x3 block must be a rotation."""
        _check_last_dims("SE3.from_matrix", M, (4, 4), "M")
        return cls(torch.cat([M[..., :3, 3], matrix_to_quat(M[..., :3, :3])], dim=-1))

    @classmethod
    def exp(cls, xi: Tensor) -> "SE3":
        """Exponential map. xi (..., 6) = [τ, ω] -> SE3 (...)."""
        _check_last_dims("SE3.exp", xi, (6,), "xi")
        tau, omega = xi[..., :3], xi[..., 3:6]
        t = _W_apply(torch.zeros_like(xi[..., 0]), omega, tau)
        return cls(torch.cat([t, so3_exp(omega)], dim=-1))

    def log(self) -> Tensor:
        """Logarithm, the inverse of ``exp`` (rotation angle in [0, π]). -> (..., 6)."""
        omega = so3_log(self.quat_xyzw)
        tau = _W_solve(torch.zeros_like(self.data[..., 0]), omega, self.translation)
        return torch.cat([tau, omega], dim=-1)

    def adjoint(self) -> Tensor:
        """Adjoint (..., 6, 6) = [[R, [t]×R], [0, R]] so that Exp(Adj·ξ) = T·Exp(ξ)·T⁻¹."""
        R = self.rotation_matrix
        top = torch.cat([R, skew(self.translation) @ R], dim=-1)
        bottom = torch.cat([torch.zeros_like(R), R], dim=-1)
        return torch.cat([top, bottom], dim=-2)

    def to_sim3(self) -> "Sim3":
        """The same transform as a Sim3 with s = 1."""
        return Sim3(torch.cat([self.data, torch.ones_like(self.data[..., :1])], dim=-1))

    @staticmethod
    def act_jacobian_left(p: Tensor) -> Tensor:
        """∂(Exp(ξ)·T·X)/∂ξ at ξ = 0, given p = T·X: [I | -[p]×]. (..., 3) -> (..., 3, 6)."""
        return act_jacobian_left(p, with_scale=False)


class Sim3(_SimilarityBase):
    """Similarities, ``data`` (..., 8) = [t (3), q_xyzw (4), s (1)]; tangent [τ, ω, σ], s = e^σ."""

    storage_size = 8
    dof = 7

    @property
    def scale(self) -> Tensor:
        """(...) scale s > 0."""
        return self.data[..., 7]

    def _scale_keepdim(self) -> Tensor:
        return self.data[..., 7:8]

    @classmethod
    def _from_parts(cls, t: Tensor, q_xyzw: Tensor, s: Tensor) -> "Sim3":
        shape = torch.broadcast_shapes(t.shape[:-1], q_xyzw.shape[:-1], s.shape[:-1])
        return cls(
            torch.cat([t.expand(shape + (3,)), q_xyzw.expand(shape + (4,)), s.expand(shape + (1,))], -1)
        )

    @classmethod
    def identity(cls, *batch_shape, dtype: torch.dtype = torch.float32, device=None) -> "Sim3":
        """Identity of the given batch shape, e.g. ``Sim3.identity(5, dtype=torch.float64)``."""
        shape = _batch_shape_from_args(batch_shape)
        data = torch.zeros(shape + (8,), dtype=dtype, device=device)
        data[..., 6] = 1.0
        data[..., 7] = 1.0
        return cls(data)

    @classmethod
    def from_matrix(cls, M: Tensor) -> "Sim3":
        """From a homogeneous similarity (..., 4, 4) = [[s·R, t], [0, 1]]; s = cbrt(det(s·R))."""
        _check_last_dims("Sim3.from_matrix", M, (4, 4), "M")
        sR = M[..., :3, :3]
        det = (sR[..., 0] * _cross(sR[..., 1], sR[..., 2])).sum(-1)  # det via columns' triple product
        s = det.abs().pow(1.0 / 3.0)
        q = matrix_to_quat(sR / s[..., None, None])
        return cls(torch.cat([M[..., :3, 3], q, s[..., None]], dim=-1))

    @classmethod
    def exp(cls, xi: Tensor) -> "Sim3":
        """Exponential map. xi (..., 7) = [τ, ω, σ] -> Sim3 (...) with t = W(σ, ω)·τ, s = e^σ."""
        _check_last_dims("Sim3.exp", xi, (7,), "xi")
        tau, omega, sigma = xi[..., :3], xi[..., 3:6], xi[..., 6]
        t = _W_apply(sigma, omega, tau)
        return cls(torch.cat([t, so3_exp(omega), torch.exp(xi[..., 6:7])], dim=-1))

    def log(self) -> Tensor:
        """Logarithm, the inverse of ``exp`` (rotation angle in [0, π]). -> (..., 7)."""
        omega = so3_log(self.quat_xyzw)
        sigma = torch.log(self.scale)
        tau = _W_solve(sigma, omega, self.translation)
        return torch.cat([tau, omega, sigma[..., None]], dim=-1)

    def adjoint(self) -> Tensor:
        """Adjoint (..., 7, 7) = [[sR, [t]×R, -t], [0, R, 0], [0, 0, 1]] (docs/design.md §Geometry formulas).

        Exp(Adj(T)·ξ) = T·Exp(ξ)·T⁻¹ with ξ ordered [τ, ω, σ].
        """
        R = self.rotation_matrix
        t = self.translation
        zeros31 = torch.zeros_like(t[..., None])
        top = torch.cat([self.scale[..., None, None] * R, skew(t) @ R, -t[..., None]], dim=-1)
        mid = torch.cat([torch.zeros_like(R), R, zeros31], dim=-1)
        bottom = torch.zeros_like(top[..., :1, :])
        bottom[..., 0, 6] = 1.0
        return torch.cat([top, mid, bottom], dim=-2)

    def to_se3(self) -> SE3:
        """Drop the scale, keep [t, q] (the camera centre t is unchanged)."""
        return SE3(self.data[..., :7])

    @staticmethod
    def act_jacobian_left(p: Tensor) -> Tensor:
        """∂(Exp(ξ)·T·X)/∂ξ at ξ = 0, given p = T·X: [I | -[p]× | p]. (..., 3) -> (..., 3, 7)."""
        return act_jacobian_left(p, with_scale=True)


def rigid_matrices(T_WC) -> np.ndarray:
    """(N, 4, 4) Sim(3) matrices -> their SE(3) part through `Sim3.to_se3` (scale dropped; the camera centre t
    is unchanged). Trajectory files hold rigid poses: since T·0 = t, dropping s keeps every camera centre."""
    T = torch.as_tensor(np.stack(T_WC), dtype=torch.float64)
    return Sim3.from_matrix(T).to_se3().matrix().numpy()


def rigid_pose_and_scale(T_WC: np.ndarray) -> tuple[np.ndarray, float]:
    """Split a (possibly Sim(3)) pose into a rigid pose and its scale.

    Args:
        T_WC: (4, 4) camera-to-world ``[[s·R, t], [0, 1]]``, s > 0.

    Returns:
        (4, 4) float64 rigid ``[[R, t], [0, 1]]`` and s (float; 1 for a rigid pose). Depth seen by the
        original camera must be multiplied by s to be seen by the rigid one.

    The matrix counterpart of `Sim3.to_se3` (`rigid_matrices`), for callers that need s as well (TSDF depth,
    viewers); its arithmetic (LAPACK det, sR / s) is what the TSDF's outputs were made with, so it stays.
    """
    T = np.asarray(T_WC, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"expected a (4, 4) pose, got {T.shape}")
    det = float(np.linalg.det(T[:3, :3]))
    if not np.isfinite(det) or det <= 0:
        raise ValueError(f"pose with a non-positive or non-finite det(s·R) = {det}")
    s = det ** (1.0 / 3.0)
    rigid = T.copy()
    rigid[:3, :3] /= s
    return rigid, s


def act_jacobian_left(p: Tensor, with_scale: bool = True) -> Tensor:
    """Jacobian of the point action under a LEFT perturbation, at the transformed point p = T·X.

    ∂(Exp(ξ)·T·X)/∂ξ at ξ = 0 is [I | -[p]× | p] (Sim3, (..., 3, 7)) or, with ``with_scale=False``,
    [I | -[p]×] (SE3, (..., 3, 6)). p (..., 3).
    """
    _check_last_dims("act_jacobian_left", p, (3,), "p")
    eye = torch.eye(3, dtype=p.dtype, device=p.device).expand(p.shape[:-1] + (3, 3))
    blocks = [eye, -skew(p)]
    if with_scale:
        blocks.append(p.unsqueeze(-1))
    return torch.cat(blocks, dim=-1)


# --------------------------------------------------------------------------------------------------
# Open3D extrinsic (the one conversion point)
# --------------------------------------------------------------------------------------------------

ArrayLike = Union[np.ndarray, Tensor]


def _invert_affine(M: ArrayLike, name: str) -> ArrayLike:
    """Inverse of [[A, t], [0, 1]] as [[A⁻¹, -A⁻¹·t], [0, 1]]; numpy -> float64 numpy, torch -> torch."""
    if isinstance(M, torch.Tensor):
        _check_last_dims(name, M, (4, 4), "the pose matrix")
        A_inv = torch.linalg.inv(M[..., :3, :3])
        out = torch.zeros_like(M)
        out[..., :3, :3] = A_inv
        out[..., :3, 3] = -(A_inv @ M[..., :3, 3:4])[..., 0]
        out[..., 3, 3] = 1.0
        return out
    M = np.asarray(M, dtype=np.float64)
    if M.ndim < 2 or M.shape[-2:] != (4, 4):
        raise ValueError(f"{name}: expected the pose matrix of shape (..., 4, 4), got {M.shape}")
    A_inv = np.linalg.inv(M[..., :3, :3])
    out = np.zeros_like(M)
    out[..., :3, :3] = A_inv
    out[..., :3, 3] = -(A_inv @ M[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def open3d_extrinsic(T_WC: ArrayLike) -> ArrayLike:
    """Open3D ``extrinsic`` (world → camera, T_CW) from our camera pose T_WC. (..., 4, 4) -> (..., 4, 4).

    numpy input gives float64 numpy (what Open3D expects); a torch tensor gives a tensor of the same
    dtype/device. This is the only place where Open3D's extrinsic convention is converted.
    """
    return _invert_affine(T_WC, "open3d_extrinsic")


def pose_from_open3d_extrinsic(extrinsic: ArrayLike) -> ArrayLike:
    """Our camera pose T_WC from an Open3D ``extrinsic`` (T_CW). (..., 4, 4) -> (..., 4, 4)."""
    return _invert_affine(extrinsic, "pose_from_open3d_extrinsic")
