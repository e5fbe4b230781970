"""Tests for pow3rmap.io.preprocess: calibration files, network shape, resampling and intrinsics."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from pow3rmap.errors import CalibrationError, ConfigError, DepthError, ImageReadError, Pow3rmapError
from pow3rmap.io.preprocess import Calibration, Resampler, load_calibration_yaml, network_shape

TUM_FR1_DISTORTION = (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)


def _pinhole(fx=525.0, fy=525.0, cx=319.5, cy=239.5, depth_scale=1000.0, **kwargs) -> Calibration:
    return Calibration(fx, fy, cx, cy, depth_scale, **kwargs)


def _raw_position_of_output_centres(resampler: Resampler, axis: int) -> np.ndarray:
    """Raw-image coordinate (column for axis 0, row for axis 1) of every output pixel centre, as
    predicted by K_out (no distortion): u_raw = (u' − cx') / fx' · fx + cx."""
    K_raw, K_out = resampler.calibration.K(), resampler.K_out
    h, w = resampler.out_shape
    out = np.arange(w if axis == 0 else h, dtype=np.float64)
    return (out - K_out[axis, 2]) / K_out[axis, axis] * K_raw[axis, axis] + K_raw[axis, 2]


# ------------------------------------------------------------------------------------------------
# network_shape
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("size", "resized", "crop"),
    [
        ((640, 480), (512, 384), (0, 0, 512, 384)),
        ((1200, 680), (512, 290), (0, 1, 512, 289)),  # Replica: 290 → 288, one row off each side
        ((480, 640), (384, 512), (0, 0, 384, 512)),  # portrait
        ((739, 458), (512, 317), (0, 6, 512, 310)),  # ETH3D-like: 317.3 → 317 → 304
        ((100, 100), (512, 512), (0, 0, 512, 512)),  # upscaling is allowed
    ],
)
def test_network_shape_resizes_long_side_and_centre_crops(size, resized, crop):
    shape = network_shape(*size)
    assert shape.resized == resized
    assert shape.crop == crop
    w, h = shape.out_size
    assert w % 16 == 0 and h % 16 == 0 and max(w, h) == 512


def test_network_shape_rejects_bad_arguments():
    with pytest.raises(ConfigError, match="multiple"):
        network_shape(640, 480, long_side=500, multiple=16)
    with pytest.raises(ConfigError, match="shorter than 16"):
        network_shape(2000, 10)
    with pytest.raises(ConfigError, match="positive"):
        network_shape(0, 480)


# ------------------------------------------------------------------------------------------------
# Calibration and its YAML file
# ------------------------------------------------------------------------------------------------


def test_calibration_K_and_negative_fy_allowed():
    calibration = Calibration(481.2, -480.0, 319.5, 239.5, 5000)
    np.testing.assert_array_equal(calibration.K(), [[481.2, 0, 319.5], [0, -480.0, 239.5], [0, 0, 1]])
    assert calibration.K().dtype == np.float64
    assert not calibration.has_distortion


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"fy": 0.0}, "non-zero"),
        ({"fx": math.nan}, "finite"),
        ({"cx": math.inf}, "finite"),
        ({"depth_scale": 0.0}, "depth_scale"),
        ({"distortion": (0.1, 0.2, 0.3)}, "coefficients"),
        ({"distortion": (0.1, math.nan, 0, 0)}, "finite"),
        ({"fy": -480.0, "distortion": TUM_FR1_DISTORTION}, "negative focal"),
        ({"width": 0}, "positive integer"),
    ],
)
def test_calibration_rejects_invalid_values(kwargs, message):
    with pytest.raises(CalibrationError, match=message):
        _pinhole(**kwargs)


def test_all_zero_distortion_is_no_distortion():
    assert not _pinhole(distortion=(0, 0, 0, 0, 0)).has_distortion
    assert _pinhole(distortion=TUM_FR1_DISTORTION).has_distortion


def test_load_calibration_yaml_reads_all_keys(tmp_path):
    path = tmp_path / "cam.yaml"
    path.write_text(
        "fx: 517.3\nfy: 516.5\ncx: 318.6\ncy: 255.3\ndepth_scale: 5000\n"
        "distortion: [0.2624, -0.9531, -0.0054, 0.0026, 1.1633]\nwidth: 640\nheight: 480\n"
    )
    calibration = load_calibration_yaml(path)
    assert calibration == Calibration(517.3, 516.5, 318.6, 255.3, 5000.0, TUM_FR1_DISTORTION, 640, 480)
    assert isinstance(calibration.distortion, tuple)


