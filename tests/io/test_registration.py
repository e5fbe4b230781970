"""Colour → depth registration (7-Scenes, paper Sec. IV) on a synthetic scene with a known answer.

A plane 2 m in front of the depth camera carries a smooth colour pattern. The colour camera sits
2.7 cm to the side (the 7-Scenes baseline) with its own focal length and radial distortion; its image
is rendered exactly (OpenCV undistorts each colour pixel to its ray). Registering it through the
depth image must reproduce the pattern as the depth camera sees it.
"""

import cv2
import numpy as np
import pytest

from pow3rmap.errors import CalibrationError
from pow3rmap.io.registration import ColourCalibration, load_colour_calibration, register_colour

H, W, Z = 120, 160, 2.0
K_DEPTH = np.array([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])
K_COLOUR = np.array([[130.0, 0, 81.0], [0, 131.0, 58.0], [0, 0, 1]])
DIST = np.array([0.12, -0.2, 0.0, 0.0, 0.0])
T = np.eye(4)
T[0, 3] = -0.027  # the depth camera's origin in colour coordinates: 2.7 cm baseline


def pattern(X, Y):
    """Smooth colours of the plane point (X, Y) in depth-camera coordinates (uint8 RGB)."""
    return np.stack([128 + 100 * np.sin(6 * X), 128 + 100 * np.cos(5 * Y), 128 + 60 * np.sin(4 * (X + Y))],
                    -1).round().astype(np.uint8)


def render_colour():
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = cv2.undistortPoints(np.stack([u, v], -1).reshape(-1, 1, 2), K_COLOUR, DIST).reshape(H, W, 2)
    Xc, Yc = rays[..., 0] * Z, rays[..., 1] * Z  # the plane is z = 2 in both cameras (pure translation)
    return pattern(Xc - T[0, 3], Yc - T[1, 3])


def test_registration_reproduces_what_the_depth_camera_sees():
    colour = ColourCalibration(K_COLOUR, DIST, T)
    depth = np.full((H, W), Z, np.float32)
    registered = register_colour(render_colour(), depth, K_DEPTH, colour)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    truth = pattern((u - K_DEPTH[0, 2]) / K_DEPTH[0, 0] * Z, (v - K_DEPTH[1, 2]) / K_DEPTH[1, 1] * Z)
    visible = registered.any(-1)
    assert visible.mean() > 0.95  # measured 1.0: the colour view covers the depth view here
    err = np.abs(registered.astype(float) - truth)[visible]
    # Bilinear sampling of a smooth pattern plus uint8 rounding: measured mean 0.17, 99th percentile 1.0
    # grey levels.
    assert err.mean() < 1.0 and np.percentile(err, 99) < 3
    # Unregistered (colour simply taken as if it were the depth camera's) is off by pixels: 19.5 levels.
    naive = np.abs(cv2.resize(render_colour(), (W, H)).astype(float) - truth)[visible]
    assert naive.mean() > 10 * err.mean()


def test_pixels_without_depth_are_black():
    colour = ColourCalibration(K_COLOUR, DIST, T)
    depth = np.full((H, W), Z, np.float32)
    depth[40:60, 50:90] = 0
    registered = register_colour(render_colour(), depth, K_DEPTH, colour)
    assert not registered[40:60, 50:90].any()


def test_colour_calibration_file(tmp_path):
    good = tmp_path / "colour.yaml"
    good.write_text("fx: 130\nfy: 131\ncx: 81\ncy: 58\ndistortion: [0.12, -0.2, 0, 0, 0]\ntranslation: [-0.027, 0, 0]\n")
    c = load_colour_calibration(good)
    assert np.allclose(c.K, K_COLOUR) and np.allclose(c.T_colour_depth, T)
    bad = tmp_path / "bad.yaml"
    bad.write_text("fx: 130\nfy: 131\ncx: 81\ncy: 58\nbaseline: 0.027\n")
    with pytest.raises(CalibrationError, match="baseline") as info:
        load_colour_calibration(bad)
    assert "bad.yaml" in str(info.value)
    skew = tmp_path / "skew.yaml"
    skew.write_text("fx: 1\nfy: 1\ncx: 0\ncy: 0\ntranslation: [0, 0, 0]\nrotation: [1, 0, 0, 0, 1, 0, 0, 0, 2]\n")
    with pytest.raises(CalibrationError, match="rotation"):
        load_colour_calibration(skew)
