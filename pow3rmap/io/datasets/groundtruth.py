"""A listed sequence's ground truth: the file it comes from and a loader for the kept frames.

The files themselves are parsed by `pow3rmap.io.trajectory`; this module only maps parsed poses onto
frames. Loading is deferred to `Sequence.gt_poses` so that only the kept frames (after stride) are looked
up, and per-frame pose files of dropped frames are never read.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .listing import FrameFiles

#: Ground-truth loader: kept frames → (N, 4, 4) float64 T_WC (metres), NaN matrices where there is none.
GtLoader = Callable[[list[FrameFiles]], np.ndarray]


@dataclass(frozen=True)
class GroundTruth:
    """Attributes:
    path: the dataset's GT file (for evaluation tools), or None when the GT is spread over per-frame files.
    load: the `GtLoader`.
    """

    path: Path | None
    load: GtLoader


def nan_poses(count: int) -> np.ndarray:
    """(count, 4, 4) NaN matrices: "no GT pose" for every frame."""
    return np.full((count, 4, 4), np.nan)


def poses_by_index(frames: list[FrameFiles], by_index: Mapping[int, np.ndarray]) -> np.ndarray:
    """(N, 4, 4): each frame's pose looked up by its source index, NaN where ``by_index`` has none."""
    poses = nan_poses(len(frames))
    for position, frame in enumerate(frames):
        if frame.index in by_index:
            poses[position] = by_index[frame.index]
    return poses


def indexed_ground_truth(gt_path: Path, parse: Callable[[Path], np.ndarray | dict[int, np.ndarray]]) -> GroundTruth:
    """GT file with poses per source frame index: ``parse`` returns either an (M, 4, 4) array in frame
    order (NICE-SLAM ``traj.txt``: pose ``i`` is frame ``i``) or {frame index: (4, 4)} (Open3D ``.log``,
    whose headers name the frame)."""

    def load(frames: list[FrameFiles]) -> np.ndarray:
        parsed = parse(gt_path)
        return poses_by_index(frames, parsed if isinstance(parsed, dict) else dict(enumerate(parsed)))

    return GroundTruth(gt_path, load)
