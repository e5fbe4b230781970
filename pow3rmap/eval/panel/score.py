"""Scoring a finished run of a panel sequence: ATE, completion, Chamfer, and the per-dataset summaries.

`evaluate_run` reads a run folder (``summary.json``, ``keyframes.txt``, ``trajectory.txt``,
``pointcloud.ply``) and returns its `SequenceResult` row. Per sequence: keyframe and all-frame ATE (Sim3
and SE3, via `eval.trajectory.ape`), completion (all keyframe poses finite and the trajectory's extent
within 2× the ground truth's, paper Sec. IV-A; extent = diagonal of the positions' bounding box, over the
time the ground truth covers), Chamfer where the sequence has a ``reference`` (the map moved by the
alignment of the trajectory to the GT, as ``eval geometry --est-traj``), wall time and FPS.

`dataset_summaries` gives, per dataset, the mean and median over completed sequences and the ETH3D-style
AUC of success vs threshold up to 0.5 m: ∫₀^0.5 #{ATE ≤ t} dt, so N sequences give at most N/2.
"""

from __future__ import annotations

import json
import math
import statistics
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...errors import TrajectoryError
from ...io.atomic import atomic_path
from .spec import GT_DEPTH_REFERENCE, PanelSequence

AUC_MAX_THRESHOLD = 0.5  # metres
COMPLETION_EXTENT_RATIO = 2.0
SUMMARY_KEYS = ("ate_kf_sim3", "ate_kf_se3", "ate_all_sim3", "ate_all_se3", "chamfer", "fps", "wall_s")


@dataclass
class SequenceResult:
    """One row of the tables (``results.csv`` columns, in this order; `extra` goes to ``results.json`` only)."""

    name: str
    dataset: str
    status: str  # "ok", "failed", "incomplete"
    error: str = ""
    frames: int = 0
    keyframes: int = 0
    wall_s: float = float("nan")
    fps: float = float("nan")
    ate_kf_sim3: float = float("nan")
    ate_kf_se3: float = float("nan")
    ate_all_sim3: float = float("nan")
    ate_all_se3: float = float("nan")
    chamfer: float = float("nan")
    chamfer_align: str = ""  # the alignment the Chamfer was computed after ('' when there is none)
    extra: dict = field(default_factory=dict)


def _extent(positions: np.ndarray) -> float:
    return float(np.linalg.norm(positions.max(axis=0) - positions.min(axis=0))) if len(positions) else 0.0


def evaluate_run(seq: PanelSequence, out: Path, references: Path) -> SequenceResult:
    """Score the finished run in `out` against the sequence's GT; `references`: where gt-depth clouds are cached.

    Raises (Pow3rmapError, OSError, ValueError) for a run that cannot be read; `execute.run_sequence`
    records those as the sequence's failure.
    """
    # Imported here, not at the top: reading and checking a panel file needs none of them.
    from ...io.datasets import open_sequence
    from ...io.trajectory import Trajectory, read_trajectory, read_tum
    from ..trajectory import ape

    result = SequenceResult(seq.name, seq.dataset, "ok")
    summary = json.loads((out / "summary.json").read_text())
    result.frames, result.keyframes = summary.get("frames", 0), summary.get("keyframes", 0)
    result.wall_s, result.fps = summary.get("wall_s", float("nan")), summary.get("fps", float("nan"))
    keyframes, frames = read_tum(out / "keyframes.txt"), read_tum(out / "trajectory.txt")
    sequence = None
    if seq.gt is not None:
        gt = read_trajectory(seq.gt)
    else:
        sequence = open_sequence(seq.path, format=seq.format, calib=seq.calib)
        if not sequence.has_gt:
            result.extra["note"] = "no ground truth"
            return result
        ok = np.all(np.isfinite(sequence.gt_poses.reshape(len(sequence), -1)), axis=1)
        gt = Trajectory.from_matrices(sequence.stamps[ok], sequence.gt_poses[ok])
    finite = bool(np.isfinite(keyframes.positions).all())
    # Extents over the time the ground truth covers (a GT may cover only part of the run).
    covered = (frames.stamps >= gt.stamps.min() - 0.02) & (frames.stamps <= gt.stamps.max() + 0.02)
    complete = finite and _extent(frames.positions[covered]) <= COMPLETION_EXTENT_RATIO * _extent(gt.positions)
    if not complete:
        result.status = "incomplete"
        result.extra["note"] = "trajectory not finite or extent > 2x the ground truth's"
    alignments = {}
    for traj, key in ((keyframes, "kf"), (frames, "all")):
        for align in ("sim3", "se3"):
            try:
                alignments[key, align] = ape(gt, traj, align=align, max_diff=0.02)
                setattr(result, f"ate_{key}_{align}", alignments[key, align].rmse)
            except TrajectoryError as exc:  # e.g. fewer than 3 keyframes to align: that number is absent
                result.extra[f"ate_{key}_{align}"] = str(exc)
    if seq.reference is not None and complete:
        if seq.align == "none":
            alignments["all", "none"] = ape(gt, frames, align="none", max_diff=0.02)
        if ("all", seq.align) in alignments:
            _chamfer(seq, out, gt, frames, alignments["all", seq.align], sequence, references, result)
        else:
            result.extra["chamfer_error"] = result.extra[f"ate_all_{seq.align}"]
    return result


