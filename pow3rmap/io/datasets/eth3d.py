"""ETH3D SLAM (``eth3d``): TUM's listing and GT (`pow3rmap.io.datasets.tum`) plus ``calibration.txt``.

``calibration.txt`` holds ``fx fy cx cy`` on one line (pixels, no distortion); depth PNGs are in units of
1/5000 m as TUM's.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import numpy as np

from pow3rmap.errors import CalibrationError
from pow3rmap.io.preprocess import Calibration
from pow3rmap.io.textlines import COMMENTS_WHOLE_LINE, parse_number, token_lines

from .registry import DatasetFormat
from .tum import ETH3D_CALIBRATION, has_stamped_lists, list_stamped, stamped_ground_truth

MARKERS = "rgb.txt + depth.txt + calibration.txt"
_ETH3D_DEPTH_SCALE = 5000.0


def _has_markers(root: Path) -> bool:
    return has_stamped_lists(root) and (root / ETH3D_CALIBRATION).is_file()


def read_eth3d_calibration(path: Path) -> Calibration:
    """ETH3D ``calibration.txt``: ``fx fy cx cy`` on one line; depth scale 5000."""
    lines = list(token_lines(path, error=CalibrationError, noun="file", comments=COMMENTS_WHOLE_LINE))
    if len(lines) != 1 or len(lines[0][1]) != 4:
        raise CalibrationError("expected one line 'fx fy cx cy'", path=path)
    line_number, fields = lines[0]
    fx, fy, cx, cy = (parse_number(f, path, line_number, "intrinsic", CalibrationError) for f in fields)
    try:
        return Calibration(fx, fy, cx, cy, _ETH3D_DEPTH_SCALE)
    except CalibrationError as error:
        raise CalibrationError(error.rule, path=path) from None


def _eth3d_calibration(root: Path, stamps: np.ndarray) -> tuple[Calibration, str]:
    path = root / ETH3D_CALIBRATION
    return read_eth3d_calibration(path), str(path)


FORMAT = DatasetFormat(
    name="eth3d",
    markers=MARKERS,
    has_markers=_has_markers,
    list_frames=partial(list_stamped, fmt="eth3d", markers=MARKERS),
    ground_truth=stamped_ground_truth,
    calibration=_eth3d_calibration,
)
