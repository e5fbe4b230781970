"""Sim(3) frame-to-keyframe solver: known answers on oracle pointmaps of real frames, lost cases as statuses.

Oracle pointmaps: X_k is the keyframe's back-projected depth (exactly ray-constrained), and the frame's
matched points are X_f[n] = T_fk·X_k[n] from ground truth: what perfect matching and a perfect network
would give. A known similarity is applied on top (the frame's points are scaled by 1.3, so the true
T_kf has s = 1/1.3), and every solve starts from the identity.
"""

import dataclasses
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from pow3rmap.config import TrackingConfig
from pow3rmap.geometry.camera import backproject_depth, project
from pow3rmap.testing import in_image, project_log_depth_jacobian_left_sim3
from pow3rmap.geometry.lie import Sim3, quat_conjugate, quat_multiply, so3_log
from pow3rmap.io.datasets import open_sequence
from pow3rmap.tracking.sim3_solver import PROJECTION_MARGIN_PX, Sim3Solution, solve_frame_to_keyframe
from pow3rmap.testing import SHARED_DATA

REPO = Path(__file__).resolve().parents[2]
ICL = REPO / "pow3rmap" / "data" / "sample_icl_livingroom1"
TUM = SHARED_DATA / "tum_fr1_rpy_first30"
FRAME_SCALE = 1.3  # the frame's points are this much larger than metric: true s_kf = 1/1.3
# The result does not depend on check_every (test_result_does_not_depend_on_how_often_convergence_is_
# checked); 1 skips the frozen iterations that exist only to save CUDA syncs, so the suite runs faster.
FAST = dataclasses.replace(TrackingConfig(), check_every=1)

DEVICES = [
    "cpu",
    pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA not available")),
]


@dataclasses.dataclass
class Oracle:
    """float64 CPU correspondences of one keyframe/frame pair with their true T_kf."""

    X_f: torch.Tensor  # (P, 3) frame coordinates, FRAME_SCALE times metric
    X_k: torch.Tensor  # (P, 3) keyframe coordinates, metres
    valid: torch.Tensor  # (P,) keyframe depth present
    K: torch.Tensor  # (3, 3)
    H: int
    W: int
    T_true: Sim3  # maps the (scaled) frame points onto X_k

    def inputs(self, dtype=torch.float32, device="cpu", X_f=None):
        X_f = self.X_f if X_f is None else X_f
        to = dict(dtype=dtype, device=device)
        return X_f.to(**to), self.X_k.to(**to), self.valid.to(device), self.K.to(**to), self.H, self.W


def _oracle(path: Path, keyframe: int, frame: int) -> Oracle:
    seq = open_sequence(path, max_frames=max(keyframe, frame) + 1)
    k, f = seq[keyframe], seq[frame]
    K = torch.tensor(k.K, dtype=torch.float64)
    X_k = backproject_depth(torch.from_numpy(k.depth).double(), K).reshape(-1, 3)
    T_fk = torch.from_numpy(np.linalg.inv(f.pose_gt) @ k.pose_gt)  # keyframe camera -> frame camera
    X_f = FRAME_SCALE * (X_k @ T_fk[:3, :3].T + T_fk[:3, 3])
    unscale = Sim3(torch.tensor([0, 0, 0, 0, 0, 0, 1, 1 / FRAME_SCALE], dtype=torch.float64))
    T_true = Sim3.from_matrix(torch.linalg.inv(T_fk)) * unscale
    H, W = k.depth.shape
    return Oracle(X_f, X_k, X_k[:, 2] > 0, K, H, W, T_true)


@pytest.fixture(scope="module")
def icl():
    # frames 0 -> 4: 9.8 cm and 3.0 deg apart, clean synthetic depth
    return _oracle(ICL, 0, 4)


@pytest.fixture(scope="module")
def tum():
    if not TUM.is_dir():
        pytest.skip(f"TUM sample not present at {TUM}")
    # frames 0 -> 10 of fr1/rpy: 2.8 cm but 22.7 deg apart, real Kinect depth with holes
    return _oracle(TUM, 0, 10)


@pytest.fixture(params=["icl", "tum"])
def pair(request):
    return request.getfixturevalue(request.param)


