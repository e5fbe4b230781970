"""``pow3rmap eval geometry``'s protocol as a library function: a map cloud scored against a reference, after
the alignment its trajectory gives (and optionally an ICP refinement), with the optional by-products (an
error-coloured cloud, a top view of the aligned trajectory)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def score_map(est_path: str, ref_path: str, est_traj_path: str | None = None, gt_traj_path: str | None = None,
              align: str = "sim3", refine: bool = False, samples: int = 200_000, threshold: float = 0.05,
              seed: int = 0, error_cloud: str | None = None, topview: str | None = None) -> dict:
    """Accuracy, completion, Chamfer and F-score of the cloud ``est_path`` against ``ref_path`` (the
    `GeometryResult` as a dict), moved first by the alignment of its trajectory to the ground truth
    (both trajectories or neither; ``topview`` needs them).

    The dict gains ``alignment_scale``, ``alignment`` and ``alignment_trajectory`` when a trajectory aligned
    the map, and ``refine_rotation_deg`` / ``refine_translation_m`` when ``refine`` moved it.
    """
    from ..io.trajectory import read_trajectory
    from .geometry import evaluate_geometry, read_cloud, refine_alignment, write_cloud
    from .trajectory import ape

    est, _ = read_cloud(est_path)
    ref, _ = read_cloud(ref_path)
    alignment = traj_path = gt_traj = est_traj = None
    if est_traj_path is not None:
        traj_path = all_frame_trajectory(est_traj_path)
        gt_traj, est_traj = read_trajectory(gt_traj_path), read_trajectory(traj_path)
        alignment = ape(gt_traj, est_traj, align=align)
        _warn_alignment(gt_traj, est_traj, alignment, align)
        from .geometry import align_points

        est = align_points(est, alignment)
    refinement = None
    if refine:
        est, refinement = refine_alignment(est, ref)
    result = evaluate_geometry(est, ref, samples=samples, threshold=threshold, seed=seed, est_path=est_path,
                               ref_path=ref_path)
    if error_cloud:
        from .plots import error_colours

        write_cloud(error_cloud, est, error_colours(est, ref))
    if topview:
        from ..io.trajectory import Trajectory
        from .plots import plot_trajectories_topview

        aligned = Trajectory.from_matrices(est_traj.stamps, aligned_poses(est_traj, alignment))
        plot_trajectories_topview(gt_traj, aligned, topview, title=f"ATE {alignment.rmse * 100:.2f} cm ({align})")
    d = result.to_dict()
    if alignment is not None:
        d["alignment_scale"] = alignment.scale
        d["alignment"] = align
        d["alignment_trajectory"] = traj_path
    if refinement is not None:
        from ..geometry.umeyama import rotation_angle_deg

        d["refine_rotation_deg"] = rotation_angle_deg(refinement)
        d["refine_translation_m"] = float(np.linalg.norm(refinement[:3, 3]))
    return d


def all_frame_trajectory(traj_path: str) -> str:
    """``traj_path``, or for a run's keyframes.txt the all-frame trajectory.txt beside it."""
    if Path(traj_path).name == "keyframes.txt" and (Path(traj_path).parent / "trajectory.txt").is_file():
        # A run's all-frame trajectory fixes the alignment far better than its few keyframes (on ICL, 111 poses
        # against 4 moved the Sim(3) scale from 0.979 to 0.983), and its keyframe poses are among its lines.
        frames = str(Path(traj_path).parent / "trajectory.txt")
        log.info("aligning with %s, the run's all-frame trajectory beside %s", frames, traj_path)
        return frames
    return traj_path


def _warn_alignment(gt_traj, est_traj, alignment, align: str) -> None:
    """Warnings for an alignment that was asked for but is not to be trusted (computed, but not silently)."""
    from .geometry import alignment_problem, scale_uncertainty

    problem = alignment_problem(gt_traj, est_traj, alignment) if align != "none" else ""
    if problem:
        log.warning("%s; the numbers below may reflect the tilt, not the map", problem)
    scale_problem = scale_uncertainty(gt_traj, est_traj, alignment) if align == "sim3" else ""
    if scale_problem:
        log.warning("%s", scale_problem)


def aligned_poses(traj, alignment) -> np.ndarray:
    """Camera centres of ``traj`` moved by the Sim(3) alignment (rotations turned with it)."""
    from .geometry import align_points

    T = traj.matrices().copy()
    T[:, :3, 3] = align_points(T[:, :3, 3], alignment)
    T[:, :3, :3] = alignment.rotation @ T[:, :3, :3]
    return T
