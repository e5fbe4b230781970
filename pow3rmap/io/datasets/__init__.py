"""Dataset readers: `open_sequence` turns a sequence folder into a stream of `Frame`s.

Images are read when a frame is asked for (never preloaded); only the file lists, time stamps and
the ground-truth text files are parsed up front. `open_sequence` reads the FIRST frame eagerly so
that a broken dataset fails before any processing starts.

Formats and their marker files
------------------------------
Detection looks at marker files only, never at words in the path. Markers of two formats in one
folder is an error asking for an explicit ``format`` (``--format``).

==========  ==========================================================================================
``tum``     ``rgb.txt`` + ``depth.txt`` and no ``calibration.txt``. GT: ``groundtruth.txt``.
``eth3d``   ``rgb.txt`` + ``depth.txt`` + ``calibration.txt`` (``fx fy cx cy`` on one line, depth
            scale 5000). GT: ``groundtruth.txt`` (TUM format).
``7scenes`` ``frame-XXXXXX.color.png`` (+ ``.depth.png`` in mm, 65535 = invalid → 0, and
            ``.pose.txt`` 4×4 T_WC per frame) and no ``camera-intrinsics.txt``.
``3dmatch`` ``camera-intrinsics.txt`` + ``frame-XXXXXX.color.jpg|png`` (+ ``.depth.png`` in mm, 0 or
            65535 = invalid, and ``.pose.txt``): the 3DMatch / tsdf-fusion variant of 7-Scenes, whose
            ``camera-intrinsics.txt`` (the 3×3 K) is the sequence's own calibration.
``replica`` ``results/frameXXXXXX.jpg`` (+ ``results/depthXXXXXX.png``); GT ``traj.txt``, one
            row-major 4×4 camera-to-world matrix (16 numbers) per line (NICE-SLAM layout).
``icl``     ``image/`` or ``color/`` folder + ``depth/`` folder (ICL-NUIM / Open3D / Redwood layout),
            paired by natural-sorted position. GT: ``trajectory.log`` (Open3D .log: per pose a line
            ``i i i+1`` and 4 rows of a camera-to-world 4×4) when present.
``folder``  files ``<key>_rgb.{png,jpg,jpeg}`` and ``<key>_depth.{png,tif,tiff,exr,npy}`` directly in
            the folder, paired by ``<key>`` and natural-sorted by it (``2_rgb`` before ``10_rgb``).
            No GT.
==========  ==========================================================================================

Colour may be JPEG or PNG in every layout. Depth files with an integer type (16-bit PNG) are divided
by the calibration's ``depth_scale``; float files (32-bit TIFF, EXR, ``.npy``) are taken as metres
and must be finite and ≥ 0 (0 = invalid).

TUM / ETH3D association: each rgb stamp is paired with the nearest depth stamp within 0.02 s,
one-to-one, greedily by smallest difference (as TUM's ``associate.py``). The GT pose of a frame is
interpolated at its rgb stamp (translation linearly, rotation by slerp) between the two GT samples
around it, when both lie within 0.02 s of it; frames outside the GT's span (TUM's GT often starts a
few milliseconds after the first image) or in a wider gap get a NaN matrix in `Sequence.gt_poses` and
``pose_gt=None``. Per-frame GT (7-Scenes, 3DMatch, Replica, ICL) is taken as given; frames without an
entry get NaN too.

Time stamps: the dataset's own (TUM, ETH3D). The other layouts have none, so ``index / 30`` (a
nominal 30 fps) is used, ``index`` being the position in the source sequence before stride.

Calibration precedence
----------------------
1. the ``calib`` argument (a YAML file, see `load_calibration_yaml`, or a `Calibration`);
2. ``SEQ/calibration.yaml``;
3. the dataset's own calibration file (ETH3D ``calibration.txt``, depth scale 5000; 3DMatch
   ``camera-intrinsics.txt``, depth in millimetres);
4. for TUM sequences, the known Freiburg camera (fr1/fr2/fr3), identified from the recording epoch of
   the sequence's own time stamps (fr1 May 2011, fr2 Sept/Oct 2011, fr3 July 2012). If the folder name
   also says ``freiburgN`` and disagrees, or the stamps fit no epoch, it is an error asking for
   ``--calib``; for 7-Scenes sequences, the dataset's one published depth camera (585, 585, 320, 240,
   depth in mm), with a warning that names the values;
5. otherwise `CalibrationError` naming what was looked for.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import cv2
import numpy as np

from pow3rmap.errors import (
    CalibrationError,
    ConfigError,
    DatasetError,
    DepthError,
    FormatError,
    ImageReadError,
    TimestampError,
    TrajectoryError,
)
from pow3rmap.frames import Frame
from pow3rmap.io.preprocess import Calibration, Resampler, load_calibration_yaml
from pow3rmap.io.registration import ColourCalibration, load_colour_calibration, register_colour
from pow3rmap.io.textlines import COMMENTS_WHOLE_LINE, parse_number, token_lines
from pow3rmap.io.trajectory import (
    interpolate_poses,
    read_matrix_file,
    read_matrix_per_line,
    read_open3d_log_matrices,
    read_tum,
)

logger = logging.getLogger(__name__)

#: Largest |t_rgb − t_depth| and |t_rgb − t_gt| accepted, seconds (TUM's tools use the same).
MAX_STAMP_DIFFERENCE_S = 0.02
#: Frame rate assumed for layouts without time stamps.
NOMINAL_FPS = 30.0

_COLOUR_SUFFIXES = (".png", ".jpg", ".jpeg")
_DEPTH_SUFFIXES = (".png", ".tif", ".tiff", ".exr", ".npy")
_SEVEN_SCENES_INVALID_DEPTH = 65535

_MARKERS = MappingProxyType(
    {
        "tum": "rgb.txt + depth.txt (no calibration.txt)",
        "7scenes": "frame-XXXXXX.color.png files (no camera-intrinsics.txt)",
        "3dmatch": "camera-intrinsics.txt + frame-XXXXXX.color.jpg|png files",
        "replica": "results/frameXXXXXX.jpg files (+ traj.txt)",
        "eth3d": "rgb.txt + depth.txt + calibration.txt",
        "icl": "image/ or color/ folder + depth/ folder",
        "folder": "<key>_rgb.png|jpg + <key>_depth.png|tif|exr|npy files",
    }
)
FORMATS: tuple[str, ...] = tuple(_MARKERS)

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
_ETH3D_DEPTH_SCALE = 5000.0
# Microsoft 7-Scenes' published depth camera (Kinect v1): one calibration for every scene, depth in millimetres.
_SEVEN_SCENES_CAMERA = Calibration(585.0, 585.0, 320.0, 240.0, 1000.0)
_THREEDMATCH_INTRINSICS = "camera-intrinsics.txt"
_THREEDMATCH_DEPTH_SCALE = 1000.0  # millimetres
# A pose file's rotation may deviate from orthonormal by this much (max |RᵀR − I|) and still count as rigid:
# KinectFusion's poses (7-Scenes) carry float32 drift up to 2.4e-4; a scaled or sheared matrix is far beyond.
_ROTATION_TOLERANCE = 1e-2


# --------------------------------------------------------------------------------------------------
# Layout description: what a format lister returns
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _FrameFiles:
    """One source frame: ``index`` = position in the source sequence, ``stamp`` seconds."""

    index: int
    stamp: float
    rgb: Path
    depth: Path


#: Ground-truth loader: kept frames → (N, 4, 4) float64 T_WC, NaN matrices where there is none.
GtLoader = Callable[[list[_FrameFiles]], np.ndarray]


@dataclass(frozen=True)
class _Layout:
    frames: list[_FrameFiles]
    gt_path: Path | None = None
    load_gt: GtLoader | None = None
    depth_invalid_value: int | None = None
    listed_in: str = ""  # where the file names came from, for "missing file" messages


# --------------------------------------------------------------------------------------------------
# Small text parsers: lines are split by `pow3rmap.io.textlines`, the parser of every text format in io/;
# pose files are read by `pow3rmap.io.trajectory`
# --------------------------------------------------------------------------------------------------


def _content_lines(path: Path, error: type) -> Iterator[tuple[int, list[str]]]:
    """(1-based line number, whitespace-split fields) of non-empty, non-``#`` lines (file names may hold ``#``)."""
    return token_lines(path, error=error, noun="file", comments=COMMENTS_WHOLE_LINE)


