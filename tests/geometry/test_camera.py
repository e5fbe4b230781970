"""Tests for pow3rmap.geometry.camera: projection round trips, pixel conventions, Jacobians vs
autograd, shape checks, and one cross-check of pixel and extrinsic conventions against Open3D."""

import numpy as np
import pytest
import torch

from pow3rmap.geometry.camera import backproject_depth, pixel_grid, project, ray_constrain
from pow3rmap.geometry.lie import SE3, Sim3, open3d_extrinsic

from pow3rmap.testing import (
    DEVICES,
    DTYPES,
    F32,
    F64,
    backproject,
    in_image,
    project_jacobian,
    project_log_depth_jacobian_left_se3,
    project_log_depth_jacobian_left_sim3,
)

# Pixel-unit tolerance per dtype: pixel values reach ~1e3, so float64 round-off is ~1e-13 px and
# float32 round-off ~1e-4 px (eps·1e3).
TOL_PX = {F64: 1e-10, F32: 2e-4}
# Tolerance for metric quantities of O(1) m (float64 / float32 round-off after a few ops).
TOL_M = {F64: 1e-12, F32: 2e-6}


def assert_close(actual, expected, tol):
    torch.testing.assert_close(actual, expected.to(actual), atol=tol, rtol=tol)


def make_K(fx=500.0, fy=520.0, cx=319.5, cy=239.5, dtype=F64, device="cpu"):
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=dtype, device=device)


def points_in_front(shape, seed, dtype=F64, device="cpu"):
    """Random points with z in [0.5, 3] m and |x|, |y| < z. -> shape + (3,)."""
    gen = torch.Generator().manual_seed(seed)
    z = 0.5 + 2.5 * torch.rand(tuple(shape), generator=gen, dtype=F64)
    xy = (torch.rand(tuple(shape) + (2,), generator=gen, dtype=F64) * 2 - 1) * z[..., None]
    return torch.cat([xy, z[..., None]], dim=-1).to(dtype=dtype, device=device)


# ------------------------------------------------------------------------------------------------
# projection / back-projection
# ------------------------------------------------------------------------------------------------


def test_project_known_values():
    uv, z = project(torch.tensor([[0.0, 0.0, 2.0], [1.0, -0.5, 2.0]], dtype=F64), make_K())
    assert_close(uv, torch.tensor([[319.5, 239.5], [569.5, 109.5]], dtype=F64), TOL_PX[F64])
    assert_close(z, torch.tensor([2.0, 2.0], dtype=F64), 0.0)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_backproject_inverts_project(dtype, device):
    P = points_in_front((2, 3, 5), 0, dtype, device)
    K = make_K(dtype=dtype, device=device)
    uv, z = project(P, K)
    assert uv.shape == (2, 3, 5, 2) and z.shape == (2, 3, 5)
    assert_close(backproject(uv, z, K), P, TOL_M[dtype])


def test_batched_intrinsics_align_with_leading_dims():
    P = points_in_front((2, 7), 1)  # (B, N, 3)
    K = torch.stack([make_K(), make_K(fx=300.0, fy=310.0, cx=100.0, cy=80.0)])  # (B, 3, 3)
    uv, _ = project(P, K)
    assert uv.shape == (2, 7, 2)
    assert_close(uv[1], project(P[1], K[1])[0], TOL_PX[F64])
    assert_close(backproject(uv, P[..., 2], K), P, TOL_M[F64])


def test_pixel_grid_is_integer_centres_u_column_v_row():
    grid = pixel_grid(3, 4, dtype=F64)
    assert grid.shape == (3, 4, 2)
    assert grid[2, 3].tolist() == [3.0, 2.0]  # row 2, column 3 -> (u, v) = (3, 2)
    assert grid[..., 0].min() == 0 and grid[..., 0].max() == 3  # no +0.5 offset
    with pytest.raises(ValueError, match="H > 0"):
        pixel_grid(0, 4)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_backproject_depth_projects_back_onto_its_pixels(dtype, device):
    H, W = 4, 6
    gen = torch.Generator().manual_seed(2)
    depth = (0.5 + torch.rand(2, H, W, generator=gen, dtype=F64)).to(dtype=dtype, device=device)
    depth[0, 1, 2] = 0.0  # invalid depth
    K = make_K(fx=5.0, fy=6.0, cx=2.5, cy=1.5, dtype=dtype, device=device)
    X = backproject_depth(depth, K)
    assert X.shape == (2, H, W, 3)
    assert (X[0, 1, 2] == 0).all()  # invalid depth stays at the origin
    uv, z = project(X, K)
    valid = depth > 0
    assert_close(uv[valid], pixel_grid(H, W, dtype, device).expand(2, H, W, 2)[valid], TOL_PX[dtype])
    assert_close(z, depth, 0.0)


