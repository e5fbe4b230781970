"""Point-to-plane ICP on projective association, coarse to fine (Open3D tensor odometry kernels).

Used by the sensor front end for every frame, and by the hybrid mode with ``hybrid.kernel: open3d``.
We drive Open3D's single-iteration kernel ``compute_odometry_result_point_to_plane`` ourselves instead
of calling ``rgbd_odometry_multi_scale`` because that lets us (a) build the keyframe's vertex/normal
pyramid once per keyframe instead of once per frame, and (b) see the cost of every iteration, so a
rising cost on the finest level can be reported as a tracking failure.

Association is projective (each source pixel is transformed and projected into the target), with a
Huber loss on the point-to-plane distance and a gate on it. Each residual is weighed by the
target reading's information (`pow3rmap.geometry.depth_noise`): the kernel reads the target's normals only in
the residual (p − q)·n and its Jacobian [p × n, n], so normals scaled by w = σ(z_ref)/σ(z) make every
Gauss-Newton step the 1/σ²-weighted one, for no extra work per iteration. The kernel's Huber threshold and its
association gate act on the scaled residual too, so both are in units of σ: a far reading is not refused for
being as noisy as the sensor makes it. Open3D's kernel has no
normal-angle gate; the paper's 30° normal test is therefore not applied here (listed in the README).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import IcpConfig
from ..geometry.depth_noise import DepthNoise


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
    """Vertex and normal maps of one depth image at ``levels`` resolutions (finest first), built on first use.

    Each coarser level keeps every second pixel of the finer one (no smoothing), so depth is never
    averaged across object boundaries or into holes; with integer pixel centres that subsampling maps
    pixel u' to 2u', hence fx' = fx/2 and cx' = cx/2 exactly.

    A frame that is only tracked needs neither its normals (point-to-plane ICP reads the target's) nor, with
    ``icp.source_stride`` 2, its finest vertex map; a keyframe needs both. Building each map when it is first
    read is what a tracked frame then pays for (building the whole pyramid was most of the predict stage:
    docs/performance.md §Real time on two cores), and the maps are the same ones.
    """

    def __init__(self, depth: np.ndarray, K: np.ndarray, levels: int, depth_max: float, o3d_device,
                 normal_filter: int = 5, normal_sigma: float = 0.05, noise: DepthNoise | None = None):
        """Args: depth (H, W) float32 metres (0 invalid); K (3, 3) at (H, W); normal_filter: bilateral
        kernel (pixels, 0 = none) applied to the depth used for normals; normal_sigma: its range sigma (m);
        noise: the sensor's depth noise, which weighs this pyramid's readings as an ICP target (None: alike)."""
        import open3d as o3d

        if depth.ndim != 2 or K.shape != (3, 3):
            raise ValueError(f"expected depth (H, W) and K (3, 3), got {depth.shape} and {K.shape}")
        self._depth_max, self._normal_filter, self._normal_sigma = depth_max, normal_filter, normal_sigma
        self._device = o3d_device
        self._noise = None if noise is None or noise.uniform else noise
        self._depths: list[np.ndarray] = []
        self.intrinsics, self.valid_counts = [], []
        d, k = depth, K.astype(np.float64).copy()
        for _ in range(levels):
            self._depths.append(np.ascontiguousarray(d, dtype=np.float32))
            self.intrinsics.append(o3d.core.Tensor(k, device=o3d_device))
            self.valid_counts.append(int(np.count_nonzero((d > 0) & (d <= depth_max))))
            d = d[::2, ::2]
            k = k.copy()
            k[:2] /= 2.0
        self._vertices: list = [None] * levels
        self._normals: list = [None] * levels
        self._weighted: list = [None] * levels

    @property
    def levels(self) -> int:
        return len(self._depths)

    def shape(self, level: int) -> tuple[int, int]:
        """(rows, columns) of ``level``."""
        return self._depths[level].shape

    @property
    def nbytes(self) -> int:
        """Bytes held now: every level's depth, and the vertex and normal images built so far."""
        built = [img.as_tensor() for img in self._vertices + self._normals if img is not None]
        built += [t for t in self._weighted if t is not None and self._noise is not None]
        return sum(d.nbytes for d in self._depths) + sum(t.num_elements() * t.dtype.byte_size() for t in built)

    def vertex(self, level: int):
        """The Open3D (H_l, W_l, 3) vertex image of ``level`` (NaN where the depth is 0 or beyond depth_max)."""
        if self._vertices[level] is None:
            img = self._image(self._depths[level])
            # clip_transform marks 0 and > depth_max as NaN, which the kernels skip as invalid.
            img = img.clip_transform(1.0, 0.0, self._depth_max, math.nan)
            self._vertices[level] = img.create_vertex_map(self.intrinsics[level], math.nan)
        return self._vertices[level]

    def normal(self, level: int):
        """The Open3D (H_l, W_l, 3) normal image of ``level``. Central differences of raw Kinect depth are too
        noisy to steer point-to-plane ICP (on TUM fr1/rpy raw normals lose the track: docs/performance.md), so the
        normals come from an edge-preserving (bilateral) smoothed copy; the vertices stay raw."""
        if self._normals[level] is None:
            if self._normal_filter <= 0:
                self._normals[level] = self.vertex(level).create_normal_map(math.nan)
            else:
                f = self._normal_filter
                smooth = self._image(self._depths[level]).filter_bilateral(f, self._normal_sigma, float(f) / 2.0 + 0.5)
                smooth = smooth.clip_transform(1.0, 0.0, self._depth_max, math.nan)
                self._normals[level] = smooth.create_vertex_map(self.intrinsics[level], math.nan).create_normal_map(
                    math.nan)
        return self._normals[level]

    @property
    def weighted(self) -> bool:
        """Are this pyramid's readings weighed by a noise model (`weighted_normal` differs from `normal`)?"""
        return self._noise is not None

    def weighted_normal(self, level: int):
        """The (H_l, W_l, 3) Open3D tensor of `normal` × σ(z_ref)/σ(z) at each pixel's depth: the target normals
        that make the point-to-plane kernel weigh residuals by their information (the normals themselves when the
        noise model is uniform)."""
        if self._noise is None:
            return self.normal(level).as_tensor()
        if self._weighted[level] is None:
            import open3d as o3d

            z = o3d.core.Tensor(self._depths[level], device=self._device)
            w = self._noise.weight(z)  # σ(z) > 0 everywhere (DepthNoiseConfig), 0-depth pixels have NaN normals
            rows, columns = self.shape(level)
            self._weighted[level] = self.normal(level).as_tensor() * w.reshape((rows, columns, 1))
        return self._weighted[level]

    def _image(self, depth: np.ndarray):
        import open3d as o3d

        return o3d.t.geometry.Image(o3d.core.Tensor(depth, device=self._device))


class ProjectiveIcp:
    """Coarse-to-fine point-to-plane ICP with the settings of `IcpConfig`."""

    def __init__(self, cfg: IcpConfig, o3d_device, noise: DepthNoise | None = None):
        """``noise``: the depth sensor's noise model, which weighs the residuals (None: every reading alike)."""
        self.cfg = cfg
        self.device = o3d_device
        self.noise = noise

    def pyramid(self, depth: np.ndarray, K: np.ndarray) -> DepthPyramid:
        c = self.cfg
        return DepthPyramid(depth, K, len(c.iterations), c.depth_max, self.device, c.normal_filter, c.normal_sigma,
                            self.noise)

    def align(self, source: DepthPyramid, target: DepthPyramid, init_T_target_source: np.ndarray,
              coarse_factor: int = 1, stride: int | None = None) -> IcpResult:
        """Estimate T_target_source, starting from ``init_T_target_source`` (4, 4); ``coarse_factor`` multiplies
        the coarsest level's iterations (a start that no motion model predicted is further from the pose);
        ``stride``: the source pixel stride (`_source_level`; None = ``icp.source_stride``, 1 = every pixel)."""
        import open3d as o3d

        T = o3d.core.Tensor(np.asarray(init_T_target_source, dtype=np.float64), device=self.device)
        finest_costs: list[float] = []
        fitness = 0.0
        iterations = (self.cfg.iterations[0] * coarse_factor, *self.cfg.iterations[1:])
        stride = self.cfg.source_stride if stride is None else stride
        # iterations are configured coarse→fine: level L-1 first.
        for level, n_iter in zip(reversed(range(source.levels)), iterations):
            for _ in range(n_iter):
                r = self._step(source, target, level, T, stride)
                if r is None:
                    return IcpResult(T.cpu().numpy(), 0.0, math.nan, ok=False,
                                     reason=f"singular normal equations at pyramid level {level}")
                T = r.transformation @ T  # the kernel returns the increment of one Gauss-Newton step
                if level == 0:
                    finest_costs.append(float(r.inlier_rmse))
                    fitness = float(r.fitness)
                # Converged: the level's remaining steps would not move the pose (the finest level takes two at
                # least, so that its cost-rise test has two costs).
                if (level > 0 or len(finest_costs) > 1) and self._converged(r.transformation):
                    break
        if target.weighted:
            # Inliers are counted in metres, as without the weighting: the scaled residual's gate grows with the
            # noise (52 cm at 3 m), and counting through it let wrong poses against far walls look overlapped
            # (the cabinet's loops to the wrong face of the box). One more finest-level association.
            metric = self._step(source, target, 0, T, stride, weighted=False)
            fitness = 0.0 if metric is None else float(metric.fitness)
        T_np = T.cpu().numpy()
        inlier_fraction = self._inlier_fraction(source, self._source_level(source, 0, stride), fitness)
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
        """The inlier fraction of ``source`` against ``target`` at a given pose (one finest-level association at
        ``icp.source_stride``, the pose is not moved): the keyframe criterion of a frame aligned with something
        else."""
        import open3d as o3d

        T = o3d.core.Tensor(np.asarray(T_target_source, dtype=np.float64), device=self.device)
        stride = self.cfg.source_stride
        r = self._step(source, target, 0, T, stride, weighted=False)
        return 0.0 if r is None else self._inlier_fraction(source, self._source_level(source, 0, stride),
                                                           float(r.fitness))

    def _converged(self, increment) -> bool:
        """Does one step's increment (an Open3D (4, 4) tensor; the kernel returns it on the host) move the pose by
        less than ``icp.converged`` (metres of translation, radians of rotation)?"""
        if self.cfg.converged <= 0:
            return False
        D = increment.cpu().numpy()
        rotation = np.linalg.norm(D[:3, :3] - np.eye(3)) / math.sqrt(2.0)  # the angle, for small angles
        return max(rotation, float(np.linalg.norm(D[:3, 3]))) < self.cfg.converged

    @staticmethod
    def _source_level(source: DepthPyramid, level: int, stride: int) -> int:
        """The source level associated with the target's ``level``: one coarser (every 2nd source pixel, projected
        into the full-resolution target) on every level but the coarsest when ``stride`` is 2."""
        return min(level + stride.bit_length() - 1, source.levels - 1)

    def _step(self, source: DepthPyramid, target: DepthPyramid, level: int, T, stride: int, weighted: bool = True):
        """One Gauss-Newton step of Open3D's kernel at the target's ``level`` from pose T (an o3d Tensor), or None
        when its normal equations are singular. The source points are projected with the target level's
        intrinsics, so a source sampled more sparsely (`_source_level`) still lands on the target's pixels.
        ``weighted``: the target's noise-scaled normals (the steps), else its unit normals (counting inliers)."""
        import open3d as o3d

        try:
            return o3d.t.pipelines.odometry.compute_odometry_result_point_to_plane(
                source.vertex(self._source_level(source, level, stride)).as_tensor(), target.vertex(level).as_tensor(),
                target.weighted_normal(level) if weighted else target.normal(level).as_tensor(), target.intrinsics[level],
                T, self.cfg.gate, self.cfg.huber)
        except RuntimeError as exc:
            # Open3D reports a degenerate system (a single plane, too few associations) only as a
            # RuntimeError whose text says so; that is a tracking failure, anything else a bug.
            if "Singular" not in str(exc):
                raise
            return None

    @staticmethod
    def _inlier_fraction(source: DepthPyramid, level: int, fitness: float) -> float:
        """Open3D's fitness (inliers / all pixels of the source level it read) as a fraction of that level's
        valid pixels."""
        rows, columns = source.shape(level)
        return fitness * rows * columns / max(source.valid_counts[level], 1)
