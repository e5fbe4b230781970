"""Layered tests for pow3rmap.geometry.lie: quaternions → SO(3) → SE(3)/Sim(3) → Jacobians → Open3D.

The references are independent of the code under test: 3x3/4x4 matrix products, torch's Padé
``matrix_exp`` of the Lie-algebra matrix, and autograd for the analytic Jacobians.
"""

import math

import numpy as np
import pytest
import torch

from pow3rmap.geometry.lie import (
    SE3,
    Sim3,
    act_jacobian_left,
    matrix_to_quat,
    open3d_extrinsic,
    pose_from_open3d_extrinsic,
    quat_conjugate,
    quat_multiply,
    quat_rotate,
    quat_to_matrix,
    sim3_W_coefficients,
    skew,
    so3_exp,
    so3_log,
)

from pow3rmap.testing import DEVICES, DTYPES, F32, F64

# Tolerance per dtype for identities on O(1) quantities after O(10) floating-point operations:
# float64 round-off is ~1e-16 per op, float32 ~1e-7 per op (eps = 1.2e-7).
TOL = {F64: 1e-12, F32: 5e-6}


def assert_close(actual, expected, tol):
    torch.testing.assert_close(actual, expected.to(actual), atol=tol, rtol=tol)


def make_generator(seed):
    return torch.Generator().manual_seed(seed)


def random_quat(shape, gen, dtype=F64, device="cpu"):
    q = torch.randn(tuple(shape) + (4,), generator=gen, dtype=F64)
    return (q / q.norm(dim=-1, keepdim=True)).to(dtype=dtype, device=device)


def random_sim3(shape, gen, dtype=F64, device="cpu"):
    """Random similarity: unit quaternion, t ~ N(0, 1), s = e^σ with σ ~ U(-1, 1)."""
    shape = tuple(shape)
    t = torch.randn(shape + (3,), generator=gen, dtype=F64)
    sigma = torch.rand(shape + (1,), generator=gen, dtype=F64) * 2.0 - 1.0
    data = torch.cat([t, random_quat(shape, gen), sigma.exp()], dim=-1)
    return Sim3(data.to(dtype=dtype, device=device))


def random_se3(shape, gen, dtype=F64, device="cpu"):
    return random_sim3(shape, gen, dtype, device).to_se3()


def algebra_matrix(xi):
    """4x4 Lie-algebra matrix [[[ω]× + σI, τ], [0, 0]] of xi (..., 6 or 7)."""
    M = torch.zeros(xi.shape[:-1] + (4, 4), dtype=xi.dtype, device=xi.device)
    M[..., :3, :3] = skew(xi[..., 3:6])
    if xi.shape[-1] == 7:
        M[..., :3, :3] += xi[..., 6, None, None] * torch.eye(3, dtype=xi.dtype, device=xi.device)
    M[..., :3, 3] = xi[..., :3]
    return M


# σ and θ values covering every W branch, both sides of the branch thresholds eps^(1/3)
# (6.06e-6 in float64, 4.93e-3 in float32), exact zeros and large values.
GRID_VALUES = [0.0, 1e-12, 1e-9, 1e-6, 6.0e-6, 6.1e-6, 1e-4, 4.9e-3, 5.0e-3, 0.1, 1.0, 2.5, 3.1]


def tangent_grid(gen, with_sigma=True):
    """Tangent vectors on the σ × θ grid with random axes and translations. -> (N, 7) or (N, 6)."""
    sigmas = [s for v in GRID_VALUES for s in (v, -v)] if with_sigma else [0.0]
    rows = []
    for sigma in sigmas:
        for theta in GRID_VALUES:
            axis = torch.randn(3, generator=gen, dtype=F64)
            tau = torch.randn(3, generator=gen, dtype=F64)
            extra = [torch.tensor([sigma], dtype=F64)] if with_sigma else []
            rows.append(torch.cat([tau, theta * axis / axis.norm()] + extra))
    return torch.stack(rows)


