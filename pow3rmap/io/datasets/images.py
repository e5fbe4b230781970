"""Reading one frame's colour and depth images from disk (no resampling: see `pow3rmap.io.preprocess`)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pow3rmap.errors import DepthError, ImageReadError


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
    return decode_image_bytes(_read_bytes(path), flags, path)


def decode_image_bytes(data: bytes, flags: int, path: Path, what: str = "") -> np.ndarray:
    """An encoded image (JPEG, PNG, ...) in memory → the array OpenCV decodes with ``flags``; ``path`` and
    ``what`` (e.g. a bag's topic and stamp) name it in the `ImageReadError` raised when it cannot be decoded."""
    where = f"{what}: " if what else ""
    # OpenCV decodes a truncated JPEG without error (grey lower part, warning on stderr only), so
    # check that the end-of-image marker is there; trailing zero padding is tolerated.
    if data[:2] == b"\xff\xd8" and not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        raise ImageReadError(f"{where}corrupt JPEG: no end-of-image marker (truncated file?)", path=path)
    try:
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    except cv2.error:
        image = None
    if image is None:
        raise ImageReadError(f"{where}corrupt or unsupported image: OpenCV cannot decode it", path=path)
    return image


def read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 in RGB order (OpenCV decodes BGR). JPEG or PNG."""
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


def read_depth(path: Path, depth_scale: float, invalid_value: int | None) -> np.ndarray:
    """(H, W) float32 metres, 0 = invalid.

    Integer files (16-bit PNG) are divided by ``depth_scale`` (raw units per metre: 1000 for millimetres,
    5000 for TUM), and pixels equal to ``invalid_value`` (7-Scenes' 65535) become 0; float files (32-bit
    TIFF, EXR, ``.npy``) are metres already and must be finite and ≥ 0.
    """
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
    return integer_depth_metres(raw, depth_scale, invalid_value)


def integer_depth_metres(raw: np.ndarray, depth_scale: float, invalid_value: int | None = None) -> np.ndarray:
    """(H, W) float32 metres of integer sensor depth ``raw`` in units of 1/``depth_scale`` m, in float32 (so a
    frame handed to `pow3rmap.Mapper` as integers is the frame a folder gives); ``invalid_value`` becomes 0."""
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