def _parse_stamped_list(path: Path) -> list[tuple[float, str]]:
    """TUM ``rgb.txt``/``depth.txt``: lines ``timestamp filename`` → [(stamp s, relative path)]."""
    entries = []
    for line_number, fields in _content_lines(path, TimestampError):
        if len(fields) < 2:
            raise TimestampError(
                f"line {line_number}: expected 'timestamp filename', got {' '.join(fields)!r}", path=path
            )
        entries.append((parse_number(fields[0], path, line_number, "timestamp", TimestampError), fields[1]))
    return entries


def _parse_tum_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM trajectory → stamps (M,) sorted, T_WC (M, 4, 4) float64."""
    traj = read_tum(path)
    order = np.argsort(traj.stamps, kind="stable")
    return traj.stamps[order], traj.matrices()[order]


def _parse_open3d_log(path: Path) -> dict[int, np.ndarray]:
    """Open3D ``.log`` → {frame index from the pose header: T_WC (4, 4)}."""
    indices, poses = read_open3d_log_matrices(path)
    return {int(i): T for i, T in zip(indices, poses)}


def _parse_matrix_file(path: Path) -> np.ndarray:
    """7-Scenes ``frame-XXXXXX.pose.txt``: 4 rows of 4 numbers → (4, 4), projected onto a rigid motion."""
    return _rigid(read_matrix_file(path), path)


def _rigid(matrix: np.ndarray, path: Path) -> np.ndarray:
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


# --------------------------------------------------------------------------------------------------
# GT loaders
# --------------------------------------------------------------------------------------------------


def _nan_poses(count: int) -> np.ndarray:
    return np.full((count, 4, 4), np.nan)


def _tum_gt_loader(gt_path: Path) -> GtLoader:
    """Time-stamped GT (TUM, ETH3D): each frame's pose interpolated at its rgb stamp (linear translation,
    slerp rotation) between the GT samples around it, when both are within the association tolerance."""

    def load(frames: list[_FrameFiles]) -> np.ndarray:
        gt_stamps, gt_poses = _parse_tum_trajectory(gt_path)
        return interpolate_poses(gt_stamps, gt_poses, np.array([f.stamp for f in frames]), MAX_STAMP_DIFFERENCE_S)

    return load


def _sequential_gt_loader(gt_path: Path, parse: Callable[[Path], np.ndarray | dict[int, np.ndarray]]) -> GtLoader:
    """GT files with poses per source frame index: a list in frame order (NICE-SLAM traj.txt) or a
    mapping from frame index to pose (Open3D .log, whose headers name the frame)."""

    def load(frames: list[_FrameFiles]) -> np.ndarray:
        parsed = parse(gt_path)
        by_index = parsed if isinstance(parsed, dict) else dict(enumerate(parsed))
        poses = _nan_poses(len(frames))
        for position, frame in enumerate(frames):
            if frame.index in by_index:
                poses[position] = by_index[frame.index]
        return poses

    return load


def _per_frame_file_gt_loader(pose_files: dict[int, Path]) -> GtLoader:
    """7-Scenes: one ``.pose.txt`` per frame, keyed by source index."""

    def load(frames: list[_FrameFiles]) -> np.ndarray:
        poses = _nan_poses(len(frames))
        for position, frame in enumerate(frames):
            if frame.index in pose_files:
                poses[position] = _parse_matrix_file(pose_files[frame.index])
        return poses

    return load


# --------------------------------------------------------------------------------------------------
# Format detection
# --------------------------------------------------------------------------------------------------


def _natural_key(text: str) -> list:
    """'frame2' < 'frame10': digit runs compare as numbers."""
    return [int(token) if token.isdigit() else token.lower() for token in re.split(r"(\d+)", text)]


def _files_with_suffix(folder: Path, suffixes: tuple[str, ...]) -> list[Path]:
    if not folder.is_dir():
        return []
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes]
    return sorted(files, key=lambda p: _natural_key(p.name))


_SEVEN_SCENES_COLOUR = re.compile(r"frame-(\d+)\.color\.png", re.IGNORECASE)
_THREEDMATCH_COLOUR = re.compile(r"frame-(\d+)\.color\.(?:png|jpg|jpeg)", re.IGNORECASE)
_SEVEN_SCENES_DEPTH = re.compile(r"frame-(\d+)\.depth\.png", re.IGNORECASE)
_REPLICA_COLOUR = re.compile(r"frame(\d+)\.(jpg|jpeg|png)", re.IGNORECASE)
_REPLICA_DEPTH = re.compile(r"depth(\d+)\.png", re.IGNORECASE)
_FOLDER_COLOUR = re.compile(r"(.+)_rgb\.(png|jpg|jpeg)", re.IGNORECASE)
_FOLDER_DEPTH = re.compile(r"(.+)_depth\.(png|tif|tiff|exr|npy)", re.IGNORECASE)


def _any_file_matches(folder: Path, pattern: re.Pattern) -> bool:
    return folder.is_dir() and any(pattern.fullmatch(p.name) for p in folder.iterdir())


def _icl_colour_folders(root: Path) -> list[Path]:
    return [root / name for name in ("image", "color") if (root / name).is_dir()]


def _has_markers(root: Path, fmt: str) -> bool:
    has_tum_lists = (root / "rgb.txt").is_file() and (root / "depth.txt").is_file()
    if fmt == "tum":
        return has_tum_lists and not (root / "calibration.txt").is_file()
    if fmt == "eth3d":
        return has_tum_lists and (root / "calibration.txt").is_file()
    if fmt == "7scenes":
        return _any_file_matches(root, _SEVEN_SCENES_COLOUR) and not (root / _THREEDMATCH_INTRINSICS).is_file()
    if fmt == "3dmatch":
        return (root / _THREEDMATCH_INTRINSICS).is_file() and _any_file_matches(root, _THREEDMATCH_COLOUR)
    if fmt == "replica":
        return _any_file_matches(root / "results", _REPLICA_COLOUR)
    if fmt == "icl":
        return bool(_icl_colour_folders(root)) and (root / "depth").is_dir()
    if fmt == "folder":
        return _any_file_matches(root, _FOLDER_COLOUR)
    raise AssertionError(fmt)


def _marker_list() -> str:
    return "; ".join(f"{name}: {markers}" for name, markers in _MARKERS.items())


def detect_format(root: str | Path) -> str:
    """The format whose marker files are in ``root`` (see the module docstring).

    Raises:
        FormatError: no format's markers found (the message lists formats and markers), or markers
            of several formats (asks for ``--format``).
    """
    root = Path(root)
    found = [fmt for fmt in FORMATS if _has_markers(root, fmt)]
    if not found:
        raise FormatError(f"no dataset marker files found; expected one of: {_marker_list()}", path=root)
    if len(found) > 1:
        described = ", ".join(f"{fmt} ({_MARKERS[fmt]})" for fmt in found)
        raise FormatError(
            f"marker files of several formats found: {described}; pass --format with one of them",
            path=root,
        )
    return found[0]


# --------------------------------------------------------------------------------------------------
# Format listers: folder → _Layout (file names, stamps, GT loader); no image is read here
# --------------------------------------------------------------------------------------------------


def _require_file(path: Path, fmt: str) -> Path:
    if not path.is_file():
        raise FormatError(f"format '{fmt}' needs {path.name} ({_MARKERS[fmt]})", path=path)
    return path


def _associate(rgb_stamps: np.ndarray, depth_stamps: np.ndarray, tolerance: float) -> list[tuple[int, int]]:
    """One-to-one rgb↔depth pairs with |Δt| ≤ tolerance, greedily by smallest Δt (TUM associate.py),
    returned sorted by rgb index."""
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


def _list_tum_like(root: Path, fmt: str) -> _Layout:
    rgb_list = _require_file(root / "rgb.txt", fmt)
    depth_list = _require_file(root / "depth.txt", fmt)
    rgb_entries = _parse_stamped_list(rgb_list)
    depth_entries = _parse_stamped_list(depth_list)
    for listing, entries in ((rgb_list, rgb_entries), (depth_list, depth_entries)):
        if not entries:
            raise DatasetError("no frames: the file lists no images", path=listing)
    pairs = _associate(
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
        _FrameFiles(index, rgb_entries[r][0], root / rgb_entries[r][1], root / depth_entries[d][1])
        for index, (r, d) in enumerate(pairs)
    ]
    gt_path = root / "groundtruth.txt"
    if gt_path.is_file():
        return _Layout(frames, gt_path, _tum_gt_loader(gt_path), listed_in="rgb.txt/depth.txt")
    return _Layout(frames, listed_in="rgb.txt/depth.txt")


def _pair_by_key(
    colour: dict[str, Path], depth: dict[str, Path], colour_what: str, depth_what: str
) -> list[str]:
    """Keys present in both, natural-sorted; a key in only one of them is an error naming the file."""
    for key in sorted(set(colour) - set(depth), key=_natural_key):
        raise DatasetError(
            f"colour/depth count mismatch ({len(colour)} {colour_what} vs {len(depth)} {depth_what}): "
            f"{colour[key].name} has no matching depth image",
            path=colour[key],
        )
    for key in sorted(set(depth) - set(colour), key=_natural_key):
        raise DatasetError(
            f"colour/depth count mismatch ({len(colour)} {colour_what} vs {len(depth)} {depth_what}): "
            f"{depth[key].name} has no matching colour image",
            path=depth[key],
        )
    return sorted(colour, key=_natural_key)


def _files_by_key(folder: Path, pattern: re.Pattern) -> dict[str, Path]:
    """{key: path} for files whose name fully matches ``pattern`` (group 1 = key); duplicate keys
    (e.g. ``3_rgb.png`` and ``3_rgb.jpg``) are an error."""
    files: dict[str, Path] = {}
    if not folder.is_dir():
        return files
    for path in sorted(folder.iterdir()):
        match = pattern.fullmatch(path.name)
        if match is None or not path.is_file():
            continue
        key = match.group(1)
        if key in files:
            raise DatasetError(f"two files for the same frame: {files[key].name} and {path.name}", path=path)
        files[key] = path
    return files


def _stampless_frames(keys: list[str], colour: dict[str, Path], depth: dict[str, Path]) -> list[_FrameFiles]:
    return [_FrameFiles(i, i / NOMINAL_FPS, colour[k], depth[k]) for i, k in enumerate(keys)]


def _list_7scenes(root: Path, colour_pattern: re.Pattern = _SEVEN_SCENES_COLOUR,
                  colour_what: str = "*.color.png") -> _Layout:
    colour = _files_by_key(root, colour_pattern)
    depth = _files_by_key(root, _SEVEN_SCENES_DEPTH)
    keys = _pair_by_key(colour, depth, colour_what, "*.depth.png")
    frames = _stampless_frames(keys, colour, depth)
    pose_paths = {i: root / f"frame-{key}.pose.txt" for i, key in enumerate(keys)}
    pose_files = {i: path for i, path in pose_paths.items() if path.is_file()}
    if not pose_files:
        return _Layout(frames, depth_invalid_value=_SEVEN_SCENES_INVALID_DEPTH)
    return _Layout(frames, None, _per_frame_file_gt_loader(pose_files), _SEVEN_SCENES_INVALID_DEPTH)


def _list_replica(root: Path) -> _Layout:
    results = root / "results"
    colour = _files_by_key(results, _REPLICA_COLOUR)
    depth = _files_by_key(results, _REPLICA_DEPTH)
    keys = _pair_by_key(colour, depth, "results/frame*", "results/depth*.png")
    frames = _stampless_frames(keys, colour, depth)
    gt_path = root / "traj.txt"
    if gt_path.is_file():
        return _Layout(frames, gt_path, _sequential_gt_loader(gt_path, read_matrix_per_line))
    return _Layout(frames)


def _list_icl(root: Path) -> _Layout:
    colour_folders = _icl_colour_folders(root)
    if len(colour_folders) != 1 or not (root / "depth").is_dir():
        rule = "exactly one of image/ and color/" if len(colour_folders) > 1 else "an image/ or color/ folder"
        raise FormatError(f"format 'icl' needs {rule} plus a depth/ folder", path=root)
    colour_files = _files_with_suffix(colour_folders[0], _COLOUR_SUFFIXES)
    depth_files = _files_with_suffix(root / "depth", _DEPTH_SUFFIXES)
    if len(colour_files) != len(depth_files):
        # Pairing is by sorted position (Redwood names colour and depth with different time stamps),
        # but when names do match, say which frame lacks its partner.
        colour = {p.stem: p for p in colour_files}
        depth = {p.stem: p for p in depth_files}
        if set(colour) < set(depth) or set(depth) < set(colour):
            _pair_by_key(colour, depth, f"in {colour_folders[0].name}/", "in depth/")
        raise DatasetError(
            f"colour/depth count mismatch: {len(colour_files)} images in {colour_folders[0].name}/ "
            f"vs {len(depth_files)} in depth/ (they are paired by sorted name)",
            path=root / "depth",
        )
    frames = [
        _FrameFiles(i, i / NOMINAL_FPS, rgb, depth)
        for i, (rgb, depth) in enumerate(zip(colour_files, depth_files))
    ]
    gt_path = root / "trajectory.log"
    if gt_path.is_file():
        return _Layout(frames, gt_path, _sequential_gt_loader(gt_path, _parse_open3d_log))
    return _Layout(frames)


def _list_folder(root: Path) -> _Layout:
    colour = _files_by_key(root, _FOLDER_COLOUR)
    depth = _files_by_key(root, _FOLDER_DEPTH)
    keys = _pair_by_key(colour, depth, "*_rgb files", "*_depth files")
    return _Layout(_stampless_frames(keys, colour, depth))


def _list_frames(root: Path, fmt: str) -> _Layout:
    if fmt in ("tum", "eth3d"):
        return _list_tum_like(root, fmt)
    listers = {"7scenes": _list_7scenes, "replica": _list_replica, "icl": _list_icl, "folder": _list_folder,
               # 3DMatch: 7-Scenes' layout with JPEG or PNG colour; invalid depth 0 (always) or 65535 (as 7-Scenes)
               "3dmatch": lambda r: _list_7scenes(r, _THREEDMATCH_COLOUR, "*.color.jpg|png")}
    return listers[fmt](root)


# --------------------------------------------------------------------------------------------------
# Calibration
# --------------------------------------------------------------------------------------------------


def _read_eth3d_calibration(path: Path) -> Calibration:
    """ETH3D ``calibration.txt``: ``fx fy cx cy`` on one line; depth scale 5000."""
    lines = list(_content_lines(path, CalibrationError))
    if len(lines) != 1 or len(lines[0][1]) != 4:
        raise CalibrationError("expected one line 'fx fy cx cy'", path=path)
    line_number, fields = lines[0]
    fx, fy, cx, cy = (parse_number(f, path, line_number, "intrinsic", CalibrationError) for f in fields)
    try:
        return Calibration(fx, fy, cx, cy, _ETH3D_DEPTH_SCALE)
    except CalibrationError as error:
        raise CalibrationError(error.rule, path=path) from None


def _read_3dmatch_intrinsics(path: Path) -> Calibration:
    """3DMatch ``camera-intrinsics.txt``: the 3×3 K, row-major (fx 0 cx / 0 fy cy / 0 0 1); depth in mm."""
    rows = list(_content_lines(path, CalibrationError))
    if len(rows) != 3 or any(len(fields) != 3 for _, fields in rows):
        raise CalibrationError("expected a 3x3 intrinsic matrix: 3 lines of 3 numbers", path=path)
    K = np.array([[parse_number(f, path, n, "intrinsic", CalibrationError) for f in fields] for n, fields in rows])
    if not (np.allclose(K[2], [0.0, 0.0, 1.0]) and K[0, 1] == 0.0 and K[1, 0] == 0.0):
        raise CalibrationError("expected an intrinsic matrix 'fx 0 cx / 0 fy cy / 0 0 1' (no skew, last row 0 0 1)",
                               path=path)
    try:
        return Calibration(K[0, 0], K[1, 1], K[0, 2], K[1, 2], _THREEDMATCH_DEPTH_SCALE)
    except CalibrationError as error:
        raise CalibrationError(error.rule, path=path) from None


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


def _tum_calibration(root: Path, stamps: np.ndarray) -> Calibration:
    camera = _freiburg_camera_from_stamps(stamps, root)
    named = re.search(r"freiburg(\d+)", root.resolve().name, re.IGNORECASE)
    if named is not None and int(named.group(1)) != camera:
        raise CalibrationError(
            f"folder name says freiburg{named.group(1)} but the time stamps were recorded by the fr{camera} "
            "camera; pass --calib with a calibration YAML",
            path=root,
        )
    logger.info("%s: TUM fr%d camera identified from the time stamps", root, camera)
    return _TUM_CAMERAS[camera]


def _resolve_calibration(
    root: Path, fmt: str, calib: str | Path | Calibration | None, source_stamps: np.ndarray
) -> tuple[Calibration, str]:
    """(calibration, where it came from) following the precedence in the module docstring."""
    if isinstance(calib, Calibration):
        return calib, "calib argument"
    if calib is not None:
        return load_calibration_yaml(calib), str(calib)
    sequence_yaml = root / "calibration.yaml"
    if sequence_yaml.is_file():
        return load_calibration_yaml(sequence_yaml), str(sequence_yaml)
    if fmt == "eth3d":
        eth3d_file = root / "calibration.txt"
        return _read_eth3d_calibration(eth3d_file), str(eth3d_file)
    if fmt == "3dmatch":
        intrinsics = root / _THREEDMATCH_INTRINSICS
        return _read_3dmatch_intrinsics(intrinsics), str(intrinsics)
    if fmt == "tum":
        return _tum_calibration(root, source_stamps), "known TUM camera (from time stamps)"
    if fmt == "7scenes":
        c = _SEVEN_SCENES_CAMERA
        logger.warning("%s: no calibration given; using 7-Scenes' published depth camera (fx %g, fy %g, cx %g, "
                       "cy %g, depth in mm); pass --calib to use another", root, c.fx, c.fy, c.cx, c.cy)
        return c, "7-Scenes' published depth camera"
    raise CalibrationError(
        f"no calibration for this '{fmt}' sequence: looked for the calib argument (--calib) and "
        f"{sequence_yaml.name} in the sequence folder; write one with keys fx fy cx cy depth_scale "
        "[distortion width height]",
        path=sequence_yaml,
    )


# --------------------------------------------------------------------------------------------------
# Image reading
# --------------------------------------------------------------------------------------------------


def _read_bytes(path: Path) -> bytes:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ImageReadError("image file does not exist", path=path) from None
    except OSError as error:
        raise ImageReadError(f"cannot read image file ({error.strerror})", path=path) from None
    if not data:
        raise ImageReadError("image file is empty", path=path)
    return data


def _decode_image(path: Path, flags: int) -> np.ndarray:
    data = _read_bytes(path)
    # OpenCV decodes a truncated JPEG without error (grey lower part, warning on stderr only), so
    # check that the end-of-image marker is there; trailing zero padding is tolerated.
    if data[:2] == b"\xff\xd8" and not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        raise ImageReadError("corrupt JPEG: no end-of-image marker (truncated file?)", path=path)
    try:
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    except cv2.error:
        image = None
    if image is None:
        raise ImageReadError("corrupt or unsupported image: OpenCV cannot decode it", path=path)
    return image


def _read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 in RGB order (OpenCV decodes BGR)."""
    return cv2.cvtColor(_decode_image(path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _load_depth_array(path: Path) -> np.ndarray:
    if path.suffix.lower() != ".npy":
        return _decode_image(path, cv2.IMREAD_UNCHANGED)
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise ImageReadError("depth file does not exist", path=path) from None
    except (OSError, ValueError) as error:
        raise ImageReadError(f"cannot read .npy depth ({error})", path=path) from None


def _read_depth(path: Path, depth_scale: float, invalid_value: int | None) -> np.ndarray:
    """(H, W) float32 metres, 0 = invalid. Integer files are divided by ``depth_scale``; float files
    are metres already and must be finite and ≥ 0."""
    raw = _load_depth_array(path)
    if raw.ndim != 2:
        raise ImageReadError(f"depth must be a single-channel image, got shape {raw.shape}", path=path)
    if np.issubdtype(raw.dtype, np.floating):
        return _checked_metric_depth(raw, path)
    if raw.dtype == np.uint8 or not np.issubdtype(raw.dtype, np.integer):
        raise ImageReadError(
            f"depth must be 16-bit integer (raw units) or float (metres), got {raw.dtype}", path=path
        )
    if np.issubdtype(raw.dtype, np.signedinteger) and (raw < 0).any():
        raise DepthError(f"{int((raw < 0).sum())} negative depth values; depth must be ≥ 0", path=path)
    depth = raw.astype(np.float32) / np.float32(depth_scale)
    if invalid_value is not None:
        depth[raw == invalid_value] = 0.0
    return depth


def _checked_metric_depth(raw: np.ndarray, path: Path) -> np.ndarray:
    depth = raw.astype(np.float32)
    rule = "float depth must be finite metres ≥ 0, with 0 for invalid"
    for what, bad in (("NaN", np.isnan(depth)), ("infinite", np.isinf(depth)), ("negative", depth < 0)):
        if bad.any():
            raise DepthError(f"{int(bad.sum())} {what} depth values; {rule}", path=path)
    return depth


def _check_frame_sizes(
    files: _FrameFiles, rgb: np.ndarray, depth: np.ndarray, raw_shape: tuple[int, int]
) -> None:
    if rgb.shape[:2] != raw_shape:
        raise ImageReadError(
            f"colour image is {rgb.shape[1]}x{rgb.shape[0]}, but the sequence's first frame is "
            f"{raw_shape[1]}x{raw_shape[0]}; all frames must have one size",
            path=files.rgb,
        )
    if depth.shape != rgb.shape[:2]:
        raise DepthError(
            f"depth image is {depth.shape[1]}x{depth.shape[0]} but its colour image {files.rgb.name} is "
            f"{rgb.shape[1]}x{rgb.shape[0]}; depth must be registered to colour at the same size",
            path=files.depth,
        )


# --------------------------------------------------------------------------------------------------
# Sequence
# --------------------------------------------------------------------------------------------------


class Sequence:
    """A streaming RGB-D sequence at network resolution. Build it with `open_sequence`.

    Attributes:
        path: the sequence folder.
        format: one of `FORMATS`.
        calibration: raw-resolution `Calibration`; ``calibration_source`` says where it came from.
        raw_shape: (H, W) of the source images.
        out_shape: (h, w) of every yielded frame.
        K: (3, 3) float64 intrinsics at ``out_shape``.
        stamps: (N,) float64 seconds of the kept frames (read-only).
        gt_poses: (N, 4, 4) float64 T_WC of the kept frames, NaN matrices where there is none; None
            when the dataset has no GT. Parsed on first use.
        has_gt: ``gt_poses is not None``.
        gt_path: the dataset's GT file (for evaluation tools), or None (no GT, or per-frame files).
    """

    def __init__(
        self,
        root: Path,
        fmt: str,
        layout: _Layout,
        frames: list[_FrameFiles],
        calibration: Calibration,
        calibration_source: str,
        resampler: Resampler,
        colour: ColourCalibration | None = None,
    ):
        self.path = root
        self.colour = colour
        self.format = fmt
        self.calibration = calibration
        self.calibration_source = calibration_source
        self.gt_path = layout.gt_path
        self._layout = layout
        self._frames = frames
        self._resampler = resampler
        self._gt_poses: np.ndarray | None = None
        stamps = np.array([f.stamp for f in frames], dtype=np.float64)
        stamps.flags.writeable = False
        self.stamps = stamps

    @property
    def raw_shape(self) -> tuple[int, int]:
        return self._resampler.raw_shape

    @property
    def out_shape(self) -> tuple[int, int]:
        return self._resampler.out_shape

    @property
    def K(self) -> np.ndarray:
        return self._resampler.K_out

    @property
    def gt_poses(self) -> np.ndarray | None:
        if self._layout.load_gt is None:
            return None
        if self._gt_poses is None:
            poses = self._layout.load_gt(self._frames)
            missing = int(np.isnan(poses).any(axis=(1, 2)).sum())
            if missing:
                logger.info("%s: %d of %d frames have no GT pose", self.path, missing, len(poses))
            poses.flags.writeable = False
            self._gt_poses = poses
        return self._gt_poses

    @property
    def has_gt(self) -> bool:
        return self.gt_poses is not None

    def __len__(self) -> int:
        return len(self._frames)

    def __iter__(self) -> Iterator[Frame]:
        for position in range(len(self)):
            yield self[position]

    def __getitem__(self, position: int) -> Frame:
        """The ``position``-th kept frame (after stride), read from disk now."""
        if not isinstance(position, (int, np.integer)):
            raise TypeError(f"Sequence indices must be integers, not {type(position).__name__}")
        if not -len(self) <= position < len(self):
            raise IndexError(f"frame {position} out of range for a sequence of {len(self)} frames")
        files = self._frames[int(position)]
        rgb = _read_rgb(files.rgb)
        depth = _read_depth(files.depth, self.calibration.depth_scale, self._layout.depth_invalid_value)
        _check_frame_sizes(files, rgb, depth, self.raw_shape)
        if self.colour is not None:  # colour not registered to depth (7-Scenes): resample it into the depth camera
            rgb = register_colour(rgb, depth, self.calibration.K(), self.colour)
        pose = None
        if self.gt_poses is not None and np.isfinite(self.gt_poses[position]).all():
            pose = self.gt_poses[position].copy()
        return Frame(
            index=files.index,
            timestamp=float(files.stamp),
            rgb=self._resampler.rgb(rgb),
            depth=self._resampler.depth(depth),
            K=self.K,
            pose_gt=pose,
            name=files.rgb.name,
        )

    def __repr__(self) -> str:
        h, w = self.out_shape
        return f"Sequence({str(self.path)!r}, format={self.format!r}, frames={len(self)}, out={w}x{h})"


def _validated_sampling(stride: int, max_frames: int | None) -> None:
    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise ConfigError(f"stride must be an integer ≥ 1, got {stride!r}")
    if max_frames is not None and (
        isinstance(max_frames, bool) or not isinstance(max_frames, (int, np.integer)) or max_frames < 1
    ):
        raise ConfigError(f"max_frames must be an integer ≥ 1 or None, got {max_frames!r}")


def _validated_format(fmt: str | None, root: Path) -> str:
    if fmt is None:
        return detect_format(root)
    name = str(fmt).lower()
    if name not in FORMATS:
        raise FormatError(f"unknown dataset format {fmt!r}; valid formats: {', '.join(FORMATS)}")
    return name


def _require_listed_files(frames: list[_FrameFiles], layout: _Layout) -> None:
    where = f" (listed in {layout.listed_in})" if layout.listed_in else ""
    for files in frames:
        for path in (files.rgb, files.depth):
            if not path.is_file():
                raise ImageReadError(f"image file{where} does not exist", path=path)


def open_sequence(
    path: str | Path,
    format: str | None = None,  # noqa: A002 - the CLI flag's name is the contract
    calib: str | Path | Calibration | None = None,
    stride: int = 1,
    max_frames: int | None = None,
    long_side: int = 512,
    multiple: int = 16,
    colour_calib: str | Path | None = None,
) -> Sequence:
    """Open a sequence folder for streaming.

    Args:
        path: the sequence folder.
        format: one of `FORMATS`, or None to detect it from marker files.
        calib: calibration YAML (or a `Calibration`); see the precedence in the module docstring.
        stride: keep every ``stride``-th frame (``Frame.index`` keeps the source position).
        max_frames: keep at most this many frames (after stride).
        long_side, multiple: network resolution, see `pow3rmap.io.preprocess.network_shape`.
        colour_calib: colour camera calibration YAML for datasets whose colour is not registered to
            depth (7-Scenes): each colour image is resampled into the depth camera through the depth
            image before anything else (`pow3rmap.io.registration`); ``calib`` is then the depth camera's.

    Raises:
        ConfigError: stride < 1 or max_frames < 1.
        DatasetError (and subclasses FormatError, TimestampError, ImageReadError, DepthError),
        CalibrationError, TrajectoryError: bad input; each message names the file and the rule.
    """
    _validated_sampling(stride, max_frames)
    root = Path(path)
    if not root.exists():
        raise DatasetError("sequence folder does not exist", path=root)
    if not root.is_dir():
        raise DatasetError("sequence path must be a folder", path=root)
    fmt = _validated_format(format, root)
    layout = _list_frames(root, fmt)
    if not layout.frames:
        raise DatasetError(f"no frames found for format '{fmt}' ({_MARKERS[fmt]})", path=root)
    kept = layout.frames[::stride][:max_frames]
    _require_listed_files(kept, layout)
    calibration, source = _resolve_calibration(root, fmt, calib, np.array([f.stamp for f in layout.frames]))

    # Read the first frame now: a corrupt dataset fails before anything runs, and it fixes the size.
    first = kept[0]
    rgb = _read_rgb(first.rgb)
    depth = _read_depth(first.depth, calibration.depth_scale, layout.depth_invalid_value)
    _check_frame_sizes(first, rgb, depth, rgb.shape[:2])
    height, width = rgb.shape[:2]
    try:
        resampler = Resampler(width, height, calibration, long_side, multiple)
    except CalibrationError as error:
        raise CalibrationError(f"{error.rule} (calibration from {source})", path=first.rgb) from None
    colour = load_colour_calibration(colour_calib) if colour_calib is not None else None
    sequence = Sequence(root, fmt, layout, kept, calibration, source, resampler, colour)
    _ = sequence.gt_poses  # parse GT now too, so that a malformed GT file also fails early
    return sequence
