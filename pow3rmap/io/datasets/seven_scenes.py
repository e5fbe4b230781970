"""Microsoft 7-Scenes (``7scenes``) and the per-frame layout it shares with 3DMatch
(`pow3rmap.io.datasets.threedmatch`).

Layout: ``frame-XXXXXX.color.png``, ``frame-XXXXXX.depth.png`` (millimetres, 65535 = invalid) and
``frame-XXXXXX.pose.txt`` (the 4×4 T_WC) per frame, no time stamps. Without a calibration the dataset's
one published depth camera is used, with a warning, since 7-Scenes ships no calibration file.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np

from pow3rmap.errors import TrajectoryError
from pow3rmap.io.preprocess import Calibration
from pow3rmap.io.trajectory import read_matrix_file

from .groundtruth import GroundTruth, nan_poses
from .listing import FrameFiles, Layout, any_file_matches, files_by_key, pair_by_key, stampless_frames
from .registry import DatasetFormat

logger = logging.getLogger(__name__)

MARKERS = "frame-XXXXXX.color.png files (no camera-intrinsics.txt)"
#: 3DMatch's calibration file; its presence is what tells a 3DMatch sequence from a 7-Scenes one.
THREEDMATCH_INTRINSICS = "camera-intrinsics.txt"
#: Raw depth value of a missing measurement (besides 0).
INVALID_DEPTH = 65535

COLOUR = re.compile(r"frame-(\d+)\.color\.png", re.IGNORECASE)
_DEPTH = re.compile(r"frame-(\d+)\.depth\.png", re.IGNORECASE)
# Microsoft 7-Scenes' published depth camera (Kinect v1): one calibration for every scene, depth in millimetres.
_SEVEN_SCENES_CAMERA = Calibration(585.0, 585.0, 320.0, 240.0, 1000.0)
# A pose file's rotation may deviate from orthonormal by this much (max |RᵀR − I|) and still count as rigid:
# KinectFusion's poses (7-Scenes) carry float32 drift up to 2.4e-4; a scaled or sheared matrix is far beyond.
_ROTATION_TOLERANCE = 1e-2


def _has_markers(root: Path) -> bool:
    return any_file_matches(root, COLOUR) and not (root / THREEDMATCH_INTRINSICS).is_file()


def list_per_frame(root: Path, colour_pattern: re.Pattern = COLOUR, colour_what: str = "*.color.png") -> Layout:
    """Colour and depth files paired by frame number; ``colour_pattern`` (group 1 = the frame number) and
    ``colour_what`` (for messages) let 3DMatch accept JPEG colour."""
    colour = files_by_key(root, colour_pattern)
    depth = files_by_key(root, _DEPTH)
    keys = pair_by_key(colour, depth, colour_what, "*.depth.png")
    return Layout(stampless_frames(keys, colour, depth), depth_invalid_value=INVALID_DEPTH)


def rigid(matrix: np.ndarray, path: Path) -> np.ndarray:
    """A camera-to-world 4×4 whose rotation is orthonormal within `_ROTATION_TOLERANCE`, projected onto
    SO(3) (SVD) so that consumers (the oracle) get an exact rigid motion; anything else is an error."""
    R = matrix[:3, :3]
    deviation = float(np.abs(R.T @ R - np.eye(3)).max())
    if deviation > _ROTATION_TOLERANCE or np.linalg.det(R) <= 0:
        raise TrajectoryError(
            f"not a rigid 4x4 pose: the rotation part is not orthonormal with determinant +1 "
            f"(max |R^T R - I| = {deviation:.3g}, det = {np.linalg.det(R):.3g})", path=path)
    U, _, Vt = np.linalg.svd(R)
    out = matrix.copy()
    out[:3, :3] = U @ Vt
    return out


def per_frame_ground_truth(colour_pattern: re.Pattern) -> Callable[[Path, list[FrameFiles]], GroundTruth | None]:
    """GT from ``frame-XXXXXX.pose.txt`` beside each colour image (XXXXXX from ``colour_pattern``'s group 1);
    None when no frame has one. `GroundTruth.path` is None: there is no single GT file."""

    def ground_truth(root: Path, frames: list[FrameFiles]) -> GroundTruth | None:
        pose_paths = {f.index: root / f"frame-{colour_pattern.fullmatch(f.rgb.name).group(1)}.pose.txt"
                      for f in frames}
        pose_files = {index: path for index, path in pose_paths.items() if path.is_file()}
        if not pose_files:
            return None

        def load(kept: list[FrameFiles]) -> np.ndarray:
            poses = nan_poses(len(kept))
            for position, frame in enumerate(kept):
                if frame.index in pose_files:
                    path = pose_files[frame.index]
                    poses[position] = rigid(read_matrix_file(path), path)
            return poses

        return GroundTruth(None, load)

    return ground_truth


def _published_camera(root: Path, stamps: np.ndarray) -> tuple[Calibration, str]:
    c = _SEVEN_SCENES_CAMERA
    logger.warning("%s: no calibration given; using 7-Scenes' published depth camera (fx %g, fy %g, cx %g, "
                   "cy %g, depth in mm); pass --calib to use another", root, c.fx, c.fy, c.cx, c.cy)
    return c, "7-Scenes' published depth camera"


FORMAT = DatasetFormat(
    name="7scenes",
    markers=MARKERS,
    has_markers=_has_markers,
    list_frames=partial(list_per_frame, colour_pattern=COLOUR, colour_what="*.color.png"),
    ground_truth=per_frame_ground_truth(COLOUR),
    calibration=_published_camera,
)