# ------------------------------------------------------------------------------------------------
# quaternions
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_quat_multiply_matches_matrix_product(device, dtype):
    gen = make_generator(0)
    q1, q2 = random_quat((2, 3), gen, dtype, device), random_quat((3,), gen, dtype, device)
    R12 = quat_to_matrix(quat_multiply(q1, q2))
    assert R12.shape == (2, 3, 3, 3)
    assert_close(R12, quat_to_matrix(q1) @ quat_to_matrix(q2), TOL[dtype])


def test_quat_conjugate_is_inverse():
    q = random_quat((5,), make_generator(1))
    identity = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64).expand(5, 4)
    assert_close(quat_multiply(q, quat_conjugate(q)), identity, TOL[F64])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_quat_rotate_matches_matrix(device, dtype):
    gen = make_generator(2)
    q = random_quat((4,), gen, dtype, device)
    v = torch.randn(4, 3, generator=gen, dtype=F64).to(dtype=dtype, device=device)
    assert_close(quat_rotate(q, v), (quat_to_matrix(q) @ v[..., None])[..., 0], TOL[dtype])


def test_quat_to_matrix_is_a_rotation_even_for_non_unit_quaternions():
    q = random_quat((6,), make_generator(3)) * torch.linspace(0.5, 3.0, 6, dtype=F64)[:, None]
    R = quat_to_matrix(q)
    assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=F64).expand(6, 3, 3), TOL[F64])
    assert_close(torch.linalg.det(R), torch.ones(6, dtype=F64), TOL[F64])


def test_quat_known_value_is_hamilton_xyzw():
    # 90° about z maps x to y; stored (x, y, z, w) = (0, 0, sin 45°, cos 45°)
    q = torch.tensor([0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)], dtype=F64)
    assert_close(quat_rotate(q, torch.tensor([1.0, 0.0, 0.0], dtype=F64)),
                 torch.tensor([0.0, 1.0, 0.0], dtype=F64), TOL[F64])  # fmt: skip