def _errors(T: Sim3, T_true: Sim3) -> tuple[float, float, float]:
    """(translation error m, rotation error deg, relative scale error).

    T_kf maps into the metric keyframe camera, so its translation (the frame's camera centre in the
    keyframe) is already in metres. The angle comes from the quaternion log, which (unlike arccos of
    the trace) keeps its precision near zero.
    """
    T = Sim3(T.data.detach().double().cpu())
    dq = quat_multiply(quat_conjugate(T_true.quat_xyzw), T.quat_xyzw)
    return (
        float(torch.linalg.vector_norm(T.translation - T_true.translation)),
        math.degrees(float(torch.linalg.vector_norm(so3_log(dq)))),
        abs(float(T.scale / T_true.scale) - 1.0),
    )


def _solve(oracle: Oracle, cfg=FAST, dtype=torch.float32, device="cpu", X_f=None, valid=None,
           T_init=None) -> Sim3Solution:
    X_f, X_k, valid0, K, H, W = oracle.inputs(dtype, device, X_f)
    valid = valid0 if valid is None else valid.to(device)
    T_init = Sim3.identity(dtype=dtype, device=device) if T_init is None else T_init
    return solve_frame_to_keyframe(X_f, X_k, valid, K, H, W, T_init, cfg)


def _random_unit_vectors(n: int, generator: torch.Generator) -> torch.Tensor:
    d = torch.randn(n, 3, generator=generator, dtype=torch.float64)
    return d / torch.linalg.vector_norm(d, dim=-1, keepdim=True)


# --------------------------------------------------------------------------------------------------
# known answers
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("device", DEVICES)
def test_recovers_the_true_similarity_on_the_icl_pair(icl, device):
    sol = _solve(icl, cfg=TrackingConfig(), device=device)  # the shipped defaults
    t_err, r_err, s_err = _errors(sol.T_kf, icl.T_true)
    assert sol.ok and sol.reason == ""
    assert sol.T_kf.dtype == torch.float32 and sol.T_kf.device.type == device
    assert t_err <= 1e-3 and r_err <= 0.05 and s_err <= 1e-4
    # Gauss-Newton on exact data converges quadratically: a wrong Jacobian would show up as many
    # iterations (the fixed point itself does not depend on the Jacobian).
    assert sol.iterations <= 6
    assert sol.valid_fraction == pytest.approx(icl.valid.double().mean().item(), abs=1e-6)
    assert sol.cost < 1e-3  # float32 rounding of ~190k exact residuals


def test_recovers_the_true_similarity_on_the_tum_pair(tum):
    sol = _solve(tum)
    t_err, r_err, s_err = _errors(sol.T_kf, tum.T_true)
    assert sol.ok
    assert t_err <= 1e-3 and r_err <= 0.05 and s_err <= 1e-4
    assert sol.iterations <= 8  # 22.7 deg from an identity start


def test_float64_inputs_give_a_float64_pose_to_float64_precision(icl):
    sol = _solve(icl, dtype=torch.float64, T_init=Sim3.identity(dtype=torch.float64))
    t_err, r_err, s_err = _errors(sol.T_kf, icl.T_true)
    assert sol.ok and sol.T_kf.dtype == torch.float64
    assert t_err <= 1e-7 and r_err <= 1e-6 and s_err <= 1e-8  # measured ~1e-10: only the stopping rule


def test_result_does_not_depend_on_how_often_convergence_is_checked(icl):
    # Finished iterations are frozen on the device, so check_every only changes the wasted work.
    results = [_solve(icl, cfg=dataclasses.replace(TrackingConfig(), check_every=c)) for c in (1, 2)]
    assert results[0].iterations == results[1].iterations
    assert torch.equal(results[0].T_kf.data, results[1].T_kf.data)
    assert results[0].cost == results[1].cost


