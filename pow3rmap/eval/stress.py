"""Stress cases built from the shared sequences, for the sensor front end's tests and `bench_tracking`.

Real data it was not tuned on cannot be shared, so its failure modes are rebuilt from the data that is:

- ``grey``: the colour replaced by flat grey, so nothing that relies on image texture (SIFT, its retrieval)
  has any support: what a white wall or a plain cabinet gives, with the kitchen's real depth;
- ``fastest``: the 40 consecutive frames of fastest rotation, found from the ground truth (never a
  hard-coded range), at a stride that multiplies the rotation per frame;
- ``gap``: frames dropped in the middle of that rotation (a USB camera stalling while it turns);
- ICL-NUIM's noise-free frames as they are (`icl_case`);
- ``far frames``: a whole clip scored on its far-depth frames too (`far_frames_case`: TUM fr1/rpy looks past the
  desk, median depth beyond `FAR_M`, and drifts there), the frames found from the depth;
- a whole clip as it is (`clip_case`: TUM fr3/cabinet's 58 textureless keyframes at 1.5 Hz, a loop);
- ``far depth``: the kitchen with every depth nearer than `FAR_M` removed, on the longest window where enough
  depth beyond it remains (`far_depth_case`): a camera looking across a room;
- ``drift``: a case at two strides (`stride_cases`), for the ATE per keyframe (stride 1 against stride 4).

A case is a list of frames (read once) plus what it is; `score` measures a run on it against the
ground truth: lost frames, frames more than 5 cm off, ATE, and the ATE over the case's ``focus`` frames.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..frames import Frame

GREY = 128  # the flat colour of a textureless case (any constant works: it has no gradient)
OFF_M = 0.05  # a frame "more than 5 cm off" its ground-truth pose after alignment
# "Far" depth: beyond the 0.9-1.7 m of a desk or a kitchen counter seen from arm's length. TUM fr1/rpy's frame
# medians have no value between 1.67 and 2.06 m, so 2 m splits its far frames from the rest wherever the bound
# falls in that gap; the Kinect's depth noise at 2 m is ~4x that at 1 m (quadratic in depth).
FAR_M = 2.0
FAR_FRACTION = 0.5  # a far-depth frame keeps depth beyond FAR_M on at least half its pixels
DRIFT_STRIDES = (1, 4)  # the per-keyframe drift: stride 1 against stride 4


@dataclass(frozen=True)
class StressCase:
    """Frames of one stress case, with their ground truth (``gt``: (N, 4, 4) T_WC, one per frame)."""

    name: str
    frames: list[Frame]
    what: str
    focus: tuple[int, ...] = ()  # positions in ``frames`` scored on their own as well (`CaseScore.focus_ate`)
    group: str = ""  # the clip of a `stride_cases` pair ("" for any other case)
    stride: int = 1  # the clip's stride in that pair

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


def median_depth(frame: Frame) -> float:
    """Median of the frame's valid depth (m); NaN when it has none."""
    valid = frame.depth[frame.depth > 0]
    return float(np.median(valid)) if valid.size else float("nan")


def far_fraction(frame: Frame, far_m: float = FAR_M) -> float:
    """Fraction of the frame's pixels (all of them, valid or not) whose depth is beyond ``far_m`` metres."""
    return float((frame.depth > far_m).mean())


