"""Calibration precedence: which calibration a sequence is read with, and where it came from.

1. the ``calib`` argument (a YAML file, see `load_calibration_yaml`, or a `Calibration`);
2. ``SEQ/calibration.yaml``;
3. the format's own calibration (`DatasetFormat.calibration`: ETH3D ``calibration.txt``, 3DMatch
   ``camera-intrinsics.txt``, the TUM camera identified from the time stamps, 7-Scenes' published camera);
4. otherwise `CalibrationError` naming what was looked for.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pow3rmap.errors import CalibrationError
from pow3rmap.io.preprocess import Calibration, load_calibration_yaml

from .registry import DatasetFormat

#: Per-sequence calibration file, looked for in the sequence folder (step 2).
SEQUENCE_CALIBRATION = "calibration.yaml"


def resolve_calibration(
    root: Path, fmt: DatasetFormat, calib: str | Path | Calibration | None, source_stamps: np.ndarray
) -> tuple[Calibration, str]:
    """(raw-resolution calibration, where it came from), following the precedence in the module docstring.

    ``source_stamps``: (N,) float64 seconds of all listed frames (before stride), for formats that identify
    their camera from the recording date (TUM).
    """
    if isinstance(calib, Calibration):
        return calib, "calib argument"
    if calib is not None:
        return load_calibration_yaml(calib), str(calib)
    sequence_yaml = root / SEQUENCE_CALIBRATION
    if sequence_yaml.is_file():
        return load_calibration_yaml(sequence_yaml), str(sequence_yaml)
    if fmt.calibration is not None:
        return fmt.calibration(root, source_stamps)
    raise CalibrationError(
        f"no calibration for this '{fmt.name}' sequence: looked for the calib argument (--calib) and "
        f"{sequence_yaml.name} in the sequence folder; write one with keys fx fy cx cy depth_scale "
        "[distortion width height]",
        path=sequence_yaml,
    )
