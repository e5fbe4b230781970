"""Replica as rendered by NICE-SLAM (``replica``): ``results/frameXXXXXX.jpg`` + ``results/depthXXXXXX.png``,
GT ``traj.txt`` with one row-major 4×4 camera-to-world matrix per line (line ``i`` = frame ``i``).

No calibration file of its own (the preset ``calib/replica`` has the published camera) and no stamps.
"""

from __future__ import annotations

import re
from pathlib import Path

from pow3rmap.io.trajectory import read_matrix_per_line

from .groundtruth import GroundTruth, indexed_ground_truth
from .listing import FrameFiles, Layout, any_file_matches, files_by_key, pair_by_key, stampless_frames
from .registry import DatasetFormat

MARKERS = "results/frameXXXXXX.jpg files (+ traj.txt)"
_COLOUR = re.compile(r"frame(\d+)\.(jpg|jpeg|png)", re.IGNORECASE)
_DEPTH = re.compile(r"depth(\d+)\.png", re.IGNORECASE)


def _has_markers(root: Path) -> bool:
    return any_file_matches(root / "results", _COLOUR)


def _list_frames(root: Path) -> Layout:
    results = root / "results"
    colour = files_by_key(results, _COLOUR)
    depth = files_by_key(results, _DEPTH)
    keys = pair_by_key(colour, depth, "results/frame*", "results/depth*.png")
    return Layout(stampless_frames(keys, colour, depth))


def _ground_truth(root: Path, frames: list[FrameFiles]) -> GroundTruth | None:
    gt_path = root / "traj.txt"
    return indexed_ground_truth(gt_path, read_matrix_per_line) if gt_path.is_file() else None


FORMAT = DatasetFormat(
    name="replica",
    markers=MARKERS,
    has_markers=_has_markers,
    list_frames=_list_frames,
    ground_truth=_ground_truth,
)