def _rotations_for_every_shepperd_branch():
    """Identity (w largest), rotations by ~π about x, y, z (x, y or z largest) and random ones."""
    axes = torch.eye(3, dtype=F64)
    omegas = [torch.zeros(3, dtype=F64)]
    for angle in (math.pi, math.pi - 1e-7, 3.0):
        omegas += [angle * axes[i] for i in range(3)]
    omegas += [math.pi * torch.tensor([1.0, 1.0, 0.0], dtype=F64) / math.sqrt(2.0)]
    q = torch.cat([so3_exp(torch.stack(omegas)), random_quat((20,), make_generator(4))])
    return q


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_matrix_to_quat_inverts_quat_to_matrix(device, dtype):
    q = _rotations_for_every_shepperd_branch().to(dtype=dtype, device=device)
    q_back = matrix_to_quat(quat_to_matrix(q))
    sign = torch.where((q * q_back).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(q)
    assert_close(q_back * sign, q, TOL[dtype])  # q and -q are the same rotation
    assert (q_back[..., 3] >= 0).all()


def test_matrix_to_quat_batched_shape_and_gradient_is_finite():
    R = quat_to_matrix(random_quat((2, 3), make_generator(5))).requires_grad_(True)
    q = matrix_to_quat(R)
    assert q.shape == (2, 3, 4)
    q.sum().backward()
    assert torch.isfinite(R.grad).all()


def test_skew_is_cross_product():
    gen = make_generator(6)
    a, b = torch.randn(2, 4, 3, generator=gen, dtype=F64)
    assert_close((skew(a) @ b[..., None])[..., 0], torch.linalg.cross(a, b), TOL[F64])


# ------------------------------------------------------------------------------------------------
# SO(3)
# ------------------------------------------------------------------------------------------------

ANGLES = [0.0, 1e-12, 1e-9, 1e-6, 6.0e-6, 6.1e-6, 1e-3, 5e-3, 0.5, 2.0, math.pi - 1e-6, math.pi]


def _rotation_vectors(angles, seed):
    axis = torch.randn(len(angles), 3, generator=make_generator(seed), dtype=F64)
    return torch.tensor(angles, dtype=F64)[:, None] * axis / axis.norm(dim=-1, keepdim=True)


@pytest.mark.parametrize("dtype", DTYPES)
def test_so3_exp_matches_matrix_exponential(dtype):
    omega = _rotation_vectors(ANGLES, 7)
    R = quat_to_matrix(so3_exp(omega.to(dtype)))
    assert_close(R, torch.linalg.matrix_exp(skew(omega)), TOL[dtype])


def test_so3_log_inverts_exp_including_tiny_angles_and_near_pi():
    omega = _rotation_vectors(ANGLES[:-1], 8)  # at exactly π, ω and -ω are both valid logs
    # relative tolerance: a 1e-12 rad vector must come back with its own 12 significant digits
    torch.testing.assert_close(so3_log(so3_exp(omega)), omega, atol=1e-15, rtol=1e-12)


def test_so3_log_at_pi_returns_an_equivalent_rotation_of_angle_pi():
    omega = _rotation_vectors([math.pi] * 3, 9)
    back = so3_log(so3_exp(omega))
    assert_close(back.norm(dim=-1), torch.full((3,), math.pi, dtype=F64), TOL[F64])
    assert_close(quat_to_matrix(so3_exp(back)), quat_to_matrix(so3_exp(omega)), TOL[F64])


def test_so3_log_is_sign_invariant_and_angle_in_0_pi():
    omega = _rotation_vectors([0.3, 2.0, 3.0], 10)
    q = so3_exp(omega)
    assert_close(so3_log(-q), omega, TOL[F64])
    # a rotation by 4 rad is returned as the rotation by 2π - 4 about the opposite axis
    big = _rotation_vectors([4.0], 11)
    back = so3_log(so3_exp(big))
    assert_close(back, -big * (2 * math.pi - 4.0) / 4.0, TOL[F64])


def test_so3_exp_and_log_gradients_are_finite_at_zero():
    omega = torch.zeros(3, dtype=F64, requires_grad=True)
    J = torch.autograd.functional.jacobian(so3_exp, omega)
    assert_close(J[:3], 0.5 * torch.eye(3, dtype=F64), TOL[F64])  # d(q_xyz)/dω = I/2 at 0
    q = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64, requires_grad=True)
    J_log = torch.autograd.functional.jacobian(so3_log, q)
    assert_close(J_log[:, :3], 2.0 * torch.eye(3, dtype=F64), TOL[F64])  # dω/d(q_xyz) = 2I at 0