def longest_run(keep: np.ndarray) -> tuple[int, int]:
    """``(start, stop)`` of the longest run of True in the (N,) bool ``keep`` (the first such; (0, 0) if none)."""
    edges = np.diff(np.concatenate([[0], keep.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    if not starts.size:
        return 0, 0
    best = int(np.argmax(stops - starts))
    return int(starts[best]), int(stops[best])


def clip_case(seq, name: str, what: str) -> StressCase:
    """Every frame of ``seq`` as it is."""
    return StressCase(name, [seq[i] for i in range(len(seq))], what)


def far_frames_case(seq, name: str, far_m: float = FAR_M) -> StressCase:
    """Every frame of ``seq``, with ``focus`` on the frames whose median valid depth is beyond ``far_m`` metres."""
    frames = [seq[i] for i in range(len(seq))]
    far = tuple(i for i, f in enumerate(frames) if median_depth(f) > far_m)
    spans = f"{len(far)} frames" if not far else f"{len(far)} frames in {far[0]}-{far[-1]}"
    return StressCase(name, frames, f"whole clip; far: median depth > {far_m:g} m ({spans})", focus=far)


def without_near_depth(frame: Frame, near_m: float = FAR_M) -> Frame:
    """The frame with every depth of ``near_m`` metres or nearer removed (0, invalid); colour unchanged."""
    return dataclasses.replace(frame, depth=np.where(frame.depth > near_m, frame.depth, 0).astype(np.float32))


def far_depth_case(seq, near_m: float = FAR_M, min_fraction: float = FAR_FRACTION) -> StressCase:
    """The longest run of consecutive frames of ``seq`` that keep depth beyond ``near_m`` metres on at least
    ``min_fraction`` of their pixels, with all nearer depth removed (`without_near_depth`)."""
    frames = [without_near_depth(seq[i], near_m) for i in range(len(seq))]
    start, stop = longest_run(np.array([far_fraction(f, near_m) >= min_fraction for f in frames]))
    if stop - start < 3:
        raise ValueError(f"no 3 consecutive frames keep {min_fraction:.0%} of their pixels beyond {near_m:g} m")
    first, last = frames[start].index, frames[stop - 1].index
    return StressCase(f"far depth (> {near_m:g} m)", frames[start:stop],
                      f"frames {first}-{last}: each ≥ {min_fraction:.0%} of pixels beyond {near_m:g} m, "
                      f"nearer depth removed")


def stride_cases(case: StressCase, strides: tuple[int, ...] = DRIFT_STRIDES) -> list[StressCase]:
    """``case`` at each of ``strides`` (the same motion with fewer, farther frames; its focus frames that a
    stride keeps stay in focus), grouped under the case's name for `bench_tracking`'s ATE ratio."""
    return [dataclasses.replace(case, name=f"{case.name}, stride {s}", frames=case.frames[::s],
                                what=case.what if s == 1 else f"{case.what}; every {s}th frame",
                                focus=tuple(p // s for p in case.focus if p % s == 0), group=case.name, stride=s)
            for s in strides]


@dataclass(frozen=True)
class CaseScore:
    """A run on a stress case: ``posed`` frames (written as tracked), their SE3 ATE (m), how many of them
    are more than `OFF_M` off, and the worst (m). ``focus_ate`` (m): the RMSE of the posed focus frames' errors
    under the same alignment (their share of the clip's ATE; None when the case has no focus, NaN when none
    of them is posed), over ``focus_posed`` frames."""

    frames: int
    posed: int
    ate_se3: float
    off: int
    worst: float
    focus_ate: float | None = None
    focus_posed: int = 0


def score(case: StressCase, stamps: np.ndarray, poses: list[np.ndarray]) -> CaseScore:
    """Per-frame errors of ``poses`` (rigid (4, 4) T_WC at ``stamps``, the frames a run wrote as posed)
    after the SE3 alignment that minimises them (`pow3rmap.eval.trajectory.ape`, as evo's ``--align``)."""
    from ..io.trajectory import Trajectory
    from .trajectory import ape, associate

    nan = float("nan")
    if len(poses) < 3:  # too few to align
        return CaseScore(len(case.frames), len(poses), nan, len(poses), nan, nan if case.focus else None)
    gt = Trajectory.from_matrices(case.stamps, case.gt)
    est = Trajectory.from_matrices(np.asarray(stamps), np.stack(poses))
    result = ape(gt, est, align="se3", max_diff=1e-6)
    focus_ate, focus_posed = None, 0
    if case.focus:
        ref_idx, _ = associate(gt, est, max_diff=1e-6)  # ape's pairs, in the order of its errors
        errors = result.errors[np.isin(ref_idx, case.focus)]
        focus_posed = int(errors.size)
        focus_ate = float(np.sqrt(np.mean(errors**2))) if errors.size else nan
    return CaseScore(len(case.frames), len(poses), result.rmse, int((result.errors > OFF_M).sum()), result.max,
                     focus_ate, focus_posed)
