"""The hybrid mode's torch point-to-plane ICP: the paper's normals and gates, checked on exact depth.

Scenes: the synthetic box room of `pow3rmap.backend.synthetic` (exact ray-cast depth, planes at 1-4 m).
"""

import math

import numpy as np
import pytest
import torch

from pow3rmap.backend.synthetic import intrinsics, room_depth
from pow3rmap.geometry.camera import pixel_rays
from pow3rmap.geometry.lie import SE3, Sim3
from pow3rmap.testing import DEVICES
from pow3rmap.tracking.torch_icp import icp_point_to_plane, vertex_pyramid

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
