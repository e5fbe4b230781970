"""Colour → depth registration for datasets whose colour camera is not registered to depth (7-Scenes).

Paper Sec. IV: 7-Scenes ships Kinect colour and depth unregistered, with only the depth camera's
intrinsics, which puts colour edges 20-40 px away from depth edges. Each colour image is resampled
into the depth camera *through the depth image*: every depth pixel is back-projected with the depth
intrinsics, moved into the colour camera by the colour-depth extrinsic (the baseline), projected
with the colour intrinsics and distortion (OpenCV), and the colour is sampled there (bilinear).
Depth pixels without depth, or that land outside the colour image, get black (0, 0, 0).

Colour calibration file (YAML), raw resolution: ``fx fy cx cy`` of the colour camera, optional
``distortion: [k1, k2, p1, p2, k3]``, ``translation: [tx, ty, tz]`` (metres: the depth camera's
origin in colour-camera coordinates, i.e. the translation of T_colour_depth) and optional
``rotation`` (9 numbers, row-major R of T_colour_depth; identity when absent).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from ..config.presets import resolve_file
from ..errors import CalibrationError

_REQUIRED = ("fx", "fy", "cx", "cy", "translation")
_OPTIONAL = ("distortion", "rotation")


@dataclass(frozen=True)
class ColourCalibration:
    """The colour camera relative to the depth camera.

    Attributes:
        K: (3, 3) float64 colour intrinsics at the raw colour resolution.
        distortion: (n,) float64 OpenCV coefficients (zeros: none).
        T_colour_depth: (4, 4) float64, maps depth-camera points into the colour camera.
    """

    K: np.ndarray
    distortion: np.ndarray
    T_colour_depth: np.ndarray


def load_colour_calibration(path: str | Path) -> ColourCalibration:
    """Read a colour calibration YAML (see the module docstring).

    Raises:
        CalibrationError: unreadable file, unknown or missing key, or a bad value; names the file.
    """
    path = resolve_file(path)  # a file, or a shipped preset's name
    valid = f"valid keys: {', '.join(_REQUIRED)} (required), {', '.join(_OPTIONAL)} (optional)"
    try:
        content = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CalibrationError("colour calibration file does not exist", path=path) from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as error:
        raise CalibrationError(f"cannot read colour calibration ({error})".replace("\n", " "), path=path) from None
    if not isinstance(content, dict):
        raise CalibrationError(f"colour calibration must be a mapping of keys; {valid}", path=path)
    unknown = sorted(str(k) for k in content if k not in _REQUIRED + _OPTIONAL)
    missing = [k for k in _REQUIRED if k not in content]
    if unknown or missing:
        what = f"unknown key(s) {', '.join(map(repr, unknown))}" if unknown else \
            f"missing key(s) {', '.join(map(repr, missing))}"
        raise CalibrationError(f"{what}; {valid}", path=path)
    try:
        fx, fy, cx, cy = (float(content[k]) for k in ("fx", "fy", "cx", "cy"))
        t = np.asarray(content["translation"], dtype=np.float64)
        R = np.asarray(content.get("rotation", np.eye(3).ravel()), dtype=np.float64)
        dist = np.asarray(content.get("distortion") or [0.0] * 5, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError("fx, fy, cx, cy, translation, rotation and distortion must be numbers",
                               path=path) from None
    if t.shape != (3,) or R.size != 9 or dist.ndim != 1 or dist.size not in (4, 5, 8):
        raise CalibrationError("translation needs 3 numbers, rotation 9, distortion 4, 5 or 8", path=path)
    R = R.reshape(3, 3)
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise CalibrationError("rotation must be a proper rotation matrix (row-major)", path=path)
    if not all(np.isfinite(v) for v in (fx, fy, cx, cy)) or fx == 0 or fy == 0:
        raise CalibrationError("fx, fy must be finite and non-zero; cx, cy finite", path=path)
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return ColourCalibration(K, dist, T)


def register_colour(rgb: np.ndarray, depth: np.ndarray, K_depth: np.ndarray, colour: ColourCalibration) -> np.ndarray:
    """The colour image resampled into the depth camera through the depth image.

    Args:
        rgb: (Hc, Wc, 3) uint8 colour image (raw, as recorded).
        depth: (H, W) float32 metres in the depth camera (0 = no depth).
        K_depth: (3, 3) depth intrinsics at (H, W).
        colour: the colour camera (intrinsics, distortion, extrinsic).

    Returns:
        (H, W, 3) uint8: for each depth pixel the colour seen there; black where there is no depth or
        the point falls outside the colour image.
    """
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z = depth.astype(np.float64)
    points = np.stack([(u - K_depth[0, 2]) / K_depth[0, 0] * z, (v - K_depth[1, 2]) / K_depth[1, 1] * z, z], -1)
    R, t = colour.T_colour_depth[:3, :3], colour.T_colour_depth[:3, 3]
    in_colour = points.reshape(-1, 3) @ R.T + t
    has_depth = (z.reshape(-1) > 0) & (in_colour[:, 2] > 1e-6)
    safe = np.where(has_depth[:, None], in_colour, [0.0, 0.0, 1.0])  # no division by zero for holes
    uv, _ = cv2.projectPoints(safe, np.zeros(3), np.zeros(3), colour.K, colour.distortion)
    uv = uv.reshape(H, W, 2).astype(np.float32)
    Hc, Wc = rgb.shape[:2]
    inside = has_depth.reshape(H, W) & (uv[..., 0] >= 0) & (uv[..., 0] <= Wc - 1) & (uv[..., 1] >= 0) \
        & (uv[..., 1] <= Hc - 1)
    out = cv2.remap(rgb, uv[..., 0], uv[..., 1], interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=(0, 0, 0))
    out[~inside] = 0
    return out
