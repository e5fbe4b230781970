"""Projective pointmap matching in ray space: known sub-pixel warps, oracle pointmaps of real frames,
the 3D gate, and inputs a network can produce (NaN/inf/zeros)."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from pow3rmap.config import MatchingConfig
from pow3rmap.geometry.camera import backproject_depth, pixel_grid, project
from pow3rmap.testing import backproject
from pow3rmap.io.datasets import open_sequence
from pow3rmap.tracking.matching import Matches, match_projective, ray_gradient_image

SAMPLE = Path(__file__).resolve().parents[2] / "pow3rmap" / "data" / "sample_icl_livingroom1"
CFG = MatchingConfig()

DEVICES = [
    "cpu",
    pytest.param(
        "cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA is not available here")
    ),
]


# --------------------------------------------------------------------------------------------------
# synthetic scene: a slanted, bumpy surface seen by a pinhole camera
# --------------------------------------------------------------------------------------------------

H_SYN, W_SYN = 48, 64


def _intrinsics(dtype=torch.float64, device="cpu"):
    return torch.tensor([[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]], dtype=dtype, device=device)


def _surface_depth(uv):
    """Smooth depth (metres) at continuous pixels uv (..., 2): a slanted plane plus bumps."""
    u, v = uv[..., 0], uv[..., 1]
    return 2.0 + 0.01 * u + 0.005 * v + 0.1 * torch.sin(u / 7.0) * torch.cos(v / 5.0)


def _smooth_warp(uv, H, W):
    """Known displacement of every pixel (few pixels, varying smoothly, sub-pixel parts everywhere)."""
    u, v = uv[..., 0], uv[..., 1]
    du = 1.7 + 0.8 * torch.sin(2 * math.pi * v / H) + 0.3 * torch.cos(2 * math.pi * u / W)
    dv = -1.2 + 0.6 * torch.cos(2 * math.pi * u / W)
    return torch.stack([du, dv], dim=-1)


def _synthetic_pair(warp=_smooth_warp, dtype=torch.float64, device="cpu", H=H_SYN, W=W_SYN):
    """X11 (1, H, W, 3), X21 (1, H, W, 3) and the true continuous positions (H·W, 2) in image 1.

    X21[n] is the surface point seen by image 1 at the displaced pixel truth[n], so its ray is exactly
    image 1's ray at truth[n] and its 3D point lies on the same surface.
    """
    K = _intrinsics(torch.float64)
    grid = pixel_grid(H, W, dtype=torch.float64)
    X11 = backproject(grid, _surface_depth(grid), K)
    truth = grid + warp(grid, H, W)
    X21 = backproject(truth, _surface_depth(truth), K)
    to = dict(dtype=dtype, device=device)
    return X11[None].to(**to), X21[None].to(**to), truth.reshape(-1, 2)


def _inside(truth, H, W, margin):
    u, v = truth[..., 0], truth[..., 1]
    return (u >= margin) & (u <= W - 1 - margin) & (v >= margin) & (v <= H - 1 - margin)


def _rounded_index(truth, W):
    return truth[..., 1].round().long() * W + truth[..., 0].round().long()


def _assert_recovers_warp(m: Matches, truth, H, W):
    interior = _inside(truth, H, W, margin=1.0)
    assert interior.float().mean() > 0.7  # the warp keeps most pixels inside: the test is not vacuous
    err = (m.uv[0].double().cpu() - truth).norm(dim=-1)
    assert (err[interior] < 0.01).float().mean() > 0.99
    assert (m.idx[0].cpu() == _rounded_index(truth, W))[interior].float().mean() > 0.99
    assert m.valid[0].cpu()[interior].float().mean() > 0.99


# --------------------------------------------------------------------------------------------------
# ray gradient image
# --------------------------------------------------------------------------------------------------


def test_ray_gradient_image_channels_are_rays_and_their_derivatives():
    K = _intrinsics()
    grid = pixel_grid(H_SYN, W_SYN, dtype=torch.float64)
    X = backproject(grid, _surface_depth(grid), K)[None]
    image = ray_gradient_image(X)
    assert image.shape == (1, 9, H_SYN, W_SYN)
    rays = (X / X.norm(dim=-1, keepdim=True)).permute(0, 3, 1, 2)
    torch.testing.assert_close(image[:, 0:3], rays)
    # central differences of the (depth independent) pinhole rays, away from the reflect-padded border
    ref_u = (rays[..., 2:] - rays[..., :-2]) / 2
    ref_v = (rays[..., 2:, :] - rays[..., :-2, :]) / 2
    torch.testing.assert_close(image[:, 3:6, 1:-1, 1:-1], ref_u[..., 1:-1, :], atol=1e-6, rtol=0)
    torch.testing.assert_close(image[:, 6:9, 1:-1, 1:-1], ref_v[..., 1:-1], atol=1e-6, rtol=0)


def test_ray_gradient_kernel_is_unbiased_on_a_linear_ramp_up_to_the_border():
    # §2.4: the normalised kernels return exactly the unit derivative on a ramp. With reflect padding
    # the border column would read 0 (and a pixel starting there could never move); the linear
    # extrapolation keeps it exact there too.
    from pow3rmap.tracking.matching import ray_gradients_into

    grid = pixel_grid(6, 8, dtype=torch.float64)  # (6, 8, 2)
    image = torch.empty(1, 6, 8, 9, dtype=torch.float64)
    image[..., 0:3] = (2.0 * grid[..., 0] - 0.5 * grid[..., 1])[..., None]  # the ramp in all three channels
    out = ray_gradients_into(image)
    torch.testing.assert_close(out[..., 3:6], torch.full((1, 6, 8, 3), 2.0, dtype=torch.float64))
    torch.testing.assert_close(out[..., 6:9], torch.full((1, 6, 8, 3), -0.5, dtype=torch.float64))


# --------------------------------------------------------------------------------------------------
# synthetic rays with a known warp
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_recovers_a_known_subpixel_warp_from_identity(dtype):
    X11, X21, truth = _synthetic_pair(dtype=dtype)
    m = match_projective(X11, X21, CFG)
    assert m.idx.dtype == torch.int64 and m.valid.dtype == torch.bool and m.uv.dtype == dtype
    assert m.idx.shape == m.valid.shape == (1, H_SYN * W_SYN) and m.uv.shape == (1, H_SYN * W_SYN, 2)
    _assert_recovers_warp(m, truth, H_SYN, W_SYN)


def test_recovers_the_warp_from_a_given_warm_start():
    X11, X21, truth = _synthetic_pair()
    # the previous frame's matches: the truth of a slightly different warp, rounded
    previous = truth + torch.tensor([-0.6, 0.4], dtype=torch.float64)
    previous[:, 0] = previous[:, 0].clamp(0, W_SYN - 1)
    previous[:, 1] = previous[:, 1].clamp(0, H_SYN - 1)
    init_idx = _rounded_index(previous, W_SYN)[None]
    m = match_projective(X11, X21, CFG, init_idx=init_idx)
    _assert_recovers_warp(m, truth, H_SYN, W_SYN)
    # starting at the answer's own pixel lands on the same position (where there is an answer)
    m_exact = match_projective(X11, X21, CFG, init_idx=m.idx)
    interior = _inside(truth, H_SYN, W_SYN, margin=1.0)
    torch.testing.assert_close(m_exact.uv[0][interior], m.uv[0][interior], atol=1e-3, rtol=0)


def test_border_pixels_are_reachable_and_outside_truths_are_invalid():
    def shift_left_up(uv, H, W):  # every truth moves 2 px left and 3 px up: columns 0/1 map to -2/-1
        return torch.tensor([-2.0, -3.0], dtype=uv.dtype).expand_as(uv)

    X11, X21, truth = _synthetic_pair(warp=shift_left_up)
    m = match_projective(X11, X21, CFG)
    u_true, v_true = truth[:, 0], truth[:, 1]
    on_border = ((u_true == 0) & (v_true >= 0)) | ((v_true == 0) & (u_true >= 0))
    assert on_border.sum() > 50
    assert m.valid[0][on_border].all()
    assert (m.idx[0] == _rounded_index(truth, W_SYN))[on_border].all()
    # one pixel or more outside image 1: the ray error cannot converge at the clamped border
    outside = (u_true <= -1) | (v_true <= -1)
    assert not m.valid[0][outside].any()


def test_pixel_is_the_rounded_position_not_the_truncated_one():
    def shift(uv, H, W):  # +0.7 px: truncation would give the pixel to the left
        return torch.tensor([0.7, 0.0], dtype=uv.dtype).expand_as(uv)

    X11, X21, truth = _synthetic_pair(warp=shift)
    m = match_projective(X11, X21, CFG)
    interior = _inside(truth, H_SYN, W_SYN, margin=1.0)
    u_pixel = m.idx[0] % W_SYN
    assert (u_pixel == truth[:, 0].round().long())[interior].all()


# --------------------------------------------------------------------------------------------------
# oracle pointmaps of real frames (ICL-NUIM living room, frames 0 and 4: 9 cm apart)
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def real_pair():
    return _load_real_pair()


def _load_real_pair():
    """X11 = frame 0's back-projected depth, X21 = frame 4's in frame-0 coordinates, both (1, H, W, 3)
    float32, plus the projective truth π_K(X21) (P, 2), its depth (P,) and the valid-depth masks."""
    seq = open_sequence(SAMPLE, max_frames=5)
    f0, f4 = seq[0], seq[4]
    K = torch.tensor(f0.K, dtype=torch.float64)
    T_0_4 = torch.tensor(np.linalg.inv(f0.pose_gt) @ f4.pose_gt)
    X11 = backproject_depth(torch.tensor(f0.depth, dtype=torch.float64), K)
    X4 = backproject_depth(torch.tensor(f4.depth, dtype=torch.float64), K)
    X21 = X4 @ T_0_4[:3, :3].T + T_0_4[:3, 3]
    has_depth4 = torch.tensor(f4.depth > 0).reshape(-1)
    X21[~has_depth4.reshape(f4.depth.shape)] = 0.0  # no depth stays "no point" after the transform
    truth, z = project(X21.reshape(-1, 3), K)
    return dict(
        X11=X11[None].float(),
        X21=X21[None].float(),
        truth=truth,
        z=z,
        has_depth0=torch.tensor(f0.depth > 0).reshape(-1),
        has_depth4=has_depth4,
        H=f0.depth.shape[0],
        W=f0.depth.shape[1],
    )


@pytest.fixture(scope="module")
def real_matches(real_pair):
    return match_projective(real_pair["X11"], real_pair["X21"], CFG)


def _oracle_visible(pair):
    """Pixels of image 2 that image 1 sees: truth inside, in front, and image 1's depth at the rounded
    truth within the 3D gate of the point (a z-buffer test; occluded or disoccluded pixels fail it)."""
    H, W, truth = pair["H"], pair["W"], pair["truth"]
    inside = _inside(truth, H, W, margin=0.0) & (pair["z"] > 0) & pair["has_depth4"]
    rounded = truth.round().long()
    col = rounded[:, 0].clamp(0, W - 1)
    row = rounded[:, 1].clamp(0, H - 1)
    n1 = row * W + col
    X11 = pair["X11"][0].reshape(-1, 3).double()
    close = (X11[n1] - pair["X21"][0].reshape(-1, 3).double()).norm(dim=-1) < CFG.max_distance
    return inside, inside & pair["has_depth0"][n1] & close


def test_real_frames_match_the_projective_truth(real_pair, real_matches):
    m, truth = real_matches, real_pair["truth"]
    inside, _ = _oracle_visible(real_pair)
    judged = inside & m.valid[0]
    assert judged.float().mean() > 0.85
    err = (m.uv[0].double() - truth).norm(dim=-1)
    assert (err[judged] < 0.05).float().mean() > 0.95  # measured 99.99 %, median error 1e-4 px


def test_real_frames_valid_fraction_agrees_with_a_zbuffer_oracle(real_pair, real_matches):
    # 9 cm of sideways motion in a room 1-3 m deep: 4.0 % of frame 4 leaves frame 0's view and ~2 %
    # falls on occlusions or missing depth (the z-buffer oracle below sees 94.0 %), so 0.90-0.97 of
    # the pixels should match (measured 0.935); and the matcher's verdict must agree with the oracle
    # almost everywhere (measured 99.25 %: the disagreements sit on depth edges and next to holes,
    # where rounding the truth picks either side or the sampled ray mixes in a missing neighbour).
    m = real_matches
    _, visible = _oracle_visible(real_pair)
    fraction = m.valid_fraction
    assert isinstance(fraction, torch.Tensor) and fraction.shape == (1,)
    assert 0.90 < float(fraction) < 0.97
    assert (m.valid[0] == visible).float().mean() > 0.98


def test_3d_gate_rejects_points_pushed_along_their_ray(real_pair, real_matches):
    X21 = real_pair["X21"].clone()
    flat = X21.view(-1, 3)
    gen = torch.Generator().manual_seed(0)
    corrupt = torch.rand(flat.shape[0], generator=gen) < 0.10
    rays = flat / flat.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    flat[corrupt] += 0.5 * rays[corrupt]
    m = match_projective(real_pair["X11"], X21, CFG)
    base = real_matches
    assert corrupt.float().mean() > 0.09
    # the ray error does not see the push: same convergence and, where converged, the same position
    # (up to float32 rounding of the re-normalised target; unconverged pixels wander chaotically)
    assert torch.equal(m.converged, base.converged)
    judged = corrupt & base.converged[0]
    assert judged.sum() > 0.09 * corrupt.numel() * 0.9
    torch.testing.assert_close(m.uv[0][judged], base.uv[0][judged], atol=0.01, rtol=0)
    # ... but the distance test does: every pushed match that was valid is now rejected. (A handful
    # of pushed points that were occluded land on the background surface behind and become valid.)
    was_valid = corrupt & base.valid[0]
    assert was_valid.sum() > 0.9 * corrupt.sum()
    assert not m.valid[0][was_valid].any()
    assert torch.equal(m.valid[0][~corrupt], base.valid[0][~corrupt])


# --------------------------------------------------------------------------------------------------
# robustness and API
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_nan_inf_and_zero_points_are_invalid_and_do_not_propagate(device, dtype):
    X11, X21, truth = _synthetic_pair(dtype=dtype, device=device)
    bad = [(5, 7), (20, 30), (47, 63)]
    X11[0, 10, 12] = float("nan")
    X11[0, 30, 40] = float("inf")
    X11[0, 31, 40] = 0.0
    for (r, c), value in zip(bad, [float("nan"), float("-inf"), 0.0]):
        X21[0, r, c] = value
    X21[0, 40, 5, 1] = float("nan")  # a single bad coordinate poisons the point
    m = match_projective(X11, X21, CFG)
    assert m.uv.device.type == device and m.idx.device.type == device
    assert torch.isfinite(m.uv).all()
    assert ((m.idx >= 0) & (m.idx < H_SYN * W_SYN)).all()
    for r, c in bad + [(40, 5)]:
        assert not m.valid[0, r * W_SYN + c]
    # nothing may match onto the invalid points of image 1
    for r, c in [(10, 12), (30, 40), (31, 40)]:
        assert not (m.valid[0] & (m.idx[0] == r * W_SYN + c)).any()
    # and the rest of the image is unaffected
    assert m.valid[0].float().mean() > 0.7
    assert (ray_gradient_image(X11).isfinite()).all()


def test_all_invalid_inputs_give_no_matches_and_finite_outputs():
    X = torch.full((1, 6, 8, 3), float("nan"), dtype=torch.float64)
    m = match_projective(X, torch.zeros_like(X), CFG)
    assert not m.valid.any() and torch.isfinite(m.uv).all()
    assert float(m.valid_fraction) == 0.0


def test_batch_of_two_equals_two_single_calls():
    X11a, X21a, _ = _synthetic_pair()
    X11b, X21b, _ = _synthetic_pair(warp=lambda uv, H, W: -0.5 * _smooth_warp(uv, H, W))
    X11b = X11b * 1.3  # a different scene scale
    X21b = X21b * 1.3
    init = torch.stack([torch.arange(H_SYN * W_SYN), torch.arange(H_SYN * W_SYN).flip(0)])
    both = match_projective(torch.cat([X11a, X11b]), torch.cat([X21a, X21b]), CFG, init_idx=init)
    for i, (X11, X21) in enumerate([(X11a, X21a), (X11b, X21b)]):
        one = match_projective(X11, X21, CFG, init_idx=init[i : i + 1])
        assert torch.equal(both.idx[i], one.idx[0])
        assert torch.equal(both.valid[i], one.valid[0])
        torch.testing.assert_close(both.uv[i], one.uv[0], atol=1e-9, rtol=0)
    assert both.valid_fraction.shape == (2,)


@pytest.mark.parametrize("device", DEVICES)
def test_runs_on_the_inputs_device(device):
    X11, X21, truth = _synthetic_pair(dtype=torch.float32, device=device)
    m = match_projective(X11, X21, CFG, init_idx=torch.arange(H_SYN * W_SYN, device=device)[None])
    assert m.idx.device.type == m.valid.device.type == m.uv.device.type == device
    _assert_recovers_warp(m, truth, H_SYN, W_SYN)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA is not available here")
def test_no_host_device_synchronisation_on_cuda():
    X11, X21, _ = _synthetic_pair(dtype=torch.float32, device="cuda")
    init = torch.arange(H_SYN * W_SYN, device="cuda")[None]
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")  # any synchronising call inside raises
    try:
        m = match_projective(X11, X21, CFG, init_idx=init)
        m.valid_fraction
    finally:
        torch.cuda.set_sync_debug_mode("default")


def test_out_of_range_warm_start_is_clamped_not_an_error():
    X11, X21, truth = _synthetic_pair()
    init = torch.full((1, H_SYN * W_SYN), 10**9, dtype=torch.int64)
    init[0, ::2] = -5
    m = match_projective(X11, X21, CFG, init_idx=init)
    assert torch.isfinite(m.uv).all() and ((m.idx >= 0) & (m.idx < H_SYN * W_SYN)).all()


def test_shape_and_dtype_errors_are_explicit():
    X = torch.zeros(1, 6, 8, 3)
    with pytest.raises(ValueError, match="B, H, W, 3"):
        match_projective(X[0], X[0], CFG)
    with pytest.raises(ValueError, match="differ in shape"):
        match_projective(X, X[:, :5], CFG)
    with pytest.raises(ValueError, match="dtype and device"):
        match_projective(X, X.double(), CFG)
    with pytest.raises(ValueError, match="init_idx"):
        match_projective(X, X, CFG, init_idx=torch.zeros(1, 5, dtype=torch.int64))
    with pytest.raises(TypeError, match="integer init_idx"):
        match_projective(X, X, CFG, init_idx=torch.zeros(1, 48))


# --------------------------------------------------------------------------------------------------
# CPU implementation details that must not change a value
# --------------------------------------------------------------------------------------------------


def _assert_identical(a: Matches, b: Matches):
    for name in ("idx", "valid", "uv", "converged"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name


@pytest.mark.parametrize("threads, crop", [(1, 0), (2, 0), (3, 1)])
def test_cpu_pixel_blocking_changes_no_bit(real_pair, monkeypatch, threads, crop):
    # The CPU runs the LM in cache-sized chunks of pixels, each split into one grid_sample batch row
    # per thread (383·511 pixels do not divide into 3 rows: the padding path). Pixels never
    # interact, so the result must be bit-identical to one block over all pixels.
    import pow3rmap.tracking.matching as matching

    H, W = real_pair["H"] - crop, real_pair["W"] - crop
    X11, X21 = real_pair["X11"][:, :H, :W], real_pair["X21"][:, :H, :W]
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        blocked = match_projective(X11, X21, CFG)
        assert matching._cpu_blocking(1, H * W, torch.device("cpu")) != (1, 1)
        monkeypatch.setattr(matching, "_cpu_blocking", lambda B, P, device: (1, 1))
        _assert_identical(blocked, match_projective(X11, X21, CFG))
    finally:
        torch.set_num_threads(previous)


def test_cpu_pixel_blocking_of_a_batch_with_padding_changes_no_bit(monkeypatch):
    import pow3rmap.tracking.matching as matching

    X11a, X21a, _ = _synthetic_pair(dtype=torch.float32)
    X11b, X21b, _ = _synthetic_pair(warp=lambda uv, H, W: -0.5 * _smooth_warp(uv, H, W), dtype=torch.float32)
    X11, X21 = torch.cat([X11a, X11b]), torch.cat([X21a, 1.3 * X21b])
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        monkeypatch.setattr(matching, "_CPU_CHUNK_PIXELS_PER_THREAD", 500)  # 2 × 3072 pixels: 7 chunks, padded
        assert matching._cpu_blocking(2, H_SYN * W_SYN, torch.device("cpu")) == (1, 7)
        blocked = match_projective(X11, X21, CFG)
        monkeypatch.setattr(matching, "_cpu_blocking", lambda B, P, device: (1, 1))
        _assert_identical(blocked, match_projective(X11, X21, CFG))
    finally:
        torch.set_num_threads(previous)


def test_where_free_unit_rays_equal_the_masked_formula():
    # _unit_rays selects by arithmetic (x/(‖x‖/ok), nan_to_num) instead of torch.where; it must give
    # exactly the masked formula, also on NaN, ±inf, zero and norm-overflowing points.
    from pow3rmap.tracking.matching import _unit_rays

    gen = torch.Generator().manual_seed(0)
    X = torch.randn(1000, 3, generator=gen)
    nan, inf = float("nan"), float("inf")
    X[:5] = torch.tensor([[nan, 1, 1], [1, inf, 1], [1, 1, -inf], [0, 0, 0], [3e38, 3e38, 1]])
    rays, ok = _unit_rays(X)
    norm = torch.linalg.vector_norm(X, dim=-1)
    ok_ref = torch.isfinite(X).all(-1) & (norm > 0) & torch.isfinite(norm)
    rays_ref = torch.where(ok_ref[:, None], X / torch.where(ok_ref, norm, 1.0)[:, None], 0.0)
    assert torch.equal(ok, ok_ref) and torch.equal(rays, rays_ref)
    assert not ok[:5].any() and ok[5:].all()


def test_where_free_inverse_equals_the_masked_formula():
    from pow3rmap.tracking.matching import _inverse_where_positive

    det = torch.tensor([2.0, 1e-30, 1e-45, 0.0, -0.0, -3.0, float("nan"), float("inf"), float("-inf")])
    ref = torch.where(det > 0, det.reciprocal(), 0.0)
    assert torch.equal(_inverse_where_positive(det, out=torch.empty_like(det)), ref)