@pytest.mark.parametrize(
    ("text", "expected_in_message"),
    [
        ("fx: 1\nfy: 1\ncx: 1\ncy: 1\ndepth_scale: 1\ndepth_scal: 5000\n", ["'depth_scal'", "valid keys", "depth_scale"]),
        ("fx: 1\nfy: 1\ncx: 1\ncy: 1\n", ["missing", "'depth_scale'", "valid keys"]),
        ("- 1\n- 2\n", ["mapping"]),
        ("fx: [1, 2\n", ["YAML"]),
        ("fx: true\nfy: 1\ncx: 1\ncy: 1\ndepth_scale: 1\n", ["'fx'", "finite number"]),
        ("fx: 1\nfy: 0\ncx: 1\ncy: 1\ndepth_scale: 1\n", ["non-zero"]),
    ],
)
def test_load_calibration_yaml_errors_name_file_key_and_rule(tmp_path, text, expected_in_message):
    path = tmp_path / "bad_calib.yaml"
    path.write_text(text)
    with pytest.raises(CalibrationError) as info:
        load_calibration_yaml(path)
    assert info.value.path == path
    assert "bad_calib.yaml" in str(info.value)
    for fragment in expected_in_message:
        assert fragment in str(info.value)


def test_load_calibration_yaml_missing_file(tmp_path):
    with pytest.raises(CalibrationError, match="does not exist") as info:
        load_calibration_yaml(tmp_path / "nope.yaml")
    assert "nope.yaml" in str(info.value)
    assert isinstance(info.value, Pow3rmapError)


# ------------------------------------------------------------------------------------------------
# Resampler: intrinsics
# ------------------------------------------------------------------------------------------------


def test_K_out_640x480_with_half_pixel_offset():
    resampler = Resampler(640, 480, _pinhole(cx=320.0, cy=240.0))
    assert resampler.out_shape == (384, 512)
    K = resampler.K_out
    assert K.dtype == np.float64 and K.shape == (3, 3)
    # s = 0.8: fx' = 420, cx' = 0.8·(320 + 0.5) − 0.5 = 255.9, cy' = 0.8·240.5 − 0.5 = 191.9
    np.testing.assert_allclose(K, [[420.0, 0, 255.9], [0, 420.0, 191.9], [0, 0, 1]], atol=1e-12)
    # The centre of a 640×480 image (319.5, 239.5) maps to the centre of 512×384 (255.5, 191.5).
    np.testing.assert_allclose(Resampler(640, 480, _pinhole()).K_out[:2, 2], [255.5, 191.5], atol=1e-12)


def test_K_out_replica_uses_exact_ratio_and_subtracts_crop():
    resampler = Resampler(1200, 680, _pinhole(600.0, 600.0, 599.5, 339.5, 6553.5))
    assert resampler.out_shape == (288, 512)
    s_x, s_y = 512 / 1200, 290 / 680  # not 512/1200 for y: the short side was rounded to 290
    K = resampler.K_out
    np.testing.assert_allclose(K[0, 0], s_x * 600.0)
    np.testing.assert_allclose(K[1, 1], s_y * 600.0)
    np.testing.assert_allclose(K[0, 2], s_x * 600.0 - 0.5)
    np.testing.assert_allclose(K[1, 2], s_y * 340.0 - 0.5 - 1.0)  # crop offset y0 = 1
    np.testing.assert_allclose(K[:2, 2], [255.5, 143.5], atol=1e-9)  # still the image centre


def test_K_out_keeps_negative_fy():
    K = Resampler(640, 480, Calibration(481.2, -480.0, 319.5, 239.5, 5000)).K_out
    np.testing.assert_allclose([K[0, 0], K[1, 1], K[1, 2]], [0.8 * 481.2, -384.0, 191.5])


def test_K_out_is_a_copy():
    resampler = Resampler(640, 480, _pinhole())
    resampler.K_out[0, 0] = -1
    assert resampler.K_out[0, 0] == 420.0


@pytest.mark.parametrize(("width", "height"), [(640, 480), (1200, 680), (320, 240)])
def test_nearest_depth_samples_match_K_out(width, height):
    """Each output depth pixel must come from the raw pixel nearest to the raw position K_out assigns
    to that output pixel centre: this ties the resize convention to the intrinsics update."""
    resampler = Resampler(width, height, _pinhole(500.0, 500.0, (width - 1) / 2 + 3.0, (height - 1) / 2 - 2.0))
    columns = np.broadcast_to(np.arange(width, dtype=np.float32), (height, width)).copy()
    rows = np.broadcast_to(np.arange(height, dtype=np.float32)[:, None], (height, width)).copy()
    sampled_columns = resampler.depth(columns)[0]
    sampled_rows = resampler.depth(rows)[:, 0]
    assert np.abs(sampled_columns - _raw_position_of_output_centres(resampler, 0)).max() <= 0.5 + 1e-6
    assert np.abs(sampled_rows - _raw_position_of_output_centres(resampler, 1)).max() <= 0.5 + 1e-6


