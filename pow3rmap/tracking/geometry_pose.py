"""Registration from geometry alone, and how well a frame's geometry constrains point-to-plane ICP.

Where colour has no support (white walls, a plain cabinet, a dark room) the SIFT pose of the feature check,
loop verification and relocalisation finds nothing. The depth still has structure, so:

- `describe_geometry`: the frame's depth back-projected on a pixel grid, voxel down-sampled, with normals
  (towards the camera) and FPFH features (Rusu et al., ICRA 2009; Open3D's ``compute_fpfh_feature``);
- `geometric_pose`: FPFH matches (mutual) → RANSAC on 3-point samples with Open3D's edge-length and distance
  checkers (``registration_ransac_based_on_feature_matching``): a pose independent of any start, a few cm from
  the truth, which the caller refines with the projective ICP it tracks with;
- `conditioning`: the eigenvalues of the point-to-plane normal matrix AᵀA (rows [p × n, n], points centred,
  rotations scaled by the points' spread so radians and metres compare). One plane leaves three directions
  unconstrained (two translations in the plane, the rotation about its normal), two planes one (the
  translation along their intersection). A frame whose geometry is degenerate is not trusted to ICP alone.

RANSAC draws from Open3D's global generator, seeded before every call, and runs on one Open3D thread
(threads draw in a varying order), so the same frames always give the same pose. The tracker and the deferred
backend's worker both call it, so the seed, the draws and the thread count are held under one lock.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from ..config import GeometryPoseConfig
from ..device import open3d_threads
from ..frames import Frame

# Pixel grid the depth is back-projected on before voxel down-sampling: every 4th pixel still puts several
# samples in each 5 cm voxel at 1-3 m (a pixel spans ~1 cm at 4 px there), for a sixteenth of the points.
GRID_STRIDE = 4
# FPFH neighbours: 50 within 5 voxels. FPFH is most of the registration's cost (docs/performance.md).
FPFH_NEIGHBOURS = 50
RANSAC_SEED = 0
# Open3D's random generator and its thread count are the process's: the tracker (feature check) and the deferred
# backend's worker (loop verification) both register geometrically, and a seed set by one thread must not be drawn
# from by the other. Whoever seeds, draws and restores holds this lock for the whole of it.
_OPEN3D_PROCESS_STATE = threading.Lock()


@dataclass(frozen=True)
class Conditioning:
    """How well a set of points with normals constrains a point-to-plane alignment.

    Attributes:
        eigenvalues: (6,) ascending eigenvalues of AᵀA / N divided by the largest (1.0 last).
        weak: how many are below ``weak_ratio``: unconstrained directions of the pose.
        points: the number of points they come from.
    """

    eigenvalues: np.ndarray
    weak: int
    points: int

    @property
    def degenerate(self) -> bool:
        return self.weak > 0

    def describe(self) -> str:
        """A word a user understands for what the geometry is ('one plane', 'two planes', ...)."""
        if self.weak == 0:
            return "well conditioned"
        if self.weak >= 3:
            return f"one plane ({self.weak} unconstrained directions)"
        return f"two planes or a cylinder ({self.weak} unconstrained direction{'s' * (self.weak > 1)})"


def conditioning(points: np.ndarray, normals: np.ndarray, weak_ratio: float) -> Conditioning:
    """The conditioning of point-to-plane ICP on ``points`` (N, 3) with unit ``normals`` (N, 3) (metres).

    Points are centred on their centroid and the rotation block scaled by their RMS distance from it, so the
    eigenvalues of the 6 × 6 normal matrix do not depend on where the camera is or on the units of the scene.
    """
    ok = np.isfinite(points).all(1) & np.isfinite(normals).all(1)
    p, n = points[ok].astype(np.float64), normals[ok].astype(np.float64)
    if len(p) < 6:
        return Conditioning(np.zeros(6), 6, len(p))
    p = p - p.mean(0)
    spread = max(float(np.sqrt((p * p).sum(1).mean())), 1e-9)
    A = np.concatenate([np.cross(p / spread, n), n], axis=1)  # (N, 6): d(residual)/d(rotation, translation)
    w = np.linalg.eigvalsh(A.T @ A / len(p))
    w = np.clip(w / max(w[-1], 1e-30), 0.0, 1.0)
    return Conditioning(w, int((w < weak_ratio).sum()), len(p))


@dataclass(frozen=True, eq=False)
class GeometryFeatures:
    """A frame's down-sampled cloud (camera frame) with normals and FPFH, and its conditioning.

    Attributes:
        cloud: open3d.geometry.PointCloud with normals (N points).
        fpfh: open3d.pipelines.registration.Feature, (33, N).
        conditioning: `Conditioning` of the cloud.
    """

    cloud: object
    fpfh: object
    conditioning: Conditioning

    def __len__(self) -> int:
        return len(self.cloud.points)

    @property
    def nbytes(self) -> int:
        """What it holds: FPFH (33, N) and the cloud's points and normals, float64 in Open3D's own buffers."""
        return self.fpfh.data.nbytes + 2 * 3 * 8 * len(self.cloud.points)


def describe_geometry(frame: Frame, cfg: GeometryPoseConfig) -> GeometryFeatures:
    """FPFH features of the frame's depth (``cfg.voxel`` down-sampling, up to ``cfg.depth_max``)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(_grid_points(frame, cfg.depth_max)))
    cloud = cloud.voxel_down_sample(cfg.voxel)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * cfg.voxel, max_nn=30))
    cloud.orient_normals_towards_camera_location(np.zeros(3))
    fpfh = reg.compute_fpfh_feature(cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * cfg.voxel, max_nn=FPFH_NEIGHBOURS))
    cond = conditioning(np.asarray(cloud.points), np.asarray(cloud.normals), cfg.weak_ratio)
    return GeometryFeatures(cloud, fpfh, cond)


