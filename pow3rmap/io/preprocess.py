"""Image preprocessing: raw camera images → network resolution, with intrinsics kept exact.

Pipeline, built once per sequence by `Resampler` and applied identically to colour and depth so that
they stay pixel-aligned:

1. undistort (only when the calibration has a non-zero distortion vector),
2. resize so that the long side is ``long_side`` (512) pixels,
3. centre-crop each side down to a multiple of ``multiple`` (16, the network's patch size).

Pixel convention (see `pow3rmap.geometry`): pixel centres sit at integer coordinates. A resize by a
factor ``s`` therefore maps ``u' = (u + 0.5)·s − 0.5``, so ``fx' = s·fx`` and
``cx' = s·(cx + 0.5) − 0.5``; a crop subtracts its offset from ``cx, cy``. (The reference
implementation dropped the half-pixel term; see docs/design.md §Known upstream bugs.)
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
import yaml

from pow3rmap.config.frontend import SENSOR_NOISE_MODELS
from pow3rmap.config.presets import resolve_file
from pow3rmap.errors import CalibrationError, ConfigError, DepthError, ImageReadError

logger = logging.getLogger(__name__)

#: Distortion-vector lengths OpenCV accepts (k1 k2 p1 p2 [k3 [k4 k5 k6 [s1..s4 [τx τy]]]]).
_OPENCV_DISTORTION_LENGTHS = (4, 5, 8, 12, 14)

_REQUIRED_YAML_KEYS = ("fx", "fy", "cx", "cy", "depth_scale")
_OPTIONAL_YAML_KEYS = ("distortion", "width", "height", "depth_noise")


# --------------------------------------------------------------------------------------------------
# Calibration
# --------------------------------------------------------------------------------------------------


def _is_real_number(value: Any) -> bool:
    # bool is an int subclass; `fx: true` in a YAML file is a mistake, not 1 pixel.
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


@dataclass(frozen=True)
class Calibration:
    """Pinhole camera (+ optional OpenCV distortion) at the RAW image resolution.

    Attributes:
        fx, fy: focal lengths in pixels. Either may be negative (ICL-NUIM kt0 uses fy = −480 with its
            published poses); only 0 and non-finite values are rejected.
        cx, cy: principal point in pixels, integer-pixel-centre convention.
        depth_scale: raw depth units per metre (5000 TUM/ICL-NUIM, 1000 Redwood/7-Scenes,
            6553.5 Replica). Float depth files are already in metres and ignore it.
        distortion: OpenCV coefficients ``(k1, k2, p1, p2[, k3, ...])`` or None. All zeros is
            treated as no distortion.
        width, height: optional raw image size the calibration belongs to; checked when given.
        depth_noise: optional name of the depth sensor's noise model (`pow3rmap.geometry.depth_noise`), which
            ``depth_noise.model: auto`` takes; None = not stated.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: float
    distortion: tuple[float, ...] | None = None
    width: int | None = None
    height: int | None = None
    depth_noise: str | None = None

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy", "depth_scale"):
            value = getattr(self, name)
            if not _is_real_number(value) or not math.isfinite(value):
                raise CalibrationError(f"calibration '{name}' must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.fx == 0.0 or self.fy == 0.0:
            raise CalibrationError(f"focal lengths must be non-zero, got fx={self.fx}, fy={self.fy}")
        if self.depth_scale <= 0.0:
            raise CalibrationError(
                f"'depth_scale' (raw depth units per metre) must be > 0, got {self.depth_scale}"
            )
        object.__setattr__(self, "distortion", self._validated_distortion(self.distortion))
        if self.has_distortion and (self.fx < 0 or self.fy < 0):
            # OpenCV's optimal new camera matrix always has positive focal lengths, so undistorting
            # with a negative one would silently flip the image. No dataset needs both.
            raise CalibrationError(
                "a negative focal length cannot be combined with a non-zero distortion vector"
            )
        for name in ("width", "height"):
            value = getattr(self, name)
            if value is None:
                continue
            if not _is_real_number(value) or float(value) != int(value) or int(value) < 1:
                raise CalibrationError(f"calibration '{name}' must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.depth_noise is not None and self.depth_noise not in SENSOR_NOISE_MODELS:
            raise CalibrationError(f"'depth_noise' must be one of {', '.join(SENSOR_NOISE_MODELS)}, "
                                   f"got {self.depth_noise!r}")

    @staticmethod
    def _validated_distortion(distortion: Any) -> tuple[float, ...] | None:
        if distortion is None:
            return None
        if isinstance(distortion, (str, bytes)) or not hasattr(distortion, "__len__"):
            raise CalibrationError(f"'distortion' must be a list of numbers, got {distortion!r}")
        coefficients = tuple(distortion)
        if len(coefficients) not in _OPENCV_DISTORTION_LENGTHS:
            raise CalibrationError(
                f"'distortion' must have {', '.join(map(str, _OPENCV_DISTORTION_LENGTHS))} "
                f"coefficients (OpenCV order k1 k2 p1 p2 k3 ...), got {len(coefficients)}"
            )
        if not all(_is_real_number(c) and math.isfinite(c) for c in coefficients):
            raise CalibrationError(f"'distortion' coefficients must be finite numbers, got {coefficients!r}")
        return tuple(float(c) for c in coefficients)

    @property
    def has_distortion(self) -> bool:
        """True when a distortion vector with at least one non-zero coefficient is set."""
        return self.distortion is not None and any(c != 0.0 for c in self.distortion)

    def K(self) -> np.ndarray:
        """(3, 3) float64 pinhole matrix at the raw resolution."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )


def load_calibration_yaml(path: str | Path) -> Calibration:
    """Read a calibration YAML file.

    Required keys: ``fx fy cx cy depth_scale``; optional: ``distortion: [k1, k2, p1, p2, k3]``,
    ``width``, ``height``, ``depth_noise`` (the sensor's noise model).
    Any other key is an error (a typo such as ``depth_scal`` must not fall back
    to a default silently).

    Raises:
        CalibrationError: unreadable file, not a mapping, unknown/missing key or bad value; the
            message names the file, the key and the valid keys.
    """
    path = resolve_file(path)  # a file, or a shipped preset's name (calib/replica)
    valid = (
        f"valid keys: {', '.join(_REQUIRED_YAML_KEYS)} (required), "
        f"{', '.join(_OPTIONAL_YAML_KEYS)} (optional)"
    )
    try:
        content = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CalibrationError("calibration file does not exist", path=path) from None
    except (OSError, UnicodeDecodeError) as error:
        raise CalibrationError(f"cannot read calibration file ({error})", path=path) from None
    except yaml.YAMLError as error:
        raise CalibrationError(f"not valid YAML ({error})".replace("\n", " "), path=path) from None
    if not isinstance(content, dict):
        raise CalibrationError(f"calibration YAML must be a mapping of keys; {valid}", path=path)
    unknown = sorted(str(k) for k in content if k not in _REQUIRED_YAML_KEYS + _OPTIONAL_YAML_KEYS)
    if unknown:
        raise CalibrationError(f"unknown key(s) {', '.join(map(repr, unknown))}; {valid}", path=path)
    missing = [k for k in _REQUIRED_YAML_KEYS if k not in content]
    if missing:
        raise CalibrationError(f"missing key(s) {', '.join(map(repr, missing))}; {valid}", path=path)
    try:
        return Calibration(**content)
    except CalibrationError as error:
        raise CalibrationError(error.rule, path=path) from None


# --------------------------------------------------------------------------------------------------
# Network resolution
# --------------------------------------------------------------------------------------------------


class NetworkShape(NamedTuple):
    """Result of `network_shape`: ``resized = (W_r, H_r)``; ``crop = (x0, y0, x1, y1)`` in the resized
    image, half-open, so the output is ``resized_image[y0:y1, x0:x1]`` of size ``(x1-x0) × (y1-y0)``."""

    resized: tuple[int, int]
    crop: tuple[int, int, int, int]

    @property
    def out_size(self) -> tuple[int, int]:
        """(w, h) of the cropped output."""
        x0, y0, x1, y1 = self.crop
        return x1 - x0, y1 - y0


def _round_half_up(x: float) -> int:
    # Python's round() rounds half to even; a size should not depend on parity.
    return int(math.floor(x + 0.5))


def network_shape(W: int, H: int, long_side: int = 512, multiple: int = 16) -> NetworkShape:
    """Resize (W, H) so that its long side is ``long_side`` (short side rounded), then centre-crop
    each side down to a multiple of ``multiple``.

    Examples: 640×480 → resized 512×384, crop (0, 0, 512, 384); 1200×680 → resized 512×290,
    crop (0, 1, 512, 289) → 512×288.

    Raises:
        ConfigError: non-positive sizes, ``multiple`` < 1, ``long_side`` not a multiple of
            ``multiple``, or a short side that would be cropped to nothing.
    """
    if W < 1 or H < 1:
        raise ConfigError(f"image size must be positive, got {W}x{H}")
    if multiple < 1 or long_side < multiple or long_side % multiple != 0:
        raise ConfigError(
            f"long_side ({long_side}) must be a positive multiple of multiple ({multiple})"
        )
    scale = long_side / max(W, H)
    resized_w = long_side if W >= H else _round_half_up(W * scale)
    resized_h = long_side if H > W else _round_half_up(H * scale)
    out_w = resized_w // multiple * multiple
    out_h = resized_h // multiple * multiple
    if out_w == 0 or out_h == 0:
        raise ConfigError(
            f"image {W}x{H} resized to {resized_w}x{resized_h} has a side shorter than {multiple} px"
        )
    x0 = (resized_w - out_w) // 2
    y0 = (resized_h - out_h) // 2
    return NetworkShape((resized_w, resized_h), (x0, y0, x0 + out_w, y0 + out_h))


# --------------------------------------------------------------------------------------------------
# Resampler
# --------------------------------------------------------------------------------------------------


def _scale_intrinsics(K: np.ndarray, s_x: float, s_y: float) -> np.ndarray:
    """Intrinsics after resizing by (s_x, s_y) with integer pixel centres: u' = (u + 0.5)·s − 0.5."""
    K_scaled = K.copy()
    K_scaled[0, 0] *= s_x
    K_scaled[1, 1] *= s_y
    K_scaled[0, 2] = s_x * (K[0, 2] + 0.5) - 0.5
    K_scaled[1, 2] = s_y * (K[1, 2] + 0.5) - 0.5
    return K_scaled


class Resampler:
    """Undistort + resize + centre-crop, precomputed once per sequence.

    Args:
        width, height: raw image size (W, H).
        calibration: raw-resolution intrinsics (+ distortion).
        long_side, multiple: see `network_shape`.

    Attributes:
        out_shape: (h, w) of every output image.
        K_out: (3, 3) float64 intrinsics at (h, w).
        K_undistorted: (3, 3) float64 intrinsics of the undistorted image at the raw size
            (equals ``calibration.K()`` without distortion).
    """

    def __init__(
        self, width: int, height: int, calibration: Calibration, long_side: int = 512, multiple: int = 16
    ):
        width_differs = calibration.width is not None and calibration.width != width
        height_differs = calibration.height is not None and calibration.height != height
        if width_differs or height_differs:
            raise CalibrationError(
                f"calibration is for {calibration.width}x{calibration.height} images, "
                f"but the images are {width}x{height}"
            )
        self.raw_shape = (int(height), int(width))
        self.calibration = calibration
        self.geometry = network_shape(width, height, long_side, multiple)
        self._undistort_maps: tuple[np.ndarray, np.ndarray] | None = None
        self.K_undistorted = calibration.K()
        if calibration.has_distortion:
            self._undistort_maps, self.K_undistorted = self._undistortion(width, height, calibration)

        resized_w, resized_h = self.geometry.resized
        x0, y0, _, _ = self.geometry.crop
        # The exact ratio of integer sizes, not long_side / max(W, H): the short side was rounded.
        K_out = _scale_intrinsics(self.K_undistorted, resized_w / width, resized_h / height)
        K_out[0, 2] -= x0
        K_out[1, 2] -= y0
        self._K_out = K_out
        w, h = self.geometry.out_size
        self._out_shape = (h, w)

    @staticmethod
    def _undistortion(width: int, height: int, calibration: Calibration):
        K = calibration.K()
        distortion = np.asarray(calibration.distortion, dtype=np.float64)
        # alpha=0: zoom in until every output pixel maps inside the raw image, so no black border
        # reaches the network (it would read as content) and depth gets no fake invalid frame; the
        # price is a few per cent of field of view at the edges. centerPrincipalPoint=False keeps the
        # principal point where the lens has it, not re-warped to the centre (docs/design.md §Known upstream bugs).
        K_new, _ = cv2.getOptimalNewCameraMatrix(
            K, distortion, (width, height), 0.0, (width, height), centerPrincipalPoint=False
        )
        # Float maps (CV_32FC1), not fixed-point: nearest-neighbour depth lookup then rounds the exact
        # source coordinate instead of a 1/32-pixel quantised one.
        map_x, map_y = cv2.initUndistortRectifyMap(
            K, distortion, None, K_new, (width, height), cv2.CV_32FC1
        )
        return (map_x, map_y), np.asarray(K_new, dtype=np.float64)

    @property
    def out_shape(self) -> tuple[int, int]:
        """(h, w) of the network-resolution images."""
        return self._out_shape

    @property
    def K_out(self) -> np.ndarray:
        """(3, 3) float64 intrinsics at `out_shape` (a copy; callers may modify it)."""
        return self._K_out.copy()

    def _check_input(self, image: np.ndarray, channels: int | None, error: type) -> None:
        expected = self.raw_shape if channels is None else (*self.raw_shape, channels)
        if image.shape != expected:
            raise error(f"expected an image of shape {expected}, got {image.shape}")

    def _crop(self, image: np.ndarray) -> np.ndarray:
        x0, y0, x1, y1 = self.geometry.crop
        return np.ascontiguousarray(image[y0:y1, x0:x1])

    def rgb(self, image: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 → (h, w, 3) uint8.

        Bilinear for undistortion (sub-pixel resampling of a smooth signal); INTER_AREA for the
        downscale, because it averages every source pixel inside the output pixel's footprint whereas
        bilinear only looks at the 2×2 nearest ones and aliases fine texture (e.g. 1200 → 512).
        """
        self._check_input(image, 3, ImageReadError)
        if image.dtype != np.uint8:
            raise ImageReadError(f"expected a uint8 colour image, got {image.dtype}")
        if self._undistort_maps is not None:
            image = cv2.remap(image, *self._undistort_maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        resized_w, resized_h = self.geometry.resized
        if (resized_h, resized_w) != self.raw_shape:
            downscale = resized_w < self.raw_shape[1]
            interpolation = cv2.INTER_AREA if downscale else cv2.INTER_LINEAR
            image = cv2.resize(image, (resized_w, resized_h), interpolation=interpolation)
        return self._crop(image)

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """(H, W) float32 metres (0 = invalid) → (h, w) float32 metres.

        Nearest neighbour everywhere: interpolating depth would invent surfaces between a foreground
        and a background edge and smear holes (0) into valid values. INTER_NEAREST_EXACT (not
        INTER_NEAREST) for the resize, because it picks the source pixel whose centre is nearest to
        the output pixel centre, matching the ``(u + 0.5)·s − 0.5`` model used for `K_out`.
        """
        self._check_input(depth, None, DepthError)
        depth = depth.astype(np.float32, copy=False)
        if self._undistort_maps is not None:
            depth = cv2.remap(
                depth, *self._undistort_maps, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0
            )
        resized_w, resized_h = self.geometry.resized
        if (resized_h, resized_w) != self.raw_shape:
            depth = cv2.resize(depth, (resized_w, resized_h), interpolation=cv2.INTER_NEAREST_EXACT)
        return self._crop(depth)


class ResampledFrames:
    """``raw_shape``, ``out_shape`` and ``K`` of a stream whose frames go through ``self._resampler`` (a
    `Resampler`): the folder `Sequence` and the recording sources share them."""

    _resampler: Resampler

    @property
    def raw_shape(self) -> tuple[int, int]:
        """(H, W) of the source images."""
        return self._resampler.raw_shape

    @property
    def out_shape(self) -> tuple[int, int]:
        """(h, w) of every frame, at network resolution."""
        return self._resampler.out_shape

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsics at ``out_shape``."""
        return self._resampler.K_out
