"""Point-to-plane ICP in torch with the hybrid mode's gates (paper Sec. III-G, Eq. 8), CPU and CUDA.

Open3D's odometry kernel (used by the sensor front end) has no normal-angle test, so the hybrid ICP
frames use this one, which implements the paper's rules exactly:

- vertex and normal maps per pyramid level (level l keeps every 2^l-th pixel; K scaled to match);
  normals by central differences, valid only away from the border, holes and depth steps > 5 %
  between a pixel and any of its four neighbours, oriented towards the camera;
- projective association recomputed every iteration: the transformed source point is projected into
  the target and the nearest pixel taken;
- a correspondence counts when its 3D distance is < ``gate`` and the angle between the rotated
  source normal and the target normal is < ``normal_angle_deg``; residual n_tᵀ(T·p − q), Huber;
- Gauss-Newton on SE(3) with LEFT updates T ← Exp(δ)·T, coarse to fine.

The loop never reads a device value: each 6×6 system is solved on the device by ``torch.linalg.solve_ex``
(the LU of ``torch.linalg.solve``, whose error check would wait for the device every iteration); a
singular or non-finite step is replaced by no step and counted on the device. The pose, the finest
level's costs, the inlier count and that count travel back together: one host read per call, after the
last iteration. The iteration counts are fixed (no convergence test, which would need a read).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..geometry.camera import backproject_depth
from ..geometry.lie import SE3
from .icp import IcpResult

Tensor = torch.Tensor

DEPTH_STEP = 0.05  # neighbouring depths differing by more than this fraction break the surface: no normal


@dataclass(frozen=True)
class VertexPyramid:
    """Vertex (H_l, W_l, 3) and unit normal maps (NaN where invalid) with intrinsics, finest first."""

    vertices: list[Tensor]
    normals: list[Tensor]
    K: list[Tensor]
    valid_counts: list[Tensor]

    @property
    def levels(self) -> int:
        return len(self.vertices)


def vertex_pyramid(depth: Tensor, K: Tensor, levels: int, depth_max: float,
                   normal_depth: Tensor | None = None) -> VertexPyramid:
    """Pyramid of a depth map (H, W) metres (0 = none) with intrinsics K (3, 3).

    ``normal_depth``: an edge-preserving smoothed copy of the depth that the normals are computed from
    (raw Kinect depth makes central differences too noisy for a 30° gate); vertices stay raw.
    """
    vertices, normals, Ks, counts = [], [], [], []
    valid = (depth > 0) & (depth <= depth_max)
    z = torch.where(valid, depth, torch.zeros_like(depth)).float()
    zn = z if normal_depth is None else torch.where(valid, normal_depth, torch.zeros_like(depth)).float()
    K = K.float()
    for level in range(levels):
        if level:
            z, zn = z[::2, ::2], zn[::2, ::2]  # pixel u' = u/2 exactly: K scales by 1/2 (principal point too)
            K = K.clone()
            K[:2] = K[:2] / 2.0
            K[2, 2] = 1.0
        V = backproject_depth(z, K)
        vertices.append(V)
        normals.append(_normals(backproject_depth(zn, K) if normal_depth is not None else V, zn))
        Ks.append(K)
        counts.append((z > 0).sum())
    return VertexPyramid(vertices, normals, Ks, counts)


def bilateral_filter(depth: Tensor, diameter: int, sigma_depth: float, sigma_space: float) -> Tensor:
    """Edge-preserving smoothing of a depth map (H, W) metres on its own device -> (H, W) float32.

    OpenCV's ``cv2.bilateralFilter`` for float images, written as torch ops: the window is the disc of
    radius r = max(diameter // 2, 1) pixels; neighbour q of pixel p weighs
    exp(−|q − p|² / 2σ_space²) · exp(−(z_q − z_p)² / 2σ_depth²) (σ_space in pixels, σ_depth in metres); the
    image is mirrored at its border without repeating the edge pixel (OpenCV's BORDER_REFLECT_101); holes
    (0) take part as depth 0, as in OpenCV, where their weight against a surface at z is exp(−z²/2σ_depth²),
    nil at sensor depths. OpenCV tabulates the depth weight (4096 bins over the image's depth range,
    interpolated linearly); this computes it exactly, a difference of micrometres
    (tests/tracking/test_torch_icp.py). Exponents are clamped at −80 (a weight of 2e-35 against the
    centre's 1), which keeps float32 out of the subnormal range, slow on CPUs. All neighbours are stacked
    as one (k, H, W) tensor so that a GPU runs a dozen kernels, whatever the window.
    """
    if depth.ndim != 2:
        raise ValueError(f"bilateral_filter expects a depth map (H, W), got shape {tuple(depth.shape)}")
    if sigma_depth <= 0 or sigma_space <= 0:
        raise ValueError(f"bilateral_filter needs sigma_depth > 0 and sigma_space > 0, "
                         f"got {sigma_depth} and {sigma_space}")
    r = max(int(diameter) // 2, 1)
    H, W = depth.shape
    if min(H, W) <= r:
        raise ValueError(f"bilateral_filter: a {H}×{W} image is too small for a radius-{r} window")
    z = depth.float()
    padded = F.pad(z[None, None], (r, r, r, r), mode="reflect")[0, 0]  # reflect = OpenCV's BORDER_REFLECT_101
    offsets = [(dy, dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1) if dy * dy + dx * dx <= r * r]
    neighbours = torch.stack([padded[r + dy:r + dy + H, r + dx:r + dx + W] for dy, dx in offsets])  # (k, H, W)
    log_space = torch.tensor([-0.5 * (dy * dy + dx * dx) / (sigma_space * sigma_space) for dy, dx in offsets],
                             dtype=z.dtype, device=z.device)[:, None, None]
    exponent = (neighbours - z).square_().mul_(-0.5 / (sigma_depth * sigma_depth)).add_(log_space)
    weights = exponent.clamp_min_(-80.0).exp_()
    return (weights * neighbours).sum(0) / weights.sum(0)  # the centre's weight is 1: never 0 / 0


def _normals(V: Tensor, z: Tensor) -> Tensor:
    """Central-difference normals (H, W, 3); NaN at the border, at holes and across depth steps."""
    n = torch.full_like(V, float("nan"))
    c = z[1:-1, 1:-1]
    left, right, up, down = z[1:-1, :-2], z[1:-1, 2:], z[:-2, 1:-1], z[2:, 1:-1]
    ok = (c > 0) & (left > 0) & (right > 0) & (up > 0) & (down > 0)
    for other in (left, right, up, down):
        ok &= (other - c).abs() <= DEPTH_STEP * c
    dx = V[1:-1, 2:] - V[1:-1, :-2]
    dy = V[2:, 1:-1] - V[:-2, 1:-1]
    cross = torch.linalg.cross(dx, dy, dim=-1)
    cross = cross / torch.linalg.vector_norm(cross, dim=-1, keepdim=True).clamp_min(1e-12)
    facing = torch.where(((cross * V[1:-1, 1:-1]).sum(-1) > 0)[..., None], -cross, cross)  # towards the camera
    n[1:-1, 1:-1] = torch.where(ok[..., None], facing, torch.full_like(facing, float("nan")))
    return n


def _associate(T: Tensor, Vs: Tensor, Ns: Tensor, Vt: Tensor, Nt: Tensor, K: Tensor, gate: float, cos_max: float):
    """Projective association at pose T (4, 4): p = T·v_s, its target pixel's q, n_t and validity."""
    H, W = Vt.shape[:2]
    R, t = T[:3, :3], T[:3, 3]
    p = Vs.reshape(-1, 3) @ R.T + t
    n_s = Ns.reshape(-1, 3) @ R.T
    z = p[:, 2]
    u = torch.round(p[:, 0] / z * K[0, 0] + K[0, 2])
    v = torch.round(p[:, 1] / z * K[1, 1] + K[1, 2])
    inside = (z > 0) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)  # NaN fails
    idx = (torch.where(inside, v, torch.zeros_like(v)) * W + torch.where(inside, u, torch.zeros_like(u))).long()
    q, n_t = Vt.reshape(-1, 3)[idx], Nt.reshape(-1, 3)[idx]
    close = torch.linalg.vector_norm(p - q, dim=-1) < gate
    aligned = (n_s * n_t).sum(-1) > cos_max  # NaN normals (source or target) fail
    valid = inside & close & aligned & (q[:, 2] > 0)
    return p, q, n_t, valid


@torch.no_grad()
def icp_point_to_plane(source: VertexPyramid, target: VertexPyramid, T_init: np.ndarray, iterations: tuple[int, ...],
                       huber: float, gate: float, normal_angle_deg: float, max_cost_rise: float, cost_floor: float,
                       min_inlier_fraction: float) -> IcpResult:
    """T_target_source by coarse-to-fine Gauss-Newton (see the module docstring); failures are statuses."""
    device = source.vertices[0].device
    T = torch.as_tensor(np.asarray(T_init, dtype=np.float64), device=device)
    cos_max = math.cos(math.radians(normal_angle_deg))
    damping = 1e-12 * torch.eye(6, dtype=torch.float64, device=device)
    singular = torch.zeros((), dtype=torch.int64, device=device)  # steps refused, counted without a read
    finest_costs, finest_inliers = [], None
    for level, n_iter in zip(reversed(range(source.levels)), iterations):
        Vs, Ns = source.vertices[level], source.normals[level]
        Vt, Nt, K = target.vertices[level], target.normals[level], target.K[level]
        for _ in range(n_iter):
            p, q, n_t, valid = _associate(T.float(), Vs, Ns, Vt, Nt, K, gate, cos_max)
            w_valid = valid.to(p.dtype)
            n_t = torch.nan_to_num(n_t) * w_valid[:, None]
            r = ((p - torch.nan_to_num(q)) * n_t).sum(-1)
            a = r.abs()
            w = torch.where(a <= huber, torch.ones_like(a), huber / a.clamp_min(1e-12)) * w_valid
            J = torch.cat([n_t, torch.linalg.cross(torch.nan_to_num(p), n_t, dim=-1), r[:, None]], -1)  # [∂r/∂τ, ∂r/∂ω, r]
            G = ((J * w[:, None]).T @ J).double()  # one float32 Gram (BLAS), 7×7: [H, g; gᵀ, Σwr²]
            H, g = G[:6, :6], G[:6, 6]
            step, info = torch.linalg.solve_ex(H + damping, g)  # no check, no sync: info is read at the end
            good = (info == 0) & torch.isfinite(step).all()
            singular += (~good).long()
            delta = torch.where(good, -step, torch.zeros_like(step))  # a refused step leaves T where it was
            T = SE3.exp(delta).matrix() @ T
            if level == 0:
                count = w_valid.sum()
                finest_costs.append(torch.sqrt((r * r * w_valid).sum() / count.clamp_min(1)))
                finest_inliers = count
    n_costs = len(finest_costs)
    inliers = finest_inliers if finest_inliers is not None else torch.zeros((), device=device)
    packed = torch.cat([T.reshape(16), torch.stack(finest_costs).double() if finest_costs else T.new_zeros(0),
                        torch.stack([inliers.double(), source.valid_counts[0].double(), singular.double()])])
    values = packed.tolist()  # the one read of the device
    T_np = np.array(values[:16], dtype=np.float64).reshape(4, 4)
    costs = values[16:16 + n_costs]
    n_inliers, n_valid, n_singular = values[16 + n_costs:]
    inlier_fraction = n_inliers / max(n_valid, 1) if finest_inliers is not None else 0.0
    rmse = costs[-1] if costs else math.nan
    reason = ""
    if n_singular:
        reason = f"singular normal equations in {int(n_singular)} of {sum(iterations[:source.levels])} steps"
    elif not np.all(np.isfinite(T_np)):
        reason = "pose not finite"
    elif len(costs) > 1 and costs[-1] > cost_floor and costs[-1] > costs[0] * (1.0 + max_cost_rise):
        reason = f"finest-level cost rose from {costs[0]:.4g} to {costs[-1]:.4g} m"
    elif inlier_fraction < min_inlier_fraction:
        reason = f"only {inlier_fraction:.0%} of valid pixels are inliers"
    return IcpResult(T_np, inlier_fraction, rmse, ok=not reason, reason=reason)
