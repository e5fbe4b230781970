"""Geometry (reconstruction) evaluation: accuracy, completion, Chamfer distance and F-score.

Point clouds are (N, 3) arrays in metres. `evaluate_geometry` compares an estimated cloud with a
reference cloud by nearest-neighbour distances in both directions (Open3D's
`o3d.core.nns.NearestNeighborSearch`, exact knn with k = 1):

- ``d_est[i]`` = distance from estimated point i to its nearest reference point (est → ref),
- ``d_ref[j]`` = distance from reference point j to its nearest estimated point (ref → est).

Metrics (all over the subsampled clouds):

- accuracy = mean(d_est), completion = mean(d_ref), chamfer = (accuracy + completion) / 2,
- chamfer_rmse = sqrt((mean(d_est²) + mean(d_ref²)) / 2): the RMS of both directions, each
  direction weighted equally regardless of point counts,
- precision = fraction of d_est < threshold, recall = fraction of d_ref < threshold,
  fscore = 2·P·R / (P + R) (0 when P + R = 0).

As in the paper, the estimated map is first put into the GT frame with the Sim(3) that aligns the
keyframe trajectory to GT (`align_points` with the `ApeResult` of `pow3rmap.eval.trajectory.ape`).
The reference is GT depth back-projected at GT poses (`build_reference`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pow3rmap.errors import Pow3rmapError

if TYPE_CHECKING:  # pragma: no cover
    from pow3rmap.eval.trajectory import ApeResult
    from pow3rmap.io.datasets import Sequence
    from pow3rmap.io.trajectory import Trajectory


class GeometryError(Pow3rmapError):
    """A point cloud that cannot be evaluated: unreadable, empty, or with NaN/inf coordinates."""


@dataclass(frozen=True)
class GeometryResult:
    """Geometry metrics of an estimated cloud against a reference cloud (metres; see module doc).

    Attributes:
        accuracy: mean est → ref nearest-neighbour distance.
        completion: mean ref → est nearest-neighbour distance.
        chamfer: (accuracy + completion) / 2.
        chamfer_rmse: sqrt((mean(d_est²) + mean(d_ref²)) / 2), with d_est the est → ref and d_ref
            the ref → est distances; each direction counts half whatever its number of points.
        precision: fraction of estimated points with d_est < threshold.
        recall: fraction of reference points with d_ref < threshold.
        fscore: harmonic mean of precision and recall (0 when both are 0).
        threshold: the distance threshold of precision/recall, metres.
        samples_est, samples_ref: number of points used after subsampling.
    """

    accuracy: float
    completion: float
    chamfer: float
    chamfer_rmse: float
    precision: float
    recall: float
    fscore: float
    threshold: float
    samples_est: int
    samples_ref: int

    def to_dict(self) -> dict[str, float | int]:
        """JSON-serialisable plain Python scalars."""
        return {k: (int(v) if k.startswith("samples") else float(v)) for k, v in asdict(self).items()}


def as_points(points: np.ndarray, what: str, path: str | Path | None = None) -> np.ndarray:
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise GeometryError(f"{what} cloud must have shape (N, 3), got {arr.shape}", path)
    if arr.shape[0] == 0:
        raise GeometryError(f"{what} cloud is empty", path)
    arr = arr.astype(np.float64, copy=False)
    if not np.isfinite(arr).all():
        bad = int((~np.isfinite(arr)).any(axis=1).sum())
        raise GeometryError(f"{what} cloud has {bad} points with NaN/inf coordinates", path)
    return arr


def subsample(points: np.ndarray, samples: int, rng: np.random.Generator) -> np.ndarray:
    """At most `samples` points drawn without replacement (all of them, in order, if fewer)."""
    if points.shape[0] <= samples:
        return points
    idx = rng.choice(points.shape[0], size=samples, replace=False)
    return points[np.sort(idx)]


def nn_distances(queries: np.ndarray, dataset: np.ndarray) -> np.ndarray:
    """Euclidean distance from each query (Q, 3) to its nearest dataset point (D, 3) -> (Q,) float64."""
    import open3d as o3d

    data = o3d.core.Tensor(np.ascontiguousarray(dataset, dtype=np.float64))
    query = o3d.core.Tensor(np.ascontiguousarray(queries, dtype=np.float64))
    nns = o3d.core.nns.NearestNeighborSearch(data)
    if not nns.knn_index():
        raise RuntimeError("Open3D knn index could not be built")
    _, dist2 = nns.knn_search(query, 1)
    return np.sqrt(np.maximum(dist2.numpy().reshape(-1), 0.0))


def evaluate_geometry(
    est: np.ndarray,
    ref: np.ndarray,
    *,
    samples: int = 200_000,
    threshold: float = 0.05,
    seed: int = 0,
    est_path: str | Path | None = None,
    ref_path: str | Path | None = None,
) -> GeometryResult:
    """Accuracy, completion, Chamfer and F-score of `est` (N, 3) against `ref` (M, 3), metres.

    Both clouds are subsampled to at most `samples` points, without replacement, with
    ``np.random.default_rng(seed)`` (estimate first, then reference), so results are deterministic.
    `est_path`/`ref_path` only name the files in error messages.

    Raises:
        GeometryError: a cloud is empty, has the wrong shape, or contains NaN/inf.
        ValueError: samples < 1 or threshold not a finite number > 0.
    """
    if isinstance(samples, bool) or int(samples) != samples or samples < 1:
        raise ValueError(f"samples must be an integer >= 1, got {samples!r}")
    if not (np.isfinite(threshold) and threshold > 0):
        raise ValueError(f"threshold must be a finite number > 0, got {threshold!r}")
    est_pts = as_points(est, "estimated", est_path)
    ref_pts = as_points(ref, "reference", ref_path)
    rng = np.random.default_rng(seed)
    est_pts = subsample(est_pts, int(samples), rng)
    ref_pts = subsample(ref_pts, int(samples), rng)
    d_est = nn_distances(est_pts, ref_pts)
    d_ref = nn_distances(ref_pts, est_pts)
    accuracy = float(d_est.mean())
    completion = float(d_ref.mean())
    precision = float(np.mean(d_est < threshold))
    recall = float(np.mean(d_ref < threshold))
    fscore = 2.0 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return GeometryResult(
        accuracy=accuracy,
        completion=completion,
        chamfer=(accuracy + completion) / 2.0,
        chamfer_rmse=float(np.sqrt((np.mean(d_est**2) + np.mean(d_ref**2)) / 2.0)),
        precision=precision,
        recall=recall,
        fscore=float(fscore),
        threshold=float(threshold),
        samples_est=int(est_pts.shape[0]),
        samples_ref=int(ref_pts.shape[0]),
    )


# The trajectory alignment fits camera positions only: when they barely leave a line (a short or
# rotation-only run) the rotation about that line is undetermined and the map lands tilted: on a spread
# below the ATE a map close to the reference at the GT pose scores a Chamfer many times its true error
# (docs/performance.md §Figures behind the code). The spread must exceed the ATE (the positions' own noise)
# several times for the rotation to mean something.
MIN_SPREAD_OVER_ATE = 3.0


def _matched_gt_positions(gt: Trajectory, est: Trajectory, max_diff: float) -> np.ndarray:
    """(M, 3) the GT positions matched to ``est`` (as `ape` associates them), centred on their mean."""
    from .trajectory import associate

    i, _ = associate(gt, est, max_diff=max_diff)
    return gt.positions[i] - gt.positions[i].mean(axis=0)


def alignment_problem(gt: Trajectory, est: Trajectory, ape_result: ApeResult, max_diff: float = 0.01) -> str:
    """'' when the Sim(3) of ``ape(gt, est)`` can place a map, else why not (one line).

    The test: the RMS spread of the matched GT positions along their second principal direction must be
    at least `MIN_SPREAD_OVER_ATE` × the alignment's RMSE. `max_diff` as for the ape call.
    """
    P = _matched_gt_positions(gt, est, max_diff)
    sv = np.linalg.svd(P, compute_uv=False) / np.sqrt(max(len(P), 1))
    spread = float(sv[1]) if len(sv) > 1 else 0.0
    if spread >= MIN_SPREAD_OVER_ATE * ape_result.rmse:
        return ""
    return (f"the trajectory cannot align the map: positions spread {spread * 1000:.2f} mm across their main "
            f"direction, under {MIN_SPREAD_OVER_ATE:g}x the ATE ({ape_result.rmse * 1000:.2f} mm)")


# A Sim(3) alignment fixes scale from the trajectory's extent; its relative error is about ATE / extent. Above this
# the scale is called uncertain (e.g. 4 keyframes 1 cm off over 40 cm: 2.5 %, and a 1 cm map reads 2-3 cm).
MAX_SCALE_UNCERTAINTY = 0.005


def scale_uncertainty(gt: Trajectory, est: Trajectory, ape_result: ApeResult, max_diff: float = 0.01) -> str:
    """'' when the Sim(3) of ``ape(gt, est)`` fixes the map's scale well, else why not (one line): the ATE over
    the RMS extent of the matched GT positions is above `MAX_SCALE_UNCERTAINTY`."""
    P = _matched_gt_positions(gt, est, max_diff)
    extent = float(np.sqrt((P ** 2).sum(axis=1).mean())) if len(P) else 0.0
    uncertainty = ape_result.rmse / extent if extent > 0 else float("inf")
    if uncertainty <= MAX_SCALE_UNCERTAINTY:
        return ""
    return (f"the trajectory fixes the map's scale only to about {uncertainty:.1%} (ATE {ape_result.rmse * 100:.2f} cm "
            f"over an extent of {extent * 100:.1f} cm; scale found {ape_result.scale:.4f}); a metric map is better "
            "scored with --align se3")


def align_points(points: np.ndarray, ape_result: ApeResult) -> np.ndarray:
    """Apply the trajectory alignment Sim(3): ``scale · R · p + t`` for each row of (N, 3) `points`.

    `ape_result` is the `ApeResult` of ``ape(gt, est, align='sim3')`` (anything with `rotation`,
    `translation` and `scale`), which maps the estimate's frame onto the GT frame. Returns (N, 3)
    in the input's floating dtype (float64 for non-float input).
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    R = np.asarray(ape_result.rotation, dtype=np.float64).reshape(3, 3)
    t = np.asarray(ape_result.translation, dtype=np.float64).reshape(3)
    s = float(ape_result.scale)
    out = s * (pts.astype(np.float64) @ R.T) + t
    dtype = pts.dtype if np.issubdtype(pts.dtype, np.floating) else np.float64
    return out.astype(dtype, copy=False)