def test_backproject_depth_with_per_image_intrinsics():
    depth = torch.ones(2, 3, 4, dtype=F64)
    K = torch.stack([make_K(fx=2.0, fy=2.0, cx=0.0, cy=0.0), make_K(fx=4.0, fy=4.0, cx=0.0, cy=0.0)])
    X = backproject_depth(depth, K)
    assert X[0, 2, 3].tolist() == [1.5, 1.0, 1.0] and X[1, 2, 3].tolist() == [0.75, 0.5, 1.0]


def test_ray_constrain_keeps_depth_and_moves_points_onto_their_rays():
    H, W = 3, 5
    K = make_K(fx=4.0, fy=4.0, cx=2.0, cy=1.0)
    X_true = backproject_depth(torch.full((H, W), 2.0, dtype=F64), K)
    noise = torch.randn(H, W, 3, generator=torch.Generator().manual_seed(3), dtype=F64) * 0.1
    noise[..., 2] = 0.0
    X = ray_constrain(X_true + noise, K)  # x, y errors are discarded, z is kept
    assert_close(X, X_true, TOL_M[F64])


def test_in_image_is_strict_with_border():
    uv = torch.tensor([[0.0, 1.0], [0.5, 1.0], [8.5, 1.0], [9.0, 1.0], [2.0, 2.0], [1.0, 1.0]])
    assert in_image(uv, H=5, W=10).tolist() == [False, True, True, False, True, True]
    assert in_image(uv, H=5, W=10, border=1).tolist() == [False, False, False, False, True, False]


def test_project_is_finite_at_zero_depth():
    uv, z = project(torch.zeros(2, 3, dtype=F32), make_K(dtype=F32))
    assert torch.isfinite(uv).all() and (z == 0).all()  # masked by the caller with z > z_eps


# ------------------------------------------------------------------------------------------------
# Jacobians
# ------------------------------------------------------------------------------------------------


def _autograd_jacobian(fn, x):
    """Per-point Jacobian of fn (applied pointwise) at x (N, d_in) -> (N, d_out, d_in)."""
    return torch.stack([torch.autograd.functional.jacobian(fn, xi) for xi in x])


@pytest.mark.parametrize("device", DEVICES)
def test_project_jacobian_matches_autograd(device):
    P = points_in_front((6,), 4, F64, device)
    K = make_K(device=device)
    J_auto = _autograd_jacobian(lambda p: project(p, K)[0], P)
    J = project_jacobian(P, K)
    assert J.shape == (6, 2, 3)
    assert_close(J, J_auto, TOL_PX[F64])


def _measurement(P, K):
    uv, z = project(P, K)
    return torch.cat([uv, torch.log(z)[..., None]], dim=-1)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize(
    "group, analytic",
    [(Sim3, project_log_depth_jacobian_left_sim3), (SE3, project_log_depth_jacobian_left_se3)],
)
def test_log_depth_jacobians_match_autograd(group, analytic, device):
    P = points_in_front((6,), 5, F64, device)
    K = make_K(device=device)
    xi0 = torch.zeros(group.dof, dtype=F64, device=device)
    J_auto = torch.stack([
        torch.autograd.functional.jacobian(lambda xi: _measurement(group.exp(xi).act(p), K), xi0)
        for p in P
    ])  # fmt: skip
    J = analytic(P, K)
    assert J.shape == (6, 3, group.dof)
    assert_close(J, J_auto, TOL_PX[F64])