def _chamfer(seq, out, gt, frames, alignment, sequence, references, result) -> None:
    """Chamfer of the run's map against the reference, after `alignment` (the all-frame trajectory's Sim(3)
    to the GT)."""
    from ...io.datasets import open_sequence
    from ..geometry import align_points, alignment_problem, build_reference, evaluate_geometry, read_cloud, write_cloud

    if seq.reference == GT_DEPTH_REFERENCE:
        ref_path = references / f"{seq.name}_every{seq.reference_every}.ply"
        if not ref_path.is_file():
            sequence = sequence or open_sequence(seq.path, format=seq.format, calib=seq.calib)
            points, colours = build_reference(sequence, every=seq.reference_every)  # the paper's cull per format
            ref_path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(ref_path) as tmp:
                write_cloud(tmp, points, colours)
    else:
        ref_path = seq.reference
    # a rotation-only run cannot place a map (unless it is not moved at all)
    problem = alignment_problem(gt, frames, alignment, max_diff=0.02) if seq.align != "none" else ""
    if problem:
        result.extra["chamfer_error"] = problem
        return
    est, _ = read_cloud(out / "pointcloud.ply")
    ref, _ = read_cloud(ref_path)
    geometry = evaluate_geometry(align_points(est, alignment), ref, est_path=out / "pointcloud.ply", ref_path=ref_path)
    result.chamfer = geometry.chamfer
    result.chamfer_align = seq.align
    result.extra.update(accuracy=geometry.accuracy, completion=geometry.completion, fscore=geometry.fscore,
                        reference=str(ref_path))


def auc(ates: list[float], max_threshold: float = AUC_MAX_THRESHOLD) -> float:
    """∫₀^max #{ATE ≤ t} dt (failed sequences: NaN, never a success) = Σ max(0, max − ATE)."""
    return float(sum(max(0.0, max_threshold - a) for a in ates if math.isfinite(a)))


def dataset_summaries(results: list[SequenceResult]) -> dict[str, dict]:
    """Per dataset, over its completed sequences: mean and median of every number in `SUMMARY_KEYS` (NaN
    where none is finite), counts, and the AUC over all its sequences (failed ones count as never succeeding)."""
    out = {}
    for dataset in dict.fromkeys(r.dataset for r in results):
        rs = [r for r in results if r.dataset == dataset]
        completed = [r for r in rs if r.status == "ok"]
        summary = {"sequences": len(rs), "completed": len(completed),
                   "auc": auc([r.ate_kf_sim3 if r.status == "ok" else math.nan for r in rs]),
                   "auc_max": len(rs) * AUC_MAX_THRESHOLD}
        for key in SUMMARY_KEYS:
            vals = [getattr(r, key) for r in completed if math.isfinite(getattr(r, key))]
            summary[f"mean_{key}"] = statistics.mean(vals) if vals else math.nan
            summary[f"median_{key}"] = statistics.median(vals) if vals else math.nan
        out[dataset] = summary
    return out
