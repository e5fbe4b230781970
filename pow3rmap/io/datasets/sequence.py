"""`open_sequence` and `Sequence`: a sequence folder of any registered format as a stream of `Frame`s.

Images are read when a frame is asked for (never preloaded); only the file lists, time stamps and the
ground-truth text files are parsed up front. `open_sequence` reads the FIRST frame eagerly so that a
broken dataset fails before any processing starts.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from pow3rmap.errors import CalibrationError, ConfigError, DatasetError, DepthError, ImageReadError
from pow3rmap.frames import Frame, FrameRead
from pow3rmap.io.preprocess import Calibration, ResampledFrames, Resampler
from pow3rmap.io.registration import ColourCalibration, load_colour_calibration, register_colour

from .calibration import resolve_calibration
from .groundtruth import GroundTruth
from .images import read_depth, read_rgb
from .listing import FrameFiles, Layout
from .registry import DatasetFormat, detect_format, get_format

logger = logging.getLogger(__name__)


class Sequence(ResampledFrames):
    """A streaming RGB-D sequence at network resolution. Build it with `open_sequence`.

    Attributes:
        path: the sequence folder.
        format: the name of its registered format (one of `FORMATS` for the built-in ones).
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
        layout: Layout,
        frames: list[FrameFiles],
        calibration: Calibration,
        calibration_source: str,
        resampler: Resampler,
        colour: ColourCalibration | None = None,
        ground_truth: GroundTruth | None = None,
    ):
        self.path = root
        self.colour = colour
        self.format = fmt
        self.calibration = calibration
        self.calibration_source = calibration_source
        self.gt_path = ground_truth.path if ground_truth is not None else None
        self._layout = layout
        self._ground_truth = ground_truth
        self._frames = frames
        self._resampler = resampler
        self._gt_poses: np.ndarray | None = None
        stamps = np.array([f.stamp for f in frames], dtype=np.float64)
        stamps.flags.writeable = False
        self.stamps = stamps

    @property
    def gt_poses(self) -> np.ndarray | None:
        if self._ground_truth is None:
            return None
        if self._gt_poses is None:
            poses = self._ground_truth.load(self._frames)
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

    #: Files on disk, read at the tracker's pace (a camera is ``live``: it produces frames at its own rate).
    live = False

    def reads(self) -> Iterator[FrameRead]:
        """Every kept frame in order, as `FrameRead` items: a frame that cannot be read (an unreadable image,
        invalid depth) is an item with its error, so a run skips it and goes on."""
        for position in range(len(self)):
            try:
                yield FrameRead(position, self[position])
            except (ImageReadError, DepthError) as exc:
                yield FrameRead(position, None, exc)

    def close(self) -> None:
        """Nothing to release (files are opened per frame); sources that hold a device or a file do."""

    def raw_images(self, position: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``position``-th kept frame's images at the raw resolution, as `calibration` describes them (not
        undistorted, not resized): (H, W, 3) uint8 RGB registered to depth, (H, W) float32 metres (0 = invalid)."""
        if not isinstance(position, (int, np.integer)):
            raise TypeError(f"Sequence indices must be integers, not {type(position).__name__}")
        if not -len(self) <= position < len(self):
            raise IndexError(f"frame {position} out of range for a sequence of {len(self)} frames")
        files = self._frames[int(position)]
        rgb = read_rgb(files.rgb)
        depth = read_depth(files.depth, self.calibration.depth_scale, self._layout.depth_invalid_value)
        _check_frame_sizes(files, rgb, depth, self.raw_shape)
        if self.colour is not None:  # colour not registered to depth (7-Scenes): resample it into the depth camera
            rgb = register_colour(rgb, depth, self.calibration.K(), self.colour)
        return rgb, depth

    def __getitem__(self, position: int) -> Frame:
        """The ``position``-th kept frame (after stride), read from disk now."""
        rgb, depth = self.raw_images(position)
        files = self._frames[int(position)]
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


def _check_frame_sizes(files: FrameFiles, rgb: np.ndarray, depth: np.ndarray, raw_shape: tuple[int, int]) -> None:
    """Every frame has the first frame's (H, W), and depth is registered to colour at that size."""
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


def validated_sampling(stride: int, max_frames: int | None) -> None:
    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise ConfigError(f"stride must be an integer ≥ 1, got {stride!r}")
    if max_frames is not None and (
        isinstance(max_frames, bool) or not isinstance(max_frames, (int, np.integer)) or max_frames < 1
    ):
        raise ConfigError(f"max_frames must be an integer ≥ 1 or None, got {max_frames!r}")


def _require_listed_files(frames: list[FrameFiles], layout: Layout) -> None:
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
        format: a registered format's name (`FORMATS`, any case), or None to detect it from marker files.
        calib: calibration YAML (or a `Calibration`); see `pow3rmap.io.datasets.calibration` for the precedence.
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
    validated_sampling(stride, max_frames)
    root = Path(path)
    if not root.exists():
        raise DatasetError("sequence folder does not exist", path=root)
    if not root.is_dir():
        raise DatasetError("sequence path must be a folder", path=root)
    fmt: DatasetFormat = get_format(detect_format(root) if format is None else format)
    layout = fmt.list_frames(root)
    if not layout.frames:
        raise DatasetError(f"no frames found for format '{fmt.name}' ({fmt.markers})", path=root)
    kept = layout.frames[::stride][:max_frames]
    _require_listed_files(kept, layout)
    calibration, source = resolve_calibration(root, fmt, calib, np.array([f.stamp for f in layout.frames]))

    # Read the first frame now: a corrupt dataset fails before anything runs, and it fixes the size.
    first = kept[0]
    rgb = read_rgb(first.rgb)
    depth = read_depth(first.depth, calibration.depth_scale, layout.depth_invalid_value)
    _check_frame_sizes(first, rgb, depth, rgb.shape[:2])
    height, width = rgb.shape[:2]
    try:
        resampler = Resampler(width, height, calibration, long_side, multiple)
    except CalibrationError as error:
        raise CalibrationError(f"{error.rule} (calibration from {source})", path=first.rgb) from None
    colour = load_colour_calibration(colour_calib) if colour_calib is not None else None
    ground_truth = fmt.ground_truth(root, layout.frames)
    sequence = Sequence(root, fmt.name, layout, kept, calibration, source, resampler, colour, ground_truth)
    _ = sequence.gt_poses  # parse GT now too, so that a malformed GT file also fails early
    return sequence
