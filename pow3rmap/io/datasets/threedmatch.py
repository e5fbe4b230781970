"""3DMatch / tsdf-fusion (``3dmatch``): 7-Scenes' per-frame layout (`pow3rmap.io.datasets.seven_scenes`)
with JPEG or PNG colour and ``camera-intrinsics.txt``, the sequence's own calibration.

Depth is in millimetres; 0 is invalid always, 65535 too (as 7-Scenes, whose scenes 3DMatch repackages).
"""

from __future__ import annotations

import re
from functools import partial
from pathlib import Path

import numpy as np

from pow3rmap.errors import CalibrationError
from pow3rmap.io.preprocess import Calibration
from pow3rmap.io.textlines import COMMENTS_WHOLE_LINE, parse_number, token_lines

from .listing import any_file_matches
from .registry import DatasetFormat
from .seven_scenes import THREEDMATCH_INTRINSICS, list_per_frame, per_frame_ground_truth

MARKERS = "camera-intrinsics.txt + frame-XXXXXX.color.jpg|png files"
_COLOUR = re.compile(r"frame-(\d+)\.color\.(?:png|jpg|jpeg)", re.IGNORECASE)
_DEPTH_SCALE = 1000.0  # millimetres


def _has_markers(root: Path) -> bool:
    return (root / THREEDMATCH_INTRINSICS).is_file() and any_file_matches(root, _COLOUR)


def read_3dmatch_intrinsics(path: Path) -> Calibration:
    """3DMatch ``camera-intrinsics.txt``: the 3×3 K, row-major (fx 0 cx / 0 fy cy / 0 0 1); depth in mm."""
    rows = list(token_lines(path, error=CalibrationError, noun="file", comments=COMMENTS_WHOLE_LINE))
    if len(rows) != 3 or any(len(fields) != 3 for _, fields in rows):
        raise CalibrationError("expected a 3x3 intrinsic matrix: 3 lines of 3 numbers", path=path)
    K = np.array([[parse_number(f, path, n, "intrinsic", CalibrationError) for f in fields] for n, fields in rows])
    if not (np.allclose(K[2], [0.0, 0.0, 1.0]) and K[0, 1] == 0.0 and K[1, 0] == 0.0):
        raise CalibrationError("expected an intrinsic matrix 'fx 0 cx / 0 fy cy / 0 0 1' (no skew, last row 0 0 1)",
                               path=path)
    try:
        return Calibration(K[0, 0], K[1, 1], K[0, 2], K[1, 2], _DEPTH_SCALE)
    except CalibrationError as error:
        raise CalibrationError(error.rule, path=path) from None


def _own_intrinsics(root: Path, stamps: np.ndarray) -> tuple[Calibration, str]:
    path = root / THREEDMATCH_INTRINSICS
    return read_3dmatch_intrinsics(path), str(path)


FORMAT = DatasetFormat(
    name="3dmatch",
    markers=MARKERS,
    has_markers=_has_markers,
    list_frames=partial(list_per_frame, colour_pattern=_COLOUR, colour_what="*.color.jpg|png"),
    ground_truth=per_frame_ground_truth(_COLOUR),
    calibration=_own_intrinsics,
)
