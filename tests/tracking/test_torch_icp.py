"""The hybrid mode's torch point-to-plane ICP: the paper's normals and gates, checked on exact depth.

Scenes: the synthetic box room of `pow3rmap.backend.synthetic` (exact ray-cast depth, planes at 1-4 m); the
bilateral filter of the normals on real sensor depth (the bundled ICL-NUIM sample, TUM fr1/rpy when present).
"""

import math

import cv2
import numpy as np
import pytest
import torch

from pow3rmap.backend.synthetic import intrinsics, room_depth
from pow3rmap.geometry.camera import pixel_rays
from pow3rmap.geometry.lie import SE3, Sim3
from pow3rmap.io.datasets import open_sequence
from pow3rmap.testing import BUNDLED_SAMPLE, CUDA, DEVICES, SHARED_DATA, count_host_reads
from pow3rmap.tracking.torch_icp import bilateral_filter, icp_point_to_plane, vertex_pyramid

H, W = 96, 128
PAPER = dict(iterations=(6, 4, 3), huber=0.02, gate=0.10, normal_angle_deg=30.0, max_cost_rise=0.05,
             cost_floor=1e-4, min_inlier_fraction=0.30)


def _pair(xi, device="cpu"):
    K = intrinsics(H, W)
    rays = pixel_rays(H, W, K)
    A = Sim3.identity(dtype=torch.float64)
    A.data[2] = 0.5
    B_se3 = SE3.exp(torch.tensor(xi, dtype=torch.float64)) * SE3(A.data[:7])
    B = Sim3(torch.cat([B_se3.data, torch.ones(1, dtype=torch.float64)]))
    zA, zB = (room_depth(T.data, rays).reshape(H, W).float().to(device) for T in (A, B))
    T_true = (Sim3(A.data).inv() * B).matrix().numpy()
    return zA, zB, K.to(device), T_true


def _errors(T, T_true):
    D = np.linalg.inv(T_true) @ T
    return np.linalg.norm(D[:3, 3]), math.degrees(math.acos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))


@pytest.mark.parametrize("device", DEVICES)
def test_recovers_a_known_motion_from_the_identity(device):
    # 2 cm / 1.5 cm / 1.5 cm and about 1.5° between the cameras; exact depth, so the answer is exact up to
    # float32 rounding and the 1-pixel association (measured 0.02 mm, 0.0002°).
    zA, zB, K, T_true = _pair([0.02, -0.01, 0.015, 0.01, -0.015, 0.02], device)
    r = icp_point_to_plane(vertex_pyramid(zB, K, 3, 10.0), vertex_pyramid(zA, K, 3, 10.0), np.eye(4), **PAPER)
    assert r.ok and r.inlier_fraction > 0.9
    dt, dr = _errors(r.T_target_source, T_true)
    assert dt < 1e-3 and dr < 0.05


def test_normals_are_invalid_across_depth_steps_holes_and_the_border():
    z = torch.full((20, 30), 1.0)
    z[:, 15:] = 1.2  # a 20 % step between columns 14 and 15
    z[5, 5] = 0.0  # a hole
    K = torch.tensor([[30.0, 0, 14.5], [0, 30.0, 9.5], [0, 0, 1]])
    n = vertex_pyramid(z, K, 1, 10.0).normals[0]
    ok = torch.isfinite(n[..., 0])
    assert not ok[:, 14:16].any()  # both sides of the step
    assert not ok[5, 4:7].any() and not ok[4:7, 5].any()  # the hole and its four neighbours
    assert not ok[0].any() and not ok[-1].any() and not ok[:, 0].any() and not ok[:, -1].any()
    assert ok[8:-2, 2:12].all() and ok[2:-2, 18:-2].all()  # elsewhere (away from the hole) all valid
    # Away from them: the plane z = const faces the camera, n = (0, 0, -1).
    assert torch.allclose(n[10, 8], torch.tensor([0.0, 0.0, -1.0]), atol=1e-6)


def test_the_normal_angle_gate_rejects_disagreeing_normals():
    # The same pair with a 0° gate (cos = 1: nothing passes) is refused for lack of inliers, while the
    # paper's 30° accepts nearly every pixel.
    zA, zB, K, _ = _pair([0.01, 0.0, 0.0, 0.0, 0.01, 0.0])
    src, tgt = vertex_pyramid(zB, K, 3, 10.0), vertex_pyramid(zA, K, 3, 10.0)
    strict = icp_point_to_plane(src, tgt, np.eye(4), **{**PAPER, "normal_angle_deg": 0.0})
    assert not strict.ok and "inliers" in strict.reason
    assert icp_point_to_plane(src, tgt, np.eye(4), **PAPER).inlier_fraction > 0.9


