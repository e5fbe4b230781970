"""ICL-NUIM / Open3D / Redwood folders (``icl``): ``image/`` or ``color/`` + ``depth/``, GT ``trajectory.log``.

Colour and depth are paired by natural-sorted position, not by name: Redwood names them with different
time stamps. ``trajectory.log`` is Open3D's format (per pose a header ``i i i+1`` naming the frame, then the
4 rows of T_WC). No calibration file of its own (the preset ``calib/icl_nuim``,
``augmented_icl_nuim.yaml``) and no stamps.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pow3rmap.errors import DatasetError, FormatError
from pow3rmap.io.trajectory import read_open3d_log_matrices

from .groundtruth import GroundTruth, indexed_ground_truth
from .listing import NOMINAL_FPS, FrameFiles, Layout, files_with_suffix, pair_by_key
from .registry import DatasetFormat

MARKERS = "image/ or color/ folder + depth/ folder"
_COLOUR_SUFFIXES = (".png", ".jpg", ".jpeg")
_DEPTH_SUFFIXES = (".png", ".tif", ".tiff", ".exr", ".npy")


def _colour_folders(root: Path) -> list[Path]:
    return [root / name for name in ("image", "color") if (root / name).is_dir()]


def _has_markers(root: Path) -> bool:
    return bool(_colour_folders(root)) and (root / "depth").is_dir()


def _list_frames(root: Path) -> Layout:
    colour_folders = _colour_folders(root)
    if len(colour_folders) != 1 or not (root / "depth").is_dir():
        rule = "exactly one of image/ and color/" if len(colour_folders) > 1 else "an image/ or color/ folder"
        raise FormatError(f"format 'icl' needs {rule} plus a depth/ folder", path=root)
    colour_files = files_with_suffix(colour_folders[0], _COLOUR_SUFFIXES)
    depth_files = files_with_suffix(root / "depth", _DEPTH_SUFFIXES)
    if len(colour_files) != len(depth_files):
        # Pairing is by sorted position (Redwood names colour and depth with different time stamps),
        # but when names do match, say which frame lacks its partner.
        colour = {p.stem: p for p in colour_files}
        depth = {p.stem: p for p in depth_files}
        if set(colour) < set(depth) or set(depth) < set(colour):
            pair_by_key(colour, depth, f"in {colour_folders[0].name}/", "in depth/")
        raise DatasetError(
            f"colour/depth count mismatch: {len(colour_files)} images in {colour_folders[0].name}/ "
            f"vs {len(depth_files)} in depth/ (they are paired by sorted name)",
            path=root / "depth",
        )
    frames = [
        FrameFiles(i, i / NOMINAL_FPS, rgb, depth) for i, (rgb, depth) in enumerate(zip(colour_files, depth_files))
    ]
    return Layout(frames)


def _log_poses_by_frame(path: Path) -> dict[int, np.ndarray]:
    """Open3D ``.log`` → {frame index from the pose header: T_WC (4, 4)}."""
    indices, poses = read_open3d_log_matrices(path)
    return {int(i): T for i, T in zip(indices, poses)}


def _ground_truth(root: Path, frames: list[FrameFiles]) -> GroundTruth | None:
    gt_path = root / "trajectory.log"
    return indexed_ground_truth(gt_path, _log_poses_by_frame) if gt_path.is_file() else None


FORMAT = DatasetFormat(
    name="icl",
    markers=MARKERS,
    has_markers=_has_markers,
    list_frames=_list_frames,
    ground_truth=_ground_truth,
)