def test_normal_equations_match_the_geometry_jacobian(icl):
    # White-box check of the solver's own (structure-of-arrays) Jacobian rows against
    # project_log_depth_jacobian_left_sim3 and project(): H = AᵀA and g = Aᵀb built the slow way.
    from pow3rmap.tracking.sim3_solver import _Problem, _usable_pixels

    cfg = TrackingConfig()
    X_f, X_k, valid, K, H, W = icl.inputs(dtype=torch.float64)
    usable, X_f, X_k = _usable_pixels(X_f, X_k, valid, cfg.min_depth)
    T = Sim3.exp(torch.tensor([0.02, -0.01, 0.03, 0.01, 0.02, -0.01, 0.05], dtype=torch.float64))
    H_solver, g_solver, _ = _Problem(X_f, X_k, usable, K, H, W, cfg).linearise(T)

    P = T.act(X_f)
    uv, z = project(P, K)
    used = usable & (z > cfg.min_depth) & in_image(uv, H, W, border=-PROJECTION_MARGIN_PX)
    uv_k, z_k = project(X_k, K)
    r = torch.cat([uv_k - uv, (torch.log(z_k) - torch.log(z))[:, None]], dim=-1)
    r = torch.where(used[:, None], r, 0.0)
    sqrt_info = torch.tensor([1.0, 1.0, 1.0 / cfg.sigma_log_depth], dtype=torch.float64) * used[:, None]
    whitened = (sqrt_info * r).abs()
    robust = sqrt_info * torch.where(whitened <= cfg.huber, 1.0, cfg.huber / whitened).sqrt()
    J = torch.where(used[:, None, None], project_log_depth_jacobian_left_sim3(P, K), 0.0)
    A = (robust[..., None] * J).reshape(-1, 7)
    b = (robust * r).reshape(-1)
    assert 0.1 < used.double().mean() < 1.0  # some pixels leave the image: the mask is exercised
    assert torch.allclose(H_solver, A.T @ A, rtol=1e-12, atol=1e-12 * float(H_solver.abs().max()))
    assert torch.allclose(g_solver, A.T @ b, rtol=1e-12, atol=1e-12 * float(g_solver.abs().max()))


# --------------------------------------------------------------------------------------------------
# outliers and noise
# --------------------------------------------------------------------------------------------------


def test_huber_keeps_20_percent_gross_outliers_from_moving_the_pose(pair):
    # 20 % of the matches are displaced by 0.3 m in random directions: 50-100 px in the image.
    # Bounds: Huber caps each outlier's pull at k = 1.345 px per component, and their random
    # directions mostly cancel, so the pixel rows barely move. The log-depth row is NOT robust here:
    # with σ_z = 10, Huber would engage only at |Δlog z| > 13.45, so scale takes the plain mean of
    # the outliers' log-depth errors, 0.2·E[log(1 + dz/z)] ≈ −0.2·E[dz²]/(2z²) ≈ 1-2e-3 at z ≈ 1.4-1.8 m
    # (dz² = 0.3²/3); translation follows through the tz/scale coupling. Measured: ≤ 2.4 mm,
    # ≤ 0.07 deg, ≤ 2.4e-3; bounds 2x that, and 10x better than plain least squares.
    g = torch.Generator().manual_seed(0)
    outlier = torch.rand(pair.X_f.shape[0], generator=g) < 0.2
    X_f = pair.X_f + FRAME_SCALE * 0.3 * outlier[:, None] * _random_unit_vectors(pair.X_f.shape[0], g)
    robust = _solve(pair, X_f=X_f)
    plain = _solve(pair, X_f=X_f, cfg=dataclasses.replace(FAST, huber=1e12))
    t_err, r_err, s_err = _errors(robust.T_kf, pair.T_true)
    t_plain, r_plain, _ = _errors(plain.T_kf, pair.T_true)
    assert robust.ok
    assert t_err <= 5e-3 and r_err <= 0.15 and s_err <= 5e-3
    assert t_err * 10 < t_plain and r_err * 10 < r_plain


def test_5mm_point_noise_costs_well_under_a_millimetre_per_metre(pair):
    # Isotropic 5 mm noise on every frame point. With ~190k points the random part of the error is
    # ~1e-5 m (H⁻¹); what remains is the errors-in-variables bias of a projective fit with noise in
    # the transformed points: pixel noise ∝ 1/z favours pushing points away (tz > 0) by about
    # 2σ²/(z·E[x̄² + ȳ²]) ≈ 0.2-0.5 mm, and scale follows via log z. Measured ≤ 0.9 mm, ≤ 0.03 deg,
    # ≤ 5e-4 (also with tight tolerances, so it is not the stopping rule); bounds about 2x that.
    g = torch.Generator().manual_seed(1)
    X_f = pair.X_f + FRAME_SCALE * 0.005 * torch.randn(pair.X_f.shape, generator=g, dtype=torch.float64)
    sol = _solve(pair, X_f=X_f)
    t_err, r_err, s_err = _errors(sol.T_kf, pair.T_true)
    assert sol.ok
    assert t_err <= 2e-3 and r_err <= 0.05 and s_err <= 1e-3