@pytest.mark.parametrize("device", DEVICES)
def test_one_host_read_per_call_and_no_raising_solve(device):
    # The budget of issue 19: the loop (13 Gauss-Newton steps here) reads nothing; the pose, costs and
    # inlier count come back in one read at the end. torch.linalg.solve would read its info flag every
    # step on a GPU (13 syncs), so the raising linalg calls must not appear at all.
    zA, zB, K, _ = _pair([0.02, -0.01, 0.015, 0.01, -0.015, 0.02], device)
    src, tgt = vertex_pyramid(zB, K, 3, 10.0), vertex_pyramid(zA, K, 3, 10.0)
    with count_host_reads() as reads:
        r = icp_point_to_plane(src, tgt, np.eye(4), **PAPER)
    assert r.ok
    assert reads.total() <= 1, dict(reads)
    assert not [k for k in reads if k.startswith("torch.linalg")], dict(reads)


def _refusing_solve_ex(refuse):
    """torch.linalg.solve_ex as it answers a singular system (LAPACK info > 0, an infinite step) on the calls
    numbered in ``refuse`` (0-based), the real one otherwise."""
    real, calls = torch.linalg.solve_ex, []

    def solve_ex(A, B, **kwargs):
        calls.append(None)
        if len(calls) - 1 in refuse:
            return torch.full_like(B, math.inf), torch.ones((), dtype=torch.int32, device=A.device)
        return real(A, B, **kwargs)

    return solve_ex


def test_singular_steps_are_refused_and_reported_not_raised(monkeypatch):
    zA, zB, K, T_true = _pair([0.02, -0.01, 0.015, 0.01, -0.015, 0.02])
    src, tgt = vertex_pyramid(zB, K, 3, 10.0), vertex_pyramid(zA, K, 3, 10.0)
    T_init = np.eye(4)
    T_init[:3, 3] = [0.01, 0.0, 0.0]
    # Every step singular: no step is taken, so the pose is exactly the start, and the verdict says why.
    monkeypatch.setattr(torch.linalg, "solve_ex", _refusing_solve_ex(range(13)))
    r = icp_point_to_plane(src, tgt, T_init, **PAPER)
    assert not r.ok and r.reason == "singular normal equations in 13 of 13 steps"
    assert np.array_equal(r.T_target_source, T_init)
    # One singular step (the 5th): the others still converge (within 1 mm and 0.05° of the truth, as
    # above), the pose stays finite, and the frame is still refused, counted once.
    monkeypatch.setattr(torch.linalg, "solve_ex", _refusing_solve_ex({4}))
    r = icp_point_to_plane(src, tgt, T_init, **PAPER)
    assert not r.ok and r.reason == "singular normal equations in 1 of 13 steps"
    dt, dr = _errors(r.T_target_source, T_true)
    assert dt < 1e-3 and dr < 0.05


def _depth_frames():
    frames = [open_sequence(BUNDLED_SAMPLE)[0].depth]  # ICL-NUIM (synthetic noise), always present
    tum = SHARED_DATA / "tum_fr1_rpy_first30"
    if tum.is_dir():  # raw Kinect depth with 25 % holes
        frames.append(open_sequence(tum)[0].depth)
    return frames


def test_bilateral_filter_matches_opencv_on_sensor_depth():
    # The normals' filter (5 px, σ 5 cm, σ_space 3 px) in torch against cv2.bilateralFilter, every pixel,
    # holes and border included. The filter itself moves the depth by a median 0.4-1.2 mm on these frames.
    # Bounds: OpenCV interpolates its depth weight in 4096 bins over the depth range (~0.7 mm bins at
    # 2.8 m), an error of at most h²/8σ² ≈ 2e-5 of a weight, i.e. ~1 µm of depth, plus float32 rounding
    # (0.24 µm ulp at 2-4 m). Measured: median 0.12 µm, max 1.2 µm (ICL, TUM, 7-Scenes). A square window,
    # a replicated border or σ_space 2.5 px instead of 3 each differ by 1-23 mm somewhere.
    for d in _depth_frames():
        ref = cv2.bilateralFilter(d, 5, 0.05, 3.0)
        err = np.abs(bilateral_filter(torch.from_numpy(d), 5, 0.05, 3.0).numpy() - ref)
        assert np.median(err) < 1e-6 and err.max() < 1e-5, (np.median(err), err.max())


@CUDA
def test_bilateral_filter_on_the_device_agrees_with_the_cpu():
    d = torch.from_numpy(_depth_frames()[-1])
    # Same ops, other kernels (exp, summation order): float32 rounding, well below the 1 µm of OpenCV's.
    err = (bilateral_filter(d.to("cuda"), 5, 0.05, 3.0).cpu() - bilateral_filter(d, 5, 0.05, 3.0)).abs()
    assert err.max() < 1e-6
