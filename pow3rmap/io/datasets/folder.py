"""A plain capture folder (``folder``): ``<key>_rgb.{png,jpg,jpeg}`` + ``<key>_depth.{png,tif,tiff,exr,npy}``.

Frames are paired by ``<key>`` and natural-sorted by it (``2_rgb`` before ``10_rgb``). No GT, no stamps,
no calibration of its own (pass ``--calib`` or put ``calibration.yaml`` in the folder).
"""

from __future__ import annotations

import re
from pathlib import Path

from .groundtruth import GroundTruth
from .listing import FrameFiles, Layout, any_file_matches, files_by_key, pair_by_key, stampless_frames
from .registry import DatasetFormat

MARKERS = "<key>_rgb.png|jpg + <key>_depth.png|tif|exr|npy files"
_COLOUR = re.compile(r"(.+)_rgb\.(png|jpg|jpeg)", re.IGNORECASE)
_DEPTH = re.compile(r"(.+)_depth\.(png|tif|tiff|exr|npy)", re.IGNORECASE)


def _has_markers(root: Path) -> bool:
    return any_file_matches(root, _COLOUR)


def _list_frames(root: Path) -> Layout:
    colour = files_by_key(root, _COLOUR)
    depth = files_by_key(root, _DEPTH)
    keys = pair_by_key(colour, depth, "*_rgb files", "*_depth files")
    return Layout(stampless_frames(keys, colour, depth))


def _no_ground_truth(root: Path, frames: list[FrameFiles]) -> GroundTruth | None:
    return None


FORMAT = DatasetFormat(
    name="folder",
    markers=MARKERS,
    has_markers=_has_markers,
    list_frames=_list_frames,
    ground_truth=_no_ground_truth,
)