# The paper's cull of the reference depth (metres): 8 m for Replica, 4 m for the real sensors.
REFERENCE_DEPTH_MAX = {"replica": 8.0}
REFERENCE_DEPTH_MAX_DEFAULT = 4.0


def build_reference(
    sequence: Sequence, every: int = 20, depth_max: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Reference cloud: GT depth of every `every`-th frame back-projected at its GT pose.

    Frames 0, every, 2·every, ... of `sequence` are used; those without ``pose_gt`` are skipped.
    Pixels with depth 0 (invalid) or depth > `depth_max` metres are dropped; None = the paper's cull for
    the sequence's format (`REFERENCE_DEPTH_MAX`, else 4 m).

    Returns:
        points (M, 3) float32 world coordinates, colours (M, 3) uint8 RGB.

    Raises:
        GeometryError: no selected frame has a GT pose, or no valid depth remains.
        ValueError: every < 1 or depth_max <= 0.
    """
    import torch

    from pow3rmap.geometry.camera import backproject_depth

    if isinstance(every, bool) or int(every) != every or every < 1:
        raise ValueError(f"every must be an integer >= 1, got {every!r}")
    if depth_max is None:
        depth_max = REFERENCE_DEPTH_MAX.get(getattr(sequence, "format", None), REFERENCE_DEPTH_MAX_DEFAULT)
    if not (np.isfinite(depth_max) and depth_max > 0):
        raise ValueError(f"depth_max must be a finite number > 0, got {depth_max!r}")
    path = getattr(sequence, "path", None)
    all_points: list[np.ndarray] = []
    all_colours: list[np.ndarray] = []
    posed = 0
    for position in range(0, len(sequence), int(every)):
        frame = sequence[position]
        if frame.pose_gt is None:
            continue
        posed += 1
        depth = np.asarray(frame.depth, dtype=np.float32)
        valid = (depth > 0) & (depth <= depth_max)
        if not valid.any():
            continue
        X_c = backproject_depth(torch.from_numpy(depth), torch.from_numpy(np.asarray(frame.K))).numpy()
        X_c = X_c[valid].astype(np.float64)
        T = np.asarray(frame.pose_gt, dtype=np.float64)
        all_points.append((X_c @ T[:3, :3].T + T[:3, 3]).astype(np.float32))
        all_colours.append(np.asarray(frame.rgb, dtype=np.uint8)[valid])
    if posed == 0:
        raise GeometryError(f"no GT pose among the frames used for the reference (every {every})", path)
    if not all_points:
        raise GeometryError(f"no valid depth within {depth_max} m in the frames used for the reference", path)
    return np.concatenate(all_points), np.concatenate(all_colours)


def refine_alignment(est: np.ndarray, ref: np.ndarray, voxel: float = 0.02,
                     distances: tuple[float, ...] = (0.10, 0.03)) -> tuple[np.ndarray, np.ndarray]:
    """Rigid point-to-point ICP of ``est`` onto ``ref`` after the trajectory alignment (Tanks and Temples'
    protocol: trajectory registration, then ICP refinement), so that the score measures the map rather than
    how well its trajectory fixes the alignment.

    Both clouds are voxel down-sampled (``voxel`` metres) for the ICP, which runs with Open3D's tensor
    registration at each correspondence distance of ``distances`` in turn (coarse to fine).

    Args:
        est: (N, 3), ref: (M, 3) metres, already roughly aligned.

    Returns:
        ``est`` moved by the refinement (N, 3) float64 and the (4, 4) rigid transform applied.
    """
    import open3d as o3d

    reg = o3d.t.pipelines.registration
    cloud = lambda P: o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(P, np.float32))).voxel_down_sample(voxel)  # noqa: E731
    src, dst = cloud(est), cloud(ref)
    T = np.eye(4)
    for d in distances:
        T = reg.icp(src, dst, d, T, reg.TransformationEstimationPointToPoint()).transformation.numpy()
    moved = np.asarray(est, np.float64) @ T[:3, :3].T + T[:3, 3]
    return moved, T


def read_cloud(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a point cloud file (PLY, PCD, ...) with ``o3d.t.io.read_point_cloud``.

    Returns:
        points (N, 3) float64 and colours (N, 3) uint8 (None when the file has none).

    Raises:
        GeometryError naming the file: missing, unreadable, empty, or NaN/inf coordinates.
    """
    import open3d as o3d

    p = Path(path)
    if not p.exists():
        raise GeometryError("point cloud file does not exist", p)
    if not p.is_file():
        raise GeometryError("point cloud path is not a file", p)
    try:
        pcd = o3d.t.io.read_point_cloud(str(p))
    except Exception as exc:  # Open3D raises RuntimeError on some malformed files
        raise GeometryError(f"cannot read point cloud: {exc}", p) from exc
    if "positions" not in pcd.point or pcd.point.positions.shape[0] == 0:
        raise GeometryError("point cloud is empty or unreadable", p)
    points = pcd.point.positions.numpy().astype(np.float64)
    points = as_points(points, "point", p)
    colours = None
    if "colors" in pcd.point:
        c = pcd.point.colors.numpy()
        if np.issubdtype(c.dtype, np.floating):
            c = np.clip(np.rint(c * 255.0), 0, 255)
        colours = c.astype(np.uint8)
    return points, colours


def write_cloud(path: str | Path, points: np.ndarray, colours: np.ndarray | None = None) -> None:
    """Write (N, 3) points (and optional (N, 3) uint8 colours) as a binary PLY, atomically.

    Raises:
        OutputError: the file could not be written (its folder cannot be made, no room), naming it and the space
            left; nothing is left of it.
    """
    from ..io.ply import write_point_cloud
    from ..outputs import disk_errors

    p = Path(path)
    with disk_errors(p):  # a folder that cannot be made, a full disk: one line naming the file and the space left
        p.parent.mkdir(parents=True, exist_ok=True)
        write_point_cloud(p, np.asarray(points), None if colours is None else np.asarray(colours))