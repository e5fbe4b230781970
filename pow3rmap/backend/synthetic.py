"""Synthetic keyframe graphs with known poses, for the backend's tests and `pow3rmap/tools/bench_backend.py`.

A camera moves inside a box room (walls at known distances, so every depth is exact); each keyframe's
depth is the ray-cast distance to the box. Correspondences of a directed edge i ← j are what an ideal
matcher returns: every pixel m of keyframe j is moved into camera i with the true poses and rounded
to the nearest pixel n, kept when it lands inside the image and agrees with keyframe i's depth
(no occlusion in a convex room, but the test also rejects grazing rounding errors). The rounding is
the problem's only noise: the true poses are its minimum to within a fraction of a pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..geometry.camera import pixel_rays
from ..geometry.lie import Sim3
from .graph import DirectedEdge
from .solver import KeyframeData

Tensor = torch.Tensor

ROOM_MIN = (-2.5, -1.5, -2.5)  # box corners in the world frame (metres)
ROOM_MAX = (2.5, 1.5, 3.5)


@dataclass(frozen=True)
class SyntheticGraph:
    poses: Tensor  # (N, 8) float64 true T_WC
    data: KeyframeData
    edges: list[DirectedEdge]
    pairs: list[tuple[int, int]]  # undirected edges (i < j)


def intrinsics(H: int, W: int) -> Tensor:
    f = 0.5 * W  # a 90° field of view: neighbouring keyframes on the lap overlap widely
    return torch.tensor([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)


def trajectory(N: int, radius: float = 1.0, seed: int = 0) -> Tensor:
    """(N, 8) float64 poses on a circle of ``radius`` (one lap for N keyframes), yawing as they go."""
    g = torch.Generator().manual_seed(seed)
    poses = []
    for k in range(N):
        a = 2 * math.pi * k / max(N, 1)
        yaw = a + 0.3 * math.sin(3 * a)
        pitch = 0.1 * float(torch.randn((), generator=g))
        R = _rotation_y(yaw) @ _rotation_x(pitch)
        t = torch.tensor([radius * math.sin(a), 0.2 * math.sin(2 * a), radius * (1 - math.cos(a))], dtype=torch.float64)
        M = torch.eye(4, dtype=torch.float64)
        M[:3, :3], M[:3, 3] = R, t
        poses.append(Sim3.from_matrix(M).data)
    return torch.stack(poses)


def room_depth(pose: Tensor, rays: Tensor) -> Tensor:
    """(P,) float64 depth z (along the optical axis) of the box room seen from the pose (8,)."""
    T = Sim3(pose)
    R, c = T.rotation_matrix, T.translation
    d = rays @ R.T  # ray directions in the world (unnormalised; z-component of the camera ray is 1)
    lo, hi = torch.tensor(ROOM_MIN, dtype=torch.float64), torch.tensor(ROOM_MAX, dtype=torch.float64)
    with np.errstate(divide="ignore"):
        t_lo, t_hi = (lo - c) / d, (hi - c) / d
    t_exit = torch.maximum(t_lo, t_hi).nan_to_num(float("inf")).min(-1).values  # first wall hit from inside
    return t_exit  # rays have z = 1 in the camera, so the parameter is the depth


def correspondences(i: int, j: int, poses: Tensor, depth: Tensor, rays: Tensor, K: Tensor, H: int, W: int,
                    q: float, stride: int = 1) -> DirectedEdge:
    """The ideal matcher's direction i ← j (see the module docstring)."""
    m = torch.arange(H * W)
    if stride > 1:
        m = m[((m // W) % stride == 0) & ((m % W) % stride == 0)]
    X_j = rays[m] * depth[j, m, None]
    T_ij = Sim3(poses[i]).inv() * Sim3(poses[j])
    P = T_ij.act(X_j)
    uv = P[:, :2] / P[:, 2:] * torch.stack([K[0, 0], K[1, 1]]) + torch.stack([K[0, 2], K[1, 2]])
    u, v = torch.round(uv[:, 0]), torch.round(uv[:, 1])
    inside = (P[:, 2] > 0.05) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    n = (v.clamp(0, H - 1) * W + u.clamp(0, W - 1)).long()
    agree = (depth[i, n] - P[:, 2]).abs() < 0.02 * P[:, 2]
    keep = inside & agree
    # Stored as the backend stores edges (10 bytes per correspondence: int32 pixels, float16 Q).
    return DirectedEdge(i, j, m[keep].to(torch.int32), n[keep].to(torch.int32),
                        torch.full((int(keep.sum()),), q, dtype=torch.float16))


def make_graph(N: int, H: int = 48, W: int = 64, loops: int = 0, loop_pairs=None, seed: int = 0,
               q: float = 2.0, stride: int = 1, device="cpu") -> SyntheticGraph:
    """N keyframes on one lap of a circle, consecutive edges plus loop edges.

    Loop edges: ``loop_pairs`` if given, else ``loops`` random pairs of keyframes at most a quarter lap
    apart (any farther and the views share little), seeded.
    """
    K = intrinsics(H, W)
    rays = pixel_rays(H, W, K)
    poses = trajectory(N, seed=seed)
    depth = torch.stack([room_depth(p, rays) for p in poses])
    pairs = [(k - 1, k) for k in range(1, N)]
    if loop_pairs is not None:
        pairs += [tuple(sorted(p)) for p in loop_pairs]
    else:
        g = torch.Generator().manual_seed(seed + 1)
        while len(pairs) < N - 1 + loops:
            a = int(torch.randint(0, N, (), generator=g))
            b = (a + int(torch.randint(2, max(3, N // 4), (), generator=g))) % N
            if a != b and (min(a, b), max(a, b)) not in pairs:
                pairs.append((min(a, b), max(a, b)))
    edges = []
    for i, j in pairs:
        for a, b in ((i, j), (j, i)):
            e = correspondences(a, b, poses, depth, rays, K, H, W, q, stride)
            edges.append(DirectedEdge(e.i, e.j, e.pix_j.to(device), e.pix_i.to(device), e.q.to(device)))
    data = KeyframeData(depth=depth.float().to(device), confidence=torch.ones(N, H * W, device=device),
                        rays=rays.float().to(device), K=K.float().to(device), H=H, W=W)
    return SyntheticGraph(poses.to(device), data, edges, pairs)


def perturb(poses: Tensor, rotation: float, translation: float, log_scale: float, seed: int = 0,
            keep=(0,)) -> Tensor:
    """Poses moved by random left Sim(3) increments (radians, metres, log-scale std. devs.), except ``keep``."""
    g = torch.Generator().manual_seed(seed)
    N = poses.shape[0]
    xi = torch.cat([translation * torch.randn(N, 3, generator=g, dtype=torch.float64),
                    rotation * torch.randn(N, 3, generator=g, dtype=torch.float64),
                    log_scale * torch.randn(N, 1, generator=g, dtype=torch.float64)], -1).to(poses.device)
    xi[list(keep)] = 0.0
    return Sim3(poses).retr(xi).data


def _rotation_y(a: float) -> Tensor:
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=torch.float64)


def _rotation_x(a: float) -> Tensor:
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=torch.float64)
