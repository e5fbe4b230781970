"""TUM RGB-D (``tum``) and the time-stamped listing it shares with ETH3D (`pow3rmap.io.datasets.eth3d`).

Layout: ``rgb.txt`` and ``depth.txt`` list ``timestamp filename`` lines; ``groundtruth.txt`` is a TUM
trajectory. Each rgb stamp is paired with the nearest depth stamp within `MAX_STAMP_DIFFERENCE_S`,
one-to-one, greedily by smallest difference (as TUM's ``associate.py``); a frame's GT pose is interpolated
at its rgb stamp. Without a calibration file the Freiburg camera (fr1/fr2/fr3) is identified from the
recording epoch of the sequence's own time stamps, never from the folder name alone.
"""

from __future__ import annotations

import logging
import re
from functools import partial
from pathlib import Path
from types import MappingProxyType

import numpy as np

from pow3rmap.errors import CalibrationError, DatasetError, TimestampError
from pow3rmap.io.preprocess import Calibration
from pow3rmap.io.textlines import COMMENTS_WHOLE_LINE, parse_number, token_lines
from pow3rmap.io.trajectory import interpolate_poses, read_tum

from .groundtruth import GroundTruth
from .listing import FrameFiles, Layout, require_file
from .registry import DatasetFormat

logger = logging.getLogger(__name__)

#: Largest |t_rgb − t_depth| and |t_rgb − t_gt| accepted, seconds (TUM's tools use the same).
MAX_STAMP_DIFFERENCE_S = 0.02
#: ETH3D's calibration file; its presence is what tells an ETH3D sequence from a TUM one.
ETH3D_CALIBRATION = "calibration.txt"
MARKERS = "rgb.txt + depth.txt (no calibration.txt)"

