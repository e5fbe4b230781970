"""Point-to-plane ICP on projective association, coarse to fine (Open3D tensor odometry kernels).

Used by the sensor front end for every frame, and by the hybrid mode with ``hybrid.kernel: open3d``.
We drive Open3D's single-iteration kernel ``compute_odometry_result_point_to_plane`` ourselves instead
of calling ``rgbd_odometry_multi_scale`` because that lets us (a) build the keyframe's vertex/normal
pyramid once per keyframe instead of once per frame, and (b) see the cost of every iteration, so a
rising cost on the finest level can be reported as a tracking failure.

Association is projective (each source pixel is transformed and projected into the target), with a
Huber loss on the point-to-plane distance and a gate on the depth difference. Open3D's kernel has no
normal-angle gate; the paper's 30° normal test is therefore not applied here (listed in the README).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import IcpConfig


@dataclass(frozen=True)
class IcpResult:
    """Outcome of one frame→keyframe alignment.

    Attributes:
        T_target_source: (4, 4) float64, maps source-camera points into the target camera.
        inlier_fraction: inliers on the finest level / valid source pixels there (0..1).
        rmse: inlier point-to-plane RMSE on the finest level (metres).
        ok: False when the pose is not finite, the finest-level cost rose, or too few inliers.
        reason: why ``ok`` is False ('' when ok).
    """

    T_target_source: np.ndarray
    inlier_fraction: float
    rmse: float
    ok: bool
    reason: str = ""


class DepthPyramid:
    """Vertex and normal maps of one depth image at ``levels`` resolutions (finest first).

    Each coarser level keeps every second pixel of the finer one (no smoothing), so depth is never
    averaged across object boundaries or into holes; with integer pixel centres that subsampling maps
    pixel u' to 2u', hence fx' = fx/2 and cx' = cx/2 exactly.
    """

    def __init__(self, depth: np.ndarray, K: np.ndarray, levels: int, depth_max: float, o3d_device,
                 normal_filter: int = 5, normal_sigma: float = 0.05):
        """Args: depth (H, W) float32 metres (0 invalid); K (3, 3) at (H, W); normal_filter: bilateral
        kernel (pixels, 0 = none) applied to the depth used for normals; normal_sigma: its range sigma (m)."""
        import open3d as o3d

        if depth.ndim != 2 or K.shape != (3, 3):
            raise ValueError(f"expected depth (H, W) and K (3, 3), got {depth.shape} and {K.shape}")
        self.vertices, self.normals, self.intrinsics, self.valid_counts = [], [], [], []
        d, k = depth, K.astype(np.float64).copy()
        for _ in range(levels):
            k_t = o3d.core.Tensor(k, device=o3d_device)
            img = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(d, dtype=np.float32), device=o3d_device))
            # clip_transform marks 0 and > depth_max as NaN, which the kernels skip as invalid.
            img = img.clip_transform(1.0, 0.0, depth_max, math.nan)
            vertex = img.create_vertex_map(k_t, math.nan)
            self.vertices.append(vertex)
            self.normals.append(self._normals(d, k_t, vertex, depth_max, normal_filter, normal_sigma, o3d_device))
            self.intrinsics.append(k_t)
            self.valid_counts.append(int(np.count_nonzero((d > 0) & (d <= depth_max))))
            d = d[::2, ::2]
            k = k.copy()
            k[:2] /= 2.0

    @staticmethod
    def _normals(depth, k_t, vertex, depth_max, normal_filter, normal_sigma, o3d_device):
        """Normal map of one level. Central differences of raw Kinect depth are too noisy to steer
        point-to-plane ICP (measured on TUM fr1/rpy: 26 cm ATE raw vs 1.2 cm smoothed), so the normals
        come from an edge-preserving (bilateral) smoothed copy; the vertices stay raw."""
        import open3d as o3d

        if normal_filter <= 0:
            return vertex.create_normal_map(math.nan)
        img = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(depth, dtype=np.float32), device=o3d_device))
        smooth = img.filter_bilateral(normal_filter, normal_sigma, float(normal_filter) / 2.0 + 0.5)
        smooth = smooth.clip_transform(1.0, 0.0, depth_max, math.nan)
        return smooth.create_vertex_map(k_t, math.nan).create_normal_map(math.nan)

    @property
    def levels(self) -> int:
        return len(self.vertices)


class ProjectiveIcp:
    """Coarse-to-fine point-to-plane ICP with the settings of `IcpConfig`."""

    def __init__(self, cfg: IcpConfig, o3d_device):
        self.cfg = cfg
        self.device = o3d_device

    def pyramid(self, depth: np.ndarray, K: np.ndarray) -> DepthPyramid:
        c = self.cfg
        return DepthPyramid(depth, K, len(c.iterations), c.depth_max, self.device, c.normal_filter, c.normal_sigma)

    def align(self, source: DepthPyramid, target: DepthPyramid, init_T_target_source: np.ndarray,
              coarse_factor: int = 1) -> IcpResult:
        """Estimate T_target_source, starting from ``init_T_target_source`` (4, 4); ``coarse_factor`` multiplies
        the coarsest level's iterations (a start that no motion model predicted is further from the pose)."""
        import open3d as o3d

        T = o3d.core.Tensor(np.asarray(init_T_target_source, dtype=np.float64), device=self.device)
        finest_costs: list[float] = []
        fitness = 0.0
        iterations = (self.cfg.iterations[0] * coarse_factor, *self.cfg.iterations[1:])
        # iterations are configured coarse→fine: level L-1 first.
        for level, n_iter in zip(reversed(range(source.levels)), iterations):
            for _ in range(n_iter):
                r = self._step(source, target, level, T)
                if r is None:
                    return IcpResult(T.cpu().numpy(), 0.0, math.nan, ok=False,
                                     reason=f"singular normal equations at pyramid level {level}")
                T = r.transformation @ T  # the kernel returns the increment of one Gauss-Newton step
                if level == 0:
                    finest_costs.append(float(r.inlier_rmse))
                    fitness = float(r.fitness)
        T_np = T.cpu().numpy()
        inlier_fraction = self._inlier_fraction(source, fitness)
        rmse = finest_costs[-1] if finest_costs else math.nan
        reason = ""
        if not np.all(np.isfinite(T_np)):
            reason = "pose not finite"
        elif (len(finest_costs) > 1 and finest_costs[-1] > self.cfg.cost_floor
              and finest_costs[-1] > finest_costs[0] * (1.0 + self.cfg.max_cost_rise)):
            reason = f"finest-level cost rose from {finest_costs[0]:.4g} to {finest_costs[-1]:.4g} m"
        elif inlier_fraction < self.cfg.min_inlier_fraction:
            reason = f"only {inlier_fraction:.0%} of valid pixels are inliers"
        return IcpResult(T_np, inlier_fraction, rmse, ok=not reason, reason=reason)

    def overlap(self, source: DepthPyramid, target: DepthPyramid, T_target_source: np.ndarray) -> float:
        """The inlier fraction of ``source`` against ``target`` at a given pose (one finest-level association,
        the pose is not moved): the keyframe criterion of a frame aligned with something else."""
        import open3d as o3d

        T = o3d.core.Tensor(np.asarray(T_target_source, dtype=np.float64), device=self.device)
        r = self._step(source, target, 0, T)
        return 0.0 if r is None else self._inlier_fraction(source, float(r.fitness))

    def _step(self, source: DepthPyramid, target: DepthPyramid, level: int, T):
        """One Gauss-Newton step of Open3D's kernel at ``level`` from pose T (an o3d Tensor), or None when its
        normal equations are singular."""
        import open3d as o3d

        try:
            return o3d.t.pipelines.odometry.compute_odometry_result_point_to_plane(
                source.vertices[level].as_tensor(), target.vertices[level].as_tensor(),
                target.normals[level].as_tensor(), source.intrinsics[level], T, self.cfg.gate, self.cfg.huber)
        except RuntimeError as exc:
            # Open3D reports a degenerate system (a single plane, too few associations) only as a
            # RuntimeError whose text says so; that is a tracking failure, anything else a bug.
            if "Singular" not in str(exc):
                raise
            return None

    @staticmethod
    def _inlier_fraction(source: DepthPyramid, fitness: float) -> float:
        """Open3D's fitness (inliers / all finest-level pixels) as a fraction of the valid source pixels."""
        inliers = fitness * source.vertices[0].rows * source.vertices[0].columns
        return inliers / max(source.valid_counts[0], 1)