@dataclass(frozen=True, eq=False)
class GeometricPose:
    """``T_ab`` (4, 4) float64 camera b → camera a; ``inliers``: RANSAC correspondences within the distance;
    ``fitness``: their fraction of b's points; ``conditioned``: neither cloud is degenerate."""

    T_ab: np.ndarray
    inliers: int
    fitness: float
    conditioned: bool = True


def geometric_pose(a: GeometryFeatures, b: GeometryFeatures, cfg: GeometryPoseConfig,
                   conditioned: bool = True) -> GeometricPose | None:
    """Pose of camera b in camera a from FPFH matches (RANSAC), or None when there is too little support:
    either cloud degenerate (with ``conditioned``), fewer than ``cfg.min_inliers`` inliers or a fitness below
    ``cfg.min_fitness``.

    ``conditioned`` False leaves the conditioning to the caller (the pose's ``conditioned`` says what this test
    found): the feature check, whose pose is only a hypothesis to weigh against ICP's by the colour, asks its
    own test (the ICP pyramid's); a near-degenerate view (two planes and a bit) still pins five directions down.
    An edge of the pose graph moves whole maps, and keeps the strict test."""
    import open3d as o3d

    degenerate = a.conditioning.degenerate or b.conditioning.degenerate
    if (conditioned and degenerate) or min(len(a), len(b)) < cfg.min_inliers:
        return None
    reg = o3d.pipelines.registration
    distance = cfg.inlier_voxels * cfg.voxel
    with _OPEN3D_PROCESS_STATE, open3d_threads(1):
        o3d.utility.random.seed(RANSAC_SEED)
        result = reg.registration_ransac_based_on_feature_matching(
            b.cloud, a.cloud, b.fpfh, a.fpfh, True, distance, reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(distance)],
            reg.RANSACConvergenceCriteria(cfg.ransac_iterations, 0.999))
    T = np.asarray(result.transformation, dtype=np.float64)
    inliers = len(result.correspondence_set)
    if not np.isfinite(T).all() or inliers < cfg.min_inliers or result.fitness < cfg.min_fitness:
        return None
    return GeometricPose(T.copy(), inliers, float(result.fitness), not degenerate)


def pyramid_conditioning(vertices, normals, weak_ratio: float) -> Conditioning:
    """`conditioning` of one level of an ICP depth pyramid: ``vertices`` and ``normals`` are Open3D
    (H, W, 3) images (NaN where invalid), e.g. the coarsest level; every 2nd pixel of it (~2500 points at
    512×384) costs a fraction of all of them, and sees the same planes."""
    p = vertices.as_tensor().cpu().numpy()[::2, ::2].reshape(-1, 3)
    n = normals.as_tensor().cpu().numpy()[::2, ::2].reshape(-1, 3)
    return conditioning(p, n, weak_ratio)


def _grid_points(frame: Frame, depth_max: float) -> np.ndarray:
    """(N, 3) float64 camera-frame points of every `GRID_STRIDE`-th pixel with depth in (0, depth_max]."""
    d = np.asarray(frame.depth)[::GRID_STRIDE, ::GRID_STRIDE].astype(np.float64)
    v, u = np.mgrid[0:frame.depth.shape[0]:GRID_STRIDE, 0:frame.depth.shape[1]:GRID_STRIDE]
    keep = (d > 0) & (d <= depth_max) & np.isfinite(d)
    K = np.asarray(frame.K, dtype=np.float64)
    z = d[keep]
    return np.stack([(u[keep] - K[0, 2]) * z / K[0, 0], (v[keep] - K[1, 2]) * z / K[1, 1], z], axis=1)