# Known TUM RGB-D cameras (TUM's published calibration of the colour camera; depth scale 5000).
_TUM_CAMERAS = MappingProxyType(
    {
        1: Calibration(517.3, 516.5, 318.6, 255.3, 5000.0, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
        2: Calibration(520.9, 521.0, 325.1, 249.7, 5000.0, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
        3: Calibration(535.4, 539.2, 320.1, 247.6, 5000.0, None),
    }
)
# UNIX-time windows in which each Freiburg camera recorded: fr1 May 2011, fr2 Sept/Oct 2011,
# fr3 July 2012. Identifying the camera from the data itself, not from the folder name.
_TUM_EPOCHS = MappingProxyType({1: (1305.0e6, 1306.0e6), 2: (1311.0e6, 1315.0e6), 3: (1341.0e6, 1342.0e6)})


def has_stamped_lists(root: Path) -> bool:
    """``rgb.txt`` and ``depth.txt`` are both there (TUM's and ETH3D's shared marker)."""
    return (root / "rgb.txt").is_file() and (root / "depth.txt").is_file()


def _has_markers(root: Path) -> bool:
    return has_stamped_lists(root) and not (root / ETH3D_CALIBRATION).is_file()


def parse_stamped_list(path: Path) -> list[tuple[float, str]]:
    """TUM ``rgb.txt``/``depth.txt``: lines ``timestamp filename`` → [(stamp s, relative path)].

    Only whole lines starting with ``#`` are comments: a file name may contain ``#``.
    """
    entries = []
    for line_number, fields in token_lines(path, error=TimestampError, noun="file", comments=COMMENTS_WHOLE_LINE):
        if len(fields) < 2:
            raise TimestampError(
                f"line {line_number}: expected 'timestamp filename', got {' '.join(fields)!r}", path=path
            )
        entries.append((parse_number(fields[0], path, line_number, "timestamp", TimestampError), fields[1]))
    return entries


def associate(rgb_stamps: np.ndarray, depth_stamps: np.ndarray, tolerance: float) -> list[tuple[int, int]]:
    """One-to-one rgb↔depth pairs with |Δt| ≤ tolerance (seconds), greedily by smallest Δt (TUM
    ``associate.py``), returned sorted by rgb index. ``rgb_stamps`` (N,), ``depth_stamps`` (M,) seconds."""
    order = np.argsort(depth_stamps, kind="stable")
    sorted_depth = depth_stamps[order]
    lows = np.searchsorted(sorted_depth, rgb_stamps - tolerance, side="left")
    highs = np.searchsorted(sorted_depth, rgb_stamps + tolerance, side="right")
    candidates = []
    for rgb_index, (low, high) in enumerate(zip(lows, highs)):
        for k in range(low, high):
            candidates.append((abs(rgb_stamps[rgb_index] - sorted_depth[k]), rgb_index, int(order[k])))
    candidates.sort()
    used_rgb, used_depth, pairs = set(), set(), []
    for _, rgb_index, depth_index in candidates:
        if rgb_index not in used_rgb and depth_index not in used_depth:
            used_rgb.add(rgb_index)
            used_depth.add(depth_index)
            pairs.append((rgb_index, depth_index))
    return sorted(pairs)


def list_stamped(root: Path, fmt: str, markers: str) -> Layout:
    """TUM / ETH3D: associated rgb/depth pairs; ``fmt`` and ``markers`` name the format in messages."""
    rgb_list = require_file(root / "rgb.txt", fmt, markers)
    depth_list = require_file(root / "depth.txt", fmt, markers)
    rgb_entries = parse_stamped_list(rgb_list)
    depth_entries = parse_stamped_list(depth_list)
    for listing, entries in ((rgb_list, rgb_entries), (depth_list, depth_entries)):
        if not entries:
            raise DatasetError("no frames: the file lists no images", path=listing)
    pairs = associate(
        np.array([s for s, _ in rgb_entries]), np.array([s for s, _ in depth_entries]), MAX_STAMP_DIFFERENCE_S
    )
    if not pairs:
        raise TimestampError(
            f"no rgb stamp has a depth stamp within {MAX_STAMP_DIFFERENCE_S} s in {depth_list.name}",
            path=rgb_list,
        )
    if len(pairs) < len(rgb_entries):
        logger.info("%s: %d of %d rgb frames have no depth within %.2f s and are skipped",
                    root, len(rgb_entries) - len(pairs), len(rgb_entries), MAX_STAMP_DIFFERENCE_S)
    frames = [
        FrameFiles(index, rgb_entries[r][0], root / rgb_entries[r][1], root / depth_entries[d][1])
        for index, (r, d) in enumerate(pairs)
    ]
    return Layout(frames, listed_in="rgb.txt/depth.txt")


def _sorted_tum_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM trajectory → stamps (M,) seconds, sorted, and T_WC (M, 4, 4) float64 in that order."""
    traj = read_tum(path)
    order = np.argsort(traj.stamps, kind="stable")
    return traj.stamps[order], traj.matrices()[order]


def stamped_ground_truth(root: Path, frames: list[FrameFiles]) -> GroundTruth | None:
    """``groundtruth.txt`` (TUM format), when present: each kept frame's pose interpolated at its rgb stamp
    (linear translation, slerp rotation) between the GT samples around it, when both are within
    `MAX_STAMP_DIFFERENCE_S`; NaN otherwise (TUM's GT often starts a few ms after the first image)."""
    gt_path = root / "groundtruth.txt"
    if not gt_path.is_file():
        return None

    def load(kept: list[FrameFiles]) -> np.ndarray:
        gt_stamps, gt_poses = _sorted_tum_trajectory(gt_path)
        return interpolate_poses(gt_stamps, gt_poses, np.array([f.stamp for f in kept]), MAX_STAMP_DIFFERENCE_S)

    return GroundTruth(gt_path, load)


def _freiburg_camera_from_stamps(stamps: np.ndarray, root: Path) -> int:
    """1, 2 or 3: the Freiburg camera whose recording epoch contains all of the sequence's stamps."""
    first, last = float(np.min(stamps)), float(np.max(stamps))
    for camera, (start, end) in _TUM_EPOCHS.items():
        if start <= first and last < end:
            return camera
    epochs = ", ".join(f"fr{c}: {s:.4g}-{e:.4g}" for c, (s, e) in _TUM_EPOCHS.items())
    raise CalibrationError(
        f"time stamps {first:.6f}-{last:.6f} lie in no known TUM recording epoch ({epochs}), so the "
        "camera cannot be identified; pass --calib with a calibration YAML",
        path=root / "rgb.txt",
    )


def tum_calibration(root: Path, stamps: np.ndarray) -> tuple[Calibration, str]:
    """The known Freiburg camera recording ``stamps`` ((N,) seconds); a folder name ``freiburgN`` that
    disagrees is an error asking for ``--calib``."""
    camera = _freiburg_camera_from_stamps(stamps, root)
    named = re.search(r"freiburg(\d+)", root.resolve().name, re.IGNORECASE)
    if named is not None and int(named.group(1)) != camera:
        raise CalibrationError(
            f"folder name says freiburg{named.group(1)} but the time stamps were recorded by the fr{camera} "
            "camera; pass --calib with a calibration YAML",
            path=root,
        )
    logger.info("%s: TUM fr%d camera identified from the time stamps", root, camera)
    return _TUM_CAMERAS[camera], "known TUM camera (from time stamps)"


FORMAT = DatasetFormat(
    name="tum",
    markers=MARKERS,
    has_markers=_has_markers,
    list_frames=partial(list_stamped, fmt="tum", markers=MARKERS),
    ground_truth=stamped_ground_truth,
    calibration=tum_calibration,
)