def test_non_finite_points_are_treated_as_invalid(icl):
    g = torch.Generator().manual_seed(2)
    n = icl.X_f.shape[0]
    X_f = icl.X_f.clone()
    X_f[torch.rand(n, generator=g) < 0.10, 0] = float("nan")
    X_k = icl.X_k.clone()
    X_k[torch.rand(n, generator=g) < 0.05, 2] = float("inf")
    poisoned = dataclasses.replace(icl, X_k=X_k)
    sol = _solve(poisoned, X_f=X_f)
    t_err, r_err, s_err = _errors(sol.T_kf, icl.T_true)
    assert sol.ok and math.isfinite(sol.cost)
    assert t_err <= 1e-3 and r_err <= 0.05 and s_err <= 1e-4
    usable = icl.valid & torch.isfinite(X_f).all(-1) & torch.isfinite(X_k).all(-1)
    assert sol.valid_fraction == pytest.approx(usable.double().mean().item(), abs=1e-6)


def test_huge_finite_points_overflow_without_poisoning_the_solve(icl):
    # 40 frame points at z = 3e38 (finite float32). At the initial scale 2 they overflow to z = inf,
    # where u, v still land in the image; they must drop out there rather than turn the normal
    # equations into NaN (0·inf) and the frame into "lost". Once s < 1 they are finite gross
    # outliers in log z (≈ −88), whose pull Huber caps at k per point: the scale bias is at most
    # N_out·k·(1/σ_z) / (N·(1/σ_z)²) = 40·1.345·10 / 1.9e5 ≈ 2.8e-3.
    X_f = icl.X_f.clone()
    X_f[icl.valid.nonzero()[::5000, 0], 2] = 3e38  # z only: x/z -> 0 keeps u, v inside the image
    sol = _solve(icl, X_f=X_f, T_init=Sim3(torch.tensor([0, 0, 0, 0, 0, 0, 1, 2.0])))
    t_err, r_err, s_err = _errors(sol.T_kf, icl.T_true)
    assert sol.ok and math.isfinite(sol.cost)
    assert t_err <= 1e-3 and r_err <= 0.05 and s_err <= 3.5e-3


# --------------------------------------------------------------------------------------------------
# lost and degenerate cases: statuses, never exceptions
# --------------------------------------------------------------------------------------------------


def test_too_few_matches_is_lost_before_solving(icl):
    g = torch.Generator().manual_seed(3)
    valid = icl.valid & (torch.rand(icl.X_f.shape[0], generator=g) < 0.03)
    sol = _solve(icl, valid=valid)
    assert not sol.ok and "too few matched pixels" in sol.reason
    assert sol.iterations == 0 and sol.valid_fraction < 0.05
    assert torch.equal(sol.T_kf.data, Sim3.identity().data)  # the initial pose, unchanged


def test_all_points_identical_is_lost_or_finite_never_raised(icl):
    # One point repeated everywhere: the 7 pose parameters see only 3 distinct measurements.
    X_f, X_k, valid, K, H, W = icl.inputs()
    point = X_k[icl.valid.nonzero()[0, 0]]
    same = point.expand_as(X_k).clone()
    sol = solve_frame_to_keyframe(same, same, torch.ones_like(valid), K, H, W, Sim3.identity(), TrackingConfig())
    assert sol.ok is False and sol.reason == "normal equations not positive definite"
    assert torch.isfinite(sol.T_kf.data).all()


def test_every_point_behind_the_camera_is_lost_not_raised(icl):
    # An initial guess 100 m behind the scene: nothing projects, the normal equations are all zero.
    T_init = Sim3(torch.tensor([0, 0, -100.0, 0, 0, 0, 1, 1]))
    sol = _solve(icl, T_init=T_init)
    assert not sol.ok and sol.reason == "normal equations not positive definite"
    assert sol.iterations == 1
    assert torch.equal(sol.T_kf.data, T_init.data)


def test_malformed_arguments_raise(icl):
    X_f, X_k, valid, K, H, W = icl.inputs()
    with pytest.raises(ValueError):
        solve_frame_to_keyframe(X_f, X_k, valid, K, H, W + 1, Sim3.identity(), TrackingConfig())
    with pytest.raises(ValueError):
        solve_frame_to_keyframe(X_f, X_k, valid.float(), K, H, W, Sim3.identity(), TrackingConfig())