# ------------------------------------------------------------------------------------------------
# exp / log of SE(3) and Sim(3)
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("group", [SE3, Sim3])
def test_exp_matches_matrix_exponential_on_every_branch(group, dtype):
    xi = tangent_grid(make_generator(12), with_sigma=group is Sim3)
    expected = torch.linalg.matrix_exp(algebra_matrix(xi))  # float64 Padé reference
    actual = group.exp(xi.to(dtype)).matrix()
    # relative to the entries' magnitude (e^σ reaches e^3.1 ≈ 22 on the grid)
    scale = expected.abs().amax(dim=(-1, -2), keepdim=True)
    assert_close(actual / scale.to(dtype), expected / scale, TOL[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("group", [SE3, Sim3])
def test_log_inverts_exp_on_every_branch(group, dtype):
    xi = tangent_grid(make_generator(13), with_sigma=group is Sim3)
    # float32: W⁻¹ amplifies the e^σ-scaled round-off of t by up to e^{|σ|} ≈ 22 on this grid
    tol = TOL[dtype] if dtype == F64 else 2e-5
    assert_close(group.exp(xi.to(dtype)).log(), xi, tol)


def _w_coefficients_by_quadrature(sigma, theta):
    """A, B, C as the integrals ∫₀¹ e^{σu}·{sin(uθ)/θ, (1 - cos uθ)/θ², 1} du (40-node Gauss-Legendre,
    exact to round-off for these entire integrands); the integrands are written without cancellation."""
    nodes, weights = np.polynomial.legendre.leggauss(40)
    u, w = torch.from_numpy(0.5 * (nodes + 1.0)), torch.from_numpy(0.5 * weights)
    s, th = sigma[:, None], theta[:, None]
    e = torch.exp(s * u)
    sinc = torch.where(th > 0, torch.sin(u * th) / torch.where(th > 0, th, 1.0), u)
    half = torch.where(th > 0, torch.sin(0.5 * u * th) / torch.where(th > 0, th, 1.0), 0.5 * u)
    return (e * sinc * w).sum(-1), (e * 2.0 * half**2 * w).sum(-1), (e * w).sum(-1)


def test_w_coefficients_match_quadrature_on_every_branch():
    sigma = torch.tensor([s for v in GRID_VALUES for s in (v, -v)], dtype=F64)
    theta = torch.tensor(GRID_VALUES, dtype=F64)
    sigma, theta = (x.reshape(-1) for x in torch.meshgrid(sigma, theta, indexing="ij"))
    A, B, C = sim3_W_coefficients(sigma, theta**2)
    A_ref, B_ref, C_ref = _w_coefficients_by_quadrature(sigma, theta)
    # What enters W = C·I + A·[φ]× + B·[φ]×² is C, A·θ and B·θ²: each must be exact to round-off
    # of ‖W‖ ≈ C (the closed forms cancel, so their error is absolute, not relative to A·θ or B·θ²);
    # 1e-14 = ~50 ulps leaves room for the round-off of the 40-term quadrature sum itself.
    for value, ref in [(C, C_ref), (A * theta, A_ref * theta), (B * theta**2, B_ref * theta**2)]:
        torch.testing.assert_close(value / C_ref, ref / C_ref, atol=1e-14, rtol=0.0)
    # A and B alone: the θ→0 form of A cancels to eps/σ ~ 4e-11 just above the σ threshold, and the
    # closed form of B cancels to eps/θ² ~ 6e-6 just above the θ threshold (harmless: see above)
    torch.testing.assert_close(A, A_ref, atol=0.0, rtol=1e-9)
    torch.testing.assert_close(B, B_ref, atol=0.0, rtol=1e-4)


@pytest.mark.parametrize("group", [SE3, Sim3])
def test_exp_gradient_is_finite_at_branch_points(group):
    points = torch.zeros(4, group.dof, dtype=F64)
    points[1, 3] = 0.7  # θ > 0, σ = 0
    if group is Sim3:
        points[2, 6] = 0.7  # θ = 0, σ > 0
        points[3, [3, 6]] = 1e-7  # both in the series region
    xi = points.requires_grad_(True)
    group.exp(xi).data.sum().backward()
    assert torch.isfinite(xi.grad).all()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("group", [SE3, Sim3])
def test_exp_of_log_is_identity_for_random_and_half_turn_poses(group, dtype, device):
    gen = make_generator(14)
    T = random_sim3((2, 3), gen)
    half_turn = so3_exp(_rotation_vectors([math.pi, math.pi - 1e-7], 15))
    T.data[0, :2, 3:7] = half_turn
    T = (T if group is Sim3 else T.to_se3()).to(device=device, dtype=dtype)
    assert_close(group.exp(T.log()).matrix(), T.matrix(), 5 * TOL[dtype])  # matrices: q vs -q


# ------------------------------------------------------------------------------------------------
# group operations
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("make", [random_se3, random_sim3])
def test_compose_with_inverse_is_identity(make, dtype, device):
    T = make((2, 3), make_generator(16), dtype, device)
    identity = type(T).identity(2, 3, dtype=dtype, device=device)
    assert_close((T * T.inv()).data, identity.data, TOL[dtype])
    assert_close((T.inv() * T).data, identity.data, TOL[dtype])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("make", [random_se3, random_sim3])
def test_compose_and_inverse_match_matrices(make, dtype, device):
    gen = make_generator(17)
    T1, T2 = make((2, 3), gen, dtype, device), make((3,), gen, dtype, device)  # broadcasting
    T12 = T1 * T2
    assert T12.shape == (2, 3)
    assert_close(T12.matrix(), T1.matrix() @ T2.matrix(), TOL[dtype])
    assert_close(T1.inv().matrix(), torch.linalg.inv(T1.matrix()), 10 * TOL[dtype])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("make", [random_se3, random_sim3])
def test_act_matches_homogeneous_matrix(make, dtype, device):
    gen = make_generator(18)
    T = make((2, 3), gen, dtype, device)
    X = torch.randn(2, 3, 3, generator=gen, dtype=F64).to(dtype=dtype, device=device)
    X_h = torch.cat([X, torch.ones_like(X[..., :1])], dim=-1)
    assert_close(T.act(X), (T.matrix() @ X_h[..., None])[..., :3, 0], TOL[dtype])


def test_act_aligns_pose_batch_with_leading_point_dims():
    gen = make_generator(19)
    T = random_sim3((2,), gen)
    X = torch.randn(2, 4, 5, 3, generator=gen, dtype=F64)  # (B, H, W, 3)
    Y = T.act(X)
    assert Y.shape == (2, 4, 5, 3)
    assert_close(Y[1], T[1].act(X[1]), TOL[F64])
    # one pose, many points; many poses, one point
    assert T[0].act(X[0]).shape == (4, 5, 3)
    assert T.act(X[0, 0, 0]).shape == (2, 3)


@pytest.mark.parametrize("make", [random_se3, random_sim3])
def test_from_matrix_inverts_matrix(make):
    T = make((2, 3), make_generator(20))
    T_back = type(T).from_matrix(T.matrix())
    assert_close(T_back.matrix(), T.matrix(), TOL[F64])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("make", [random_se3, random_sim3])
def test_adjoint_maps_tangents_through_conjugation(make, dtype, device):
    gen = make_generator(21)
    T = make((2, 3), gen, dtype, device)
    group = type(T)
    xi = (0.3 * torch.randn(2, 3, group.dof, generator=gen, dtype=F64)).to(dtype=dtype, device=device)
    Adj = T.adjoint()
    assert Adj.shape == (2, 3, group.dof, group.dof)
    left = group.exp((Adj @ xi[..., None])[..., 0])
    right = T * group.exp(xi) * T.inv()
    assert_close(left.matrix(), right.matrix(), 10 * TOL[dtype])


@pytest.mark.parametrize("make", [random_se3, random_sim3])
def test_retr_is_a_left_update_with_unit_quaternion(make):
    gen = make_generator(22)
    T = make((4,), gen)
    group = type(T)
    delta = 0.2 * torch.randn(4, group.dof, generator=gen, dtype=F64)
    T.data[..., 3:7] *= 1.001  # a drifted (denormalised) input quaternion is renormalised by retr
    T_new = T.retr(delta)
    assert_close(T_new.quat_xyzw.norm(dim=-1), torch.ones(4, dtype=F64), TOL[F64])
    assert_close(T_new.matrix(), group.exp(delta).matrix() @ T.matrix(), TOL[F64])


def test_sim3_to_se3_drops_scale_and_se3_to_sim3_adds_unit_scale():
    T = random_sim3((3,), make_generator(23))
    se3 = T.to_se3()
    assert isinstance(se3, SE3) and se3.shape == (3,)
    assert_close(se3.translation, T.translation, 0.0)  # a copy, bit-exact
    back = se3.to_sim3()
    assert isinstance(back, Sim3)
    assert_close(back.scale, torch.ones(3, dtype=F64), 0.0)
    assert_close(se3.scale, torch.ones(3, dtype=F64), 0.0)


def test_container_api():
    T = Sim3.identity(2, 3, dtype=F64)
    assert T.shape == (2, 3) and T.data.shape == (2, 3, 8) and len(T) == 2
    assert Sim3.identity((2, 3)).shape == (2, 3) and Sim3.identity().shape == ()
    assert T[0].shape == (3,) and T[:, 1:].shape == (2, 2) and T[..., 0].shape == (2,)
    assert T[torch.tensor([True, False])].shape == (1, 3)
    assert T.to(F32).dtype == F32 and T.to("cpu").device.type == "cpu"
    assert "Sim3(shape=(2, 3)" in repr(T)
    assert "data=" in repr(SE3.identity(dtype=F64))
    assert_close(T.matrix(), torch.eye(4, dtype=F64).expand(2, 3, 4, 4), 0.0)
    with pytest.raises(ValueError, match=r"expected data of shape \(\.\.\., 8\), got \(2, 7\)"):
        Sim3(torch.zeros(2, 7))
    with pytest.raises(ValueError, match="xi"):
        SE3.exp(torch.zeros(7))
    with pytest.raises(TypeError):
        SE3.identity() * Sim3.identity()  # mixing groups must be explicit (to_sim3 / to_se3)


# ------------------------------------------------------------------------------------------------
# Jacobians
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("make", [random_se3, random_sim3])
def test_act_jacobian_left_matches_autograd(make, device):
    gen = make_generator(24)
    T = make((), gen, F64, device)
    group = type(T)
    X = torch.randn(3, generator=gen, dtype=F64).to(device)
    J_auto = torch.autograd.functional.jacobian(
        lambda xi: group.exp(xi).act(T.act(X)), torch.zeros(group.dof, dtype=F64, device=device)
    )
    p = T.act(X)
    assert_close(group.act_jacobian_left(p), J_auto, TOL[F64])
    assert_close(act_jacobian_left(p, with_scale=group is Sim3), J_auto, TOL[F64])


def test_act_jacobian_left_batched_shapes():
    p = torch.randn(2, 3, 5, 3, generator=make_generator(25), dtype=F64)
    assert act_jacobian_left(p).shape == (2, 3, 5, 3, 7)
    assert act_jacobian_left(p, with_scale=False).shape == (2, 3, 5, 3, 6)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        act_jacobian_left(torch.zeros(4, 2))


# ------------------------------------------------------------------------------------------------
# Open3D extrinsic
# ------------------------------------------------------------------------------------------------


def test_open3d_extrinsic_is_world_to_camera_for_numpy_and_torch():
    T_WC = random_se3((2,), make_generator(26))
    M = T_WC.matrix()
    extrinsic = open3d_extrinsic(M.numpy())
    assert isinstance(extrinsic, np.ndarray) and extrinsic.dtype == np.float64
    np.testing.assert_allclose(extrinsic, np.linalg.inv(M.numpy()), atol=1e-12)
    # T_CW · (camera centre t_WC) is the camera origin
    centre = np.append(M[0, :3, 3].numpy(), 1.0)
    np.testing.assert_allclose(extrinsic[0] @ centre, [0, 0, 0, 1], atol=1e-12)
    back = pose_from_open3d_extrinsic(extrinsic)
    np.testing.assert_allclose(back, M.numpy(), atol=1e-12)
    extrinsic_t = open3d_extrinsic(M.to(F32))
    assert isinstance(extrinsic_t, torch.Tensor) and extrinsic_t.dtype == F32
    assert_close(extrinsic_t, torch.from_numpy(extrinsic), TOL[F32])
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 4\)"):
        open3d_extrinsic(np.eye(3))
