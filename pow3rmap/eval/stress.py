"""Stress cases built from the shared sequences, for the sensor front end's tests and `bench_tracking`.

Real data it was not tuned on cannot be shared, so its failure modes are rebuilt from the data that is:

- ``grey``: the colour replaced by flat grey, so nothing that relies on image texture (SIFT, its retrieval)
  has any support: what a white wall or a plain cabinet gives, with the kitchen's real depth;
- ``fastest``: the 40 consecutive frames of fastest rotation, found from the ground truth (never a
  hard-coded range), at a stride that multiplies the rotation per frame;
- ``gap``: frames dropped in the middle of that rotation (a USB camera stalling while it turns);
- ICL-NUIM's noise-free frames as they are (`icl_case`).

A case is a list of frames (read once) plus what it is; `score` measures a run on it against the
ground truth: lost frames, frames more than 5 cm off, ATE.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..frames import Frame

GREY = 128  # the flat colour of a textureless case (any constant works: it has no gradient)
OFF_M = 0.05  # a frame "more than 5 cm off" its ground-truth pose after alignment


@dataclass(frozen=True)
class StressCase:
    """Frames of one stress case, with their ground truth (``gt``: (N, 4, 4) T_WC, one per frame)."""

    name: str
    frames: list[Frame]
    what: str

    @property
    def gt(self) -> np.ndarray:
        return np.stack([f.pose_gt for f in self.frames])

    @property
    def stamps(self) -> np.ndarray:
        return np.array([f.timestamp for f in self.frames])


def flat_grey(frame: Frame) -> Frame:
    """The frame with its colour replaced by one grey value: no texture at all, the same depth."""
    return dataclasses.replace(frame, rgb=np.full_like(frame.rgb, GREY))


def rotation_speed_deg(gt: np.ndarray) -> np.ndarray:
    """(N-1,) degrees of rotation between consecutive ground-truth poses (N, 4, 4)."""
    R = np.einsum("nji,njk->nik", gt[:-1, :3, :3], gt[1:, :3, :3])  # R_i^T R_{i+1}
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def fastest_window(gt: np.ndarray, length: int) -> int:
    """First index of the ``length`` consecutive frames whose ground truth rotates the most."""
    speed = rotation_speed_deg(gt)
    if len(speed) < length - 1:
        raise ValueError(f"a window of {length} frames needs at least {length} poses, got {len(gt)}")
    total = np.convolve(speed, np.ones(length - 1), "valid")
    return int(np.argmax(total))


def grey_case(seq, stride: int) -> StressCase:
    frames = [flat_grey(seq[i]) for i in range(0, len(seq), stride)]
    return StressCase(f"grey, stride {stride}", frames,
                      f"colour flattened to grey (no texture), every {stride}th frame")


def fastest_case(seq, stride: int, length: int = 40) -> StressCase:
    start = fastest_window(seq.gt_poses, length)
    frames = [seq[i] for i in range(start, start + length, stride)]
    total = rotation_speed_deg(seq.gt_poses[start:start + length]).sum()
    return StressCase(f"fastest {length}, stride {stride}", frames,
                      f"frames {start}-{start + length - 1} ({total:.0f}° in all), every {stride}th")


def gap_case(seq, gap: int = 8, length: int = 40) -> StressCase:
    """The fastest window with ``gap`` frames dropped at its middle."""
    start = fastest_window(seq.gt_poses, length)
    middle = start + length // 2
    keep = [i for i in range(start, start + length) if not middle <= i < middle + gap]
    return StressCase(f"{gap}-frame gap in rotation", [seq[i] for i in keep],
                      f"frames {start}-{start + length - 1} without {middle}-{middle + gap - 1}")


def icl_case(path, calib, log_name: str = "trajectory_open3d_estimated_211.log") -> StressCase:
    """ICL-NUIM frames (format ``icl`` with the ``calib`` file) posed by the ``.log`` trajectory in ``path``
    (the shared clip's is Open3D's reconstruction of the same frames, within 1-2 mm of the ground truth)."""
    from pathlib import Path

    from ..io.datasets import open_sequence
    from ..io.trajectory import read_open3d_log_matrices

    seq = open_sequence(path, format="icl", calib=calib)
    _, poses = read_open3d_log_matrices(Path(path) / log_name)
    frames = [dataclasses.replace(seq[i], pose_gt=poses[seq[i].index]) for i in range(len(seq))]
    return StressCase("ICL clean", frames, f"scored against {log_name}")


@dataclass(frozen=True)
class CaseScore:
    """A run on a stress case: ``posed`` frames (written as tracked), their SE3 ATE (m), how many of them
    are more than `OFF_M` off, and the worst."""

    frames: int
    posed: int
    ate_se3: float
    off: int
    worst: float


def score(case: StressCase, stamps: np.ndarray, poses: list[np.ndarray]) -> CaseScore:
    """Per-frame errors of ``poses`` (rigid (4, 4) T_WC at ``stamps``, the frames a run wrote as posed)
    after the SE3 alignment that minimises them (`pow3rmap.eval.trajectory.ape`, as evo's ``--align``)."""
    from ..io.trajectory import Trajectory
    from .trajectory import ape

    if len(poses) < 3:  # too few to align
        return CaseScore(len(case.frames), len(poses), float("nan"), len(poses), float("nan"))
    gt = Trajectory.from_matrices(case.stamps, case.gt)
    result = ape(gt, Trajectory.from_matrices(np.asarray(stamps), np.stack(poses)), align="se3", max_diff=1e-6)
    return CaseScore(len(case.frames), len(poses), result.rmse, int((result.errors > OFF_M).sum()), result.max)