# --------------------------------------------------------------------------------------------------
# CUDA host syncs
# --------------------------------------------------------------------------------------------------


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA not available")
def test_cuda_solve_syncs_once_per_check(icl):
    # With check_every = max_iter the host reads a device value three times: the lost test before
    # solving, the one convergence check, and the result. A per-iteration sync would show ~50.
    cfg = dataclasses.replace(TrackingConfig(), check_every=TrackingConfig().max_iter)
    X_f, X_k, valid, K, H, W = icl.inputs(device="cuda")
    T_init = Sim3.identity(device="cuda")
    torch.cuda.synchronize()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            sol = solve_frame_to_keyframe(X_f, X_k, valid, K, H, W, T_init, cfg)
        finally:
            torch.cuda.set_sync_debug_mode("default")
    syncs = [w for w in caught if "synchroniz" in str(w.message).lower()]
    assert sol.ok
    assert len(syncs) <= 3, [str(w.message) for w in syncs]


# --------------------------------------------------------------------------------------------------
# CPU implementation details that must not change the result
# --------------------------------------------------------------------------------------------------


def test_pixel_chunks_do_not_change_the_normal_equations(icl, monkeypatch):
    # On the CPU the per-pixel work runs in cache-sized chunks whose float64 partial sums are added;
    # that may only change float64 rounding, not the float32 per-pixel values.
    import pow3rmap.tracking.sim3_solver as solver

    cfg = TrackingConfig()
    X_f, X_k, valid, K, H, W = icl.inputs()
    usable, X_f, X_k = solver._usable_pixels(X_f, X_k, valid, cfg.min_depth)
    T = Sim3.exp(torch.tensor([0.02, -0.01, 0.03, 0.01, 0.02, -0.01, 0.05], dtype=torch.float64))
    results = []
    for chunk in (10**9, 50000):  # one chunk; four chunks, the last one short
        monkeypatch.setattr(solver, "_CPU_CHUNK_PIXELS", chunk)
        problem = solver._Problem(X_f, X_k, usable, K, H, W, cfg)
        results.append((*problem.linearise(T), *problem.cost_at(T)))
    (H1, g1, c1, ca1, n1), (H4, g4, c4, ca4, n4) = results
    torch.testing.assert_close(H4, H1, rtol=1e-12, atol=1e-12 * float(H1.abs().max()))
    torch.testing.assert_close(g4, g1, rtol=1e-12, atol=1e-12 * float(g1.abs().max()))
    torch.testing.assert_close(c4, c1, rtol=1e-12, atol=0.0)
    torch.testing.assert_close(ca4, ca1, rtol=1e-12, atol=0.0)
    assert int(n4) == int(n1)


def test_where_free_usable_pixels_equal_the_masked_formula(icl):
    # _usable_pixels tests finiteness by (0·X)·1 = 0 and replaces by a 0/1 multiply instead of
    # torch.where; it must give exactly the masked formula on NaN, ±inf and huge points.
    from pow3rmap.tracking.sim3_solver import _usable_pixels

    X_f, X_k, valid, *_ = icl.inputs()
    X_f, X_k = X_f.clone(), X_k.clone()
    X_f[::7, 0] = float("nan")
    X_f[1::11, 2] = float("inf")
    X_k[2::13, 1] = float("-inf")
    X_k[3::17] = 3e38
    usable, F, K = _usable_pixels(X_f, X_k, valid, 1e-3)
    finite = torch.isfinite(X_f).all(-1) & torch.isfinite(X_k).all(-1)
    usable_ref = valid & finite & (X_k[:, 2] > 1e-3) & (X_f[:, 2] > 1e-3)
    harmless = torch.tensor([0.0, 0.0, 1.0])
    assert torch.equal(usable, usable_ref)
    assert torch.equal(F, torch.where(usable_ref[:, None], X_f, harmless))
    assert torch.equal(K, torch.where(usable_ref[:, None], X_k, harmless))


def test_cpu_solve_stops_at_convergence_whatever_check_every(icl, monkeypatch):
    # Reading the done flag is free on the CPU, so no frozen iteration may run there: exactly one
    # linearisation per reported iteration even with check_every = max_iter.
    import pow3rmap.tracking.sim3_solver as solver

    calls = []
    linearise = solver._Problem.linearise
    monkeypatch.setattr(solver._Problem, "linearise", lambda self, T: calls.append(1) or linearise(self, T))
    sol = _solve(icl, cfg=dataclasses.replace(TrackingConfig(), check_every=TrackingConfig().max_iter))
    assert sol.ok and 1 <= sol.iterations < TrackingConfig().max_iter
    assert len(calls) == sol.iterations