def test_log_depth_jacobian_matches_spec_rows():
    x, y, z, fx, fy = 0.3, -0.2, 1.5, 500.0, 520.0
    xb, yb = x / z, y / z
    J = project_log_depth_jacobian_left_sim3(torch.tensor([x, y, z], dtype=F64), make_K(fx, fy))
    expected = torch.tensor([
        [fx / z, 0, -fx * xb / z, -fx * xb * yb, fx * (1 + xb**2), -fx * yb, 0],
        [0, fy / z, -fy * yb / z, -fy * (1 + yb**2), fy * xb * yb, fy * xb, 0],
        [0, 0, 1 / z, yb, -xb, 0, 1],
    ], dtype=F64)  # fmt: skip
    assert_close(J, expected, TOL_PX[F64])


def test_jacobians_batched_over_points_and_cameras():
    P = points_in_front((2, 4, 5), 6, F32)  # (B, H, W, 3)
    K = torch.stack([make_K(dtype=F32), make_K(fx=250.0, dtype=F32)])  # (B, 3, 3)
    assert project_jacobian(P, K).shape == (2, 4, 5, 2, 3)
    J = project_log_depth_jacobian_left_sim3(P, K)
    assert J.shape == (2, 4, 5, 3, 7)
    assert_close(J[1], project_log_depth_jacobian_left_sim3(P[1], K[1]), 1e-6)


# ------------------------------------------------------------------------------------------------
# shape checks
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: project(torch.zeros(4, 2), make_K()), r"project: expected P of shape \(\.\.\., 3\), got \(4, 2\)"),
        (lambda: project(torch.zeros(4, 3), torch.eye(4)), r"expected K of shape \(\.\.\., 3, 3\), got \(4, 4\)"),
        (lambda: backproject(torch.zeros(4, 3), torch.ones(4), make_K()), r"uv of shape \(\.\.\., 2\)"),
        (lambda: backproject(torch.zeros(4, 2), torch.ones(5), make_K()), r"z of shape \(5\)"),
        (lambda: backproject_depth(torch.ones(5), make_K()), r"depth of shape \(\.\.\., H, W\), got \(5\)"),
        (lambda: ray_constrain(torch.ones(5, 3), make_K()), r"X of shape \(\.\.\., H, W, 3\)"),
        (lambda: project_jacobian(torch.zeros(3, 4), make_K()), r"P of shape"),
        (lambda: project_log_depth_jacobian_left_se3(torch.zeros(2), make_K()), r"P of shape"),
        (lambda: in_image(torch.zeros(3), 4, 5), r"uv of shape"),
    ],
)
def test_shape_errors_name_expected_and_actual(call, message):
    with pytest.raises(ValueError, match=message):
        call()


# ------------------------------------------------------------------------------------------------
# cross-check against Open3D (pixel centres, intrinsics and the extrinsic convention)
# ------------------------------------------------------------------------------------------------


def test_backprojection_and_extrinsic_agree_with_open3d():
    o3d = pytest.importorskip("open3d")
    H, W = 4, 6
    fx, fy, cx, cy = 5.0, 6.0, 2.5, 1.5
    depth = 1.0 + torch.arange(H * W, dtype=F64).reshape(H, W) / 10.0
    T_WC = Sim3.exp(torch.tensor([0.3, -0.1, 0.5, 0.2, -0.4, 0.1, 0.0], dtype=F64)).to_se3()

    intrinsic = o3d.camera.PinholeCameraIntrinsic(W, H, fx, fy, cx, cy)
    image = o3d.geometry.Image(depth.numpy().astype(np.float32))
    extrinsic = open3d_extrinsic(T_WC.matrix().numpy())
    cloud = o3d.geometry.PointCloud.create_from_depth_image(
        image, intrinsic, extrinsic, depth_scale=1.0, depth_trunc=1e3
    )
    X_world = T_WC.act(backproject_depth(depth, make_K(fx, fy, cx, cy))).reshape(-1, 3)
    # Open3D stores the depth image as float32: 1e-6 m is its round-off at depths of ~3 m
    np.testing.assert_allclose(np.asarray(cloud.points), X_world.numpy(), atol=1e-5)