def test_colour_resize_is_centre_consistent_with_K_out():
    """INTER_AREA of a linear ramp equals the ramp at the output pixel's raw position from K_out."""
    width, height = 1200, 680
    resampler = Resampler(width, height, _pinhole(600.0, 600.0, 599.5, 339.5, 6553.5))
    ramp = (np.arange(width) * (250.0 / width)).astype(np.float64)
    image = np.repeat(np.round(ramp).astype(np.uint8)[None, :, None], height, axis=0).repeat(3, axis=2)
    out = resampler.rgb(image)
    assert out.shape == (288, 512, 3) and out.dtype == np.uint8
    expected = _raw_position_of_output_centres(resampler, 0) * (250.0 / width)
    interior = slice(2, -2)  # the box filter is clipped at the image border
    assert np.abs(out[100, interior, 0].astype(float) - expected[interior]).max() <= 1.0


# ------------------------------------------------------------------------------------------------
# Resampler: depth and undistortion
# ------------------------------------------------------------------------------------------------


def test_depth_resampling_invents_no_values_and_keeps_holes():
    rng = np.random.default_rng(0)
    depth = rng.choice(np.array([0.0, 1.0, 3.0], dtype=np.float32), size=(480, 640))
    for calibration in (_pinhole(), _pinhole(517.3, 516.5, 318.6, 255.3, 5000, distortion=TUM_FR1_DISTORTION)):
        out = Resampler(640, 480, calibration).depth(depth)
        assert out.dtype == np.float32 and out.shape == (384, 512)
        assert set(np.unique(out)) <= {0.0, 1.0, 3.0}
        assert 0.25 < (out == 0).mean() < 0.42  # holes survive in about their original proportion


def test_undistortion_uses_alpha0_matrix_and_leaves_no_border():
    calibration = Calibration(517.3, 516.5, 318.6, 255.3, 5000.0, TUM_FR1_DISTORTION)
    resampler = Resampler(640, 480, calibration)
    K_new, _ = cv2.getOptimalNewCameraMatrix(
        calibration.K(), np.array(TUM_FR1_DISTORTION), (640, 480), 0, (640, 480), centerPrincipalPoint=False
    )
    np.testing.assert_allclose(resampler.K_undistorted, K_new)
    s = 0.8
    np.testing.assert_allclose(resampler.K_out[0], [s * K_new[0, 0], 0, s * (K_new[0, 2] + 0.5) - 0.5])
    # alpha = 0: every output pixel maps inside the raw image, so a fully valid depth stays fully valid.
    assert (resampler.depth(np.ones((480, 640), np.float32)) == 1.0).all()
    assert (resampler.rgb(np.full((480, 640, 3), 200, np.uint8)) == 200).all()


def test_undistorted_point_lands_where_K_out_projects_it():
    calibration = Calibration(517.3, 516.5, 318.6, 255.3, 5000.0, TUM_FR1_DISTORTION)
    resampler = Resampler(640, 480, calibration)
    ray = np.array([[0.35, -0.25, 1.0]])  # a point towards the upper right, where distortion is large
    raw_pixel, _ = cv2.projectPoints(ray, np.zeros(3), np.zeros(3), calibration.K(), np.array(TUM_FR1_DISTORTION))
    u_raw, v_raw = np.round(raw_pixel.ravel()).astype(int)
    depth = np.ones((480, 640), np.float32)
    depth[v_raw - 2 : v_raw + 3, u_raw - 2 : u_raw + 3] = 2.0
    marked = np.argwhere(resampler.depth(depth) == 2.0)
    v_out, u_out = marked.mean(axis=0)
    expected = resampler.K_out @ ray[0]
    assert abs(u_out - expected[0]) < 1.0 and abs(v_out - expected[1]) < 1.0


def test_resampler_checks_input_shapes_and_calibration_size():
    resampler = Resampler(640, 480, _pinhole())
    with pytest.raises(ImageReadError, match="shape"):
        resampler.rgb(np.zeros((480, 640), np.uint8))
    with pytest.raises(ImageReadError, match="uint8"):
        resampler.rgb(np.zeros((480, 640, 3), np.float32))
    with pytest.raises(DepthError, match="shape"):
        resampler.depth(np.zeros((240, 320), np.float32))
    with pytest.raises(CalibrationError, match="1280x960"):
        Resampler(640, 480, _pinhole(width=1280, height=960))
