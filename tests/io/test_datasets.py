"""Tests for pow3rmap.io.datasets on the real frames in ../shared/data (skipped when absent).

Synthetic 7-Scenes / Replica / ETH3D / folder sequences are built in tmp_path from a handful of real
frames by copying and renaming files, so every layout is exercised on real image content.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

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
from pow3rmap.io.datasets import FORMATS, detect_format, open_sequence
from pow3rmap.io.preprocess import Calibration, Resampler
from pow3rmap.testing import SHARED_DATA

DATA = SHARED_DATA
TUM = DATA / "tum_fr1_rpy_first30"
ICL = DATA / "icl_nuim_livingroom1_clean_first100"
REDWOOD = DATA / "open3d_sample_redwood_livingroom1_noisy5"
KITCHEN = DATA / "7scenes_redkitchen_first500"

ICL_CALIBRATION_YAML = "fx: 525.0\nfy: 525.0\ncx: 319.5\ncy: 239.5\ndepth_scale: 1000\n"
ICL_CALIBRATION = Calibration(525.0, 525.0, 319.5, 239.5, 1000.0)
TUM_FR1 = Calibration(517.3, 516.5, 318.6, 255.3, 5000.0, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633))


def _require(folder: Path) -> Path:
    if not folder.is_dir():
        pytest.skip(f"real test data not found at {folder}")
    return folder


@pytest.fixture
def tum() -> Path:
    return _require(TUM)


@pytest.fixture
def icl() -> Path:
    return _require(ICL)


@pytest.fixture
def redwood() -> Path:
    return _require(REDWOOD)


@pytest.fixture
def kitchen() -> Path:
    return _require(KITCHEN)


# ------------------------------------------------------------------------------------------------
# Helpers that build small sequence copies
# ------------------------------------------------------------------------------------------------


def _tum_entries(listing: Path) -> list[tuple[str, str]]:
    lines = listing.read_text().splitlines()
    return [tuple(line.split()[:2]) for line in lines if line and not line.startswith("#")]


def _copy_tum(src: Path, dst: Path, count: int = 3, gt: bool = True) -> Path:
    """The first ``count`` rgb/depth entries of a TUM sequence (files, lists, optionally GT)."""
    for name in ("rgb", "depth"):
        (dst / name).mkdir(parents=True)
        entries = _tum_entries(src / f"{name}.txt")[:count]
        lines = ["# timestamp filename"] + [f"{stamp} {file}" for stamp, file in entries]
        (dst / f"{name}.txt").write_text("\n".join(lines) + "\n")
        for _, file in entries:
            shutil.copy(src / file, dst / file)
    if gt:
        shutil.copy(src / "groundtruth.txt", dst / "groundtruth.txt")
    return dst


def _copy_icl(src: Path, dst: Path, count: int = 3, colour_folder: str = "image") -> Path:
    """The first ``count`` frames of an ICL/Open3D layout, colour always copied into ``colour_folder``."""
    source_colour = src / "image" if (src / "image").is_dir() else src / "color"
    (dst / colour_folder).mkdir(parents=True)
    (dst / "depth").mkdir()
    for path in sorted(source_colour.iterdir())[:count]:
        shutil.copy(path, dst / colour_folder / path.name)
    for path in sorted((src / "depth").iterdir())[:count]:
        shutil.copy(path, dst / "depth" / path.name)
    return dst


def _read_open3d_log(path: Path) -> np.ndarray:
    rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    return np.array([[[float(x) for x in rows[k + 1 + r]] for r in range(4)] for k in range(0, len(rows), 5)])


def _raw_depth(path: Path) -> np.ndarray:
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def _truncate(path: Path, keep_fraction: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep_fraction)])


def _assert_network_frame(frame: Frame, K: np.ndarray) -> None:
    assert frame.rgb.shape == (384, 512, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth.shape == (384, 512) and frame.depth.dtype == np.float32
    assert np.isfinite(frame.depth).all() and (frame.depth >= 0).all()
    assert isinstance(frame.timestamp, float)
    np.testing.assert_array_equal(frame.K, K)


# ------------------------------------------------------------------------------------------------
# TUM (real data)
# ------------------------------------------------------------------------------------------------


def test_tum_detects_fr1_from_stamps_and_applies_its_distortion(tum):
    sequence = open_sequence(tum)
    assert sequence.format == "tum" and detect_format(tum) == "tum"
    assert sequence.calibration == TUM_FR1
    assert sequence.raw_shape == (480, 640) and sequence.out_shape == (384, 512)
    # Undistorted with the alpha=0 optimal matrix, then scaled by 0.8 with the half-pixel offset.
    K_new, _ = cv2.getOptimalNewCameraMatrix(
        TUM_FR1.K(), np.array(TUM_FR1.distortion), (640, 480), 0, (640, 480), centerPrincipalPoint=False
    )
    expected = np.array(
        [
            [0.8 * K_new[0, 0], 0, 0.8 * (K_new[0, 2] + 0.5) - 0.5],
            [0, 0.8 * K_new[1, 1], 0.8 * (K_new[1, 2] + 0.5) - 0.5],
            [0, 0, 1],
        ]
    )
    np.testing.assert_allclose(sequence.K, expected)
    frame = sequence[0]
    _assert_network_frame(frame, sequence.K)
    # The depth went through the same undistortion as the colour: equal to resampling the raw PNG.
    first_depth = tum / _tum_entries(tum / "depth.txt")[0][1]
    expected_depth = Resampler(640, 480, TUM_FR1).depth(_raw_depth(first_depth).astype(np.float32) / 5000)
    np.testing.assert_array_equal(frame.depth, expected_depth)


def test_tum_rgb_is_in_rgb_order(tum):
    frame = open_sequence(tum, max_frames=1)[0]
    bgr = cv2.imread(str(tum / _tum_entries(tum / "rgb.txt")[0][1]))
    expected = Resampler(640, 480, TUM_FR1).rgb(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    np.testing.assert_array_equal(frame.rgb, expected)


def test_tum_association_gives_the_30_pairs_of_associate_py(tum):
    sequence = open_sequence(tum)
    associations = [line.split() for line in (tum / "associations.txt").read_text().splitlines() if line.strip()]
    assert len(sequence) == 30 == len(associations)
    np.testing.assert_array_equal(sequence.stamps, [float(row[0]) for row in associations])
    assert sequence.stamps.dtype == np.float64
    for position in (0, 29):
        frame = sequence[position]
        assert frame.name == Path(associations[position][1]).name
        assert frame.index == position
        raw = _raw_depth(tum / associations[position][3]).astype(np.float32) / 5000
        np.testing.assert_array_equal(frame.depth, Resampler(640, 480, TUM_FR1).depth(raw))


def test_tum_gt_is_interpolated_at_each_rgb_stamp(tum):
    # Every frame's GT is the SE(3) interpolation between the two 100 Hz mocap samples around its stamp:
    # the camera centre on the segment between them, at the stamp's fraction of the way (checked by hand
    # here, independently of the slerp code), and a proper rotation.
    sequence = open_sequence(tum)
    assert sequence.has_gt and sequence.gt_path == tum / "groundtruth.txt"
    gt_lines = [line for line in sequence.gt_path.read_text().splitlines() if not line.startswith("#")]
    gt = np.array([[float(x) for x in line.split()] for line in gt_lines])
    assert sequence.gt_poses.shape == (30, 4, 4)
    for position, stamp in enumerate(sequence.stamps):
        after = int(np.searchsorted(gt[:, 0], stamp))
        t0, t1 = gt[after - 1, 0], gt[after, 0]
        assert t0 <= stamp <= t1 and t1 - t0 <= 0.02
        a = (stamp - t0) / (t1 - t0)
        pose = sequence.gt_poses[position]
        # 1e-9 m: float64 rounding of a 1.3 m position
        np.testing.assert_allclose(pose[:3, 3], (1 - a) * gt[after - 1, 1:4] + a * gt[after, 1:4], atol=1e-9)
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-9)
        assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_array_equal(sequence[3].pose_gt, sequence.gt_poses[3])


def test_interpolated_pose_matches_hand_computed_slerp():
    from pow3rmap.io.trajectory import interpolate_poses

    # Two samples 10 ms apart: a 90° turn about z and a 1 m move along x. A quarter of the way: 22.5°
    # about z and 0.25 m (hand-computed); the samples themselves are returned exactly; a query before the
    # first sample, after the last or in a gap wider than the tolerance has no pose.
    T0, T1 = np.eye(4), np.eye(4)
    T1[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    T1[:3, 3] = [1.0, 0.0, 0.0]
    stamps = np.array([10.0, 10.01, 20.0])
    poses = np.stack([T0, T1, T1])
    out = interpolate_poses(stamps, poses, np.array([10.0025, 10.0, 10.01, 9.999, 15.0, 20.001]), 0.02)
    c, s = np.cos(np.pi / 8), np.sin(np.pi / 8)
    expected = np.eye(4)
    expected[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    expected[:3, 3] = [0.25, 0.0, 0.0]
    np.testing.assert_allclose(out[0], expected, atol=1e-12)  # float64 rounding
    np.testing.assert_allclose(out[1], T0, atol=1e-12)
    np.testing.assert_allclose(out[2], T1, atol=1e-12)
    assert np.isnan(out[3:]).all()


def test_tum_stride_and_max_frames(tum):
    sequence = open_sequence(tum, stride=3, max_frames=4)
    assert len(sequence) == 4
    assert [frame.index for frame in sequence] == [0, 3, 6, 9]
    np.testing.assert_array_equal(sequence.stamps, open_sequence(tum).stamps[[0, 3, 6, 9]])
    assert sequence.gt_poses.shape == (4, 4, 4)
    assert sequence[-1].index == 9
    with pytest.raises(IndexError):
        sequence[4]
    assert len(open_sequence(tum, stride=7)) == 5  # 0, 7, 14, 21, 28


@pytest.mark.parametrize(
    ("kwargs", "flag"), [({"stride": 0}, "stride"), ({"max_frames": 0}, "max_frames"), ({"stride": 1.5}, "stride")]
)
def test_bad_stride_or_max_frames_is_a_config_error(tum, kwargs, flag):
    with pytest.raises(ConfigError, match=flag):
        open_sequence(tum, **kwargs)


def test_tum_association_is_one_to_one_greedy(tum, tmp_path):
    sequence_dir = _copy_tum(tum, tmp_path / "seq", count=3, gt=False)
    rgb = _tum_entries(sequence_dir / "rgb.txt")
    depth = _tum_entries(sequence_dir / "depth.txt")
    # rgb 0 and 1 both lie within 20 ms of depth 1; depth 1 goes to the closer rgb 1, rgb 0 is dropped.
    base = 1305031229.0
    rgb_stamps, depth_stamps = [base + 0.000, base + 0.010, base + 0.050], [base + 0.100, base + 0.012, base + 0.051]
    (sequence_dir / "rgb.txt").write_text("".join(f"{s:.6f} {f}\n" for s, (_, f) in zip(rgb_stamps, rgb)))
    (sequence_dir / "depth.txt").write_text("".join(f"{s:.6f} {f}\n" for s, (_, f) in zip(depth_stamps, depth)))
    sequence = open_sequence(sequence_dir)
    np.testing.assert_allclose(sequence.stamps, [base + 0.010, base + 0.050])
    assert [frame.name for frame in sequence] == [Path(rgb[1][1]).name, Path(rgb[2][1]).name]
    assert not sequence.has_gt and sequence.gt_path is None


def test_tum_frames_outside_the_gt_span_get_none(tum, tmp_path):
    sequence_dir = _copy_tum(tum, tmp_path / "seq", count=3)
    first_stamp = float(_tum_entries(sequence_dir / "rgb.txt")[0][0])
    gt_lines = [l for l in (tum / "groundtruth.txt").read_text().splitlines() if not l.startswith("#")]
    kept = [l for l in gt_lines if abs(float(l.split()[0]) - first_stamp) < 0.03]  # GT only around frame 0
    (sequence_dir / "groundtruth.txt").write_text("\n".join(kept) + "\n")
    sequence = open_sequence(sequence_dir)
    assert sequence.has_gt
    assert np.isfinite(sequence.gt_poses[0]).all() and np.isnan(sequence.gt_poses[2]).all()
    assert sequence[0].pose_gt is not None and sequence[2].pose_gt is None


def test_tum_folder_name_disagreeing_with_stamps_asks_for_calib(tum, tmp_path):
    _copy_tum(tum, tmp_path / "rgbd_dataset_freiburg1_rpy", count=2)
    assert open_sequence(tmp_path / "rgbd_dataset_freiburg1_rpy").calibration == TUM_FR1
    wrong = _copy_tum(tum, tmp_path / "rgbd_dataset_freiburg2_rpy", count=2)
    with pytest.raises(CalibrationError, match="--calib") as info:
        open_sequence(wrong)
    assert "freiburg2" in str(info.value) and "fr1" in str(info.value)


def test_tum_stamps_outside_known_epochs_need_calib(tum, tmp_path):
    sequence_dir = _copy_tum(tum, tmp_path / "seq", count=2, gt=False)
    for name in ("rgb.txt", "depth.txt"):
        entries = _tum_entries(sequence_dir / name)
        shifted = [f"{float(s) + 3.0e8:.6f} {f}" for s, f in entries]  # 2020 instead of 2011
        (sequence_dir / name).write_text("\n".join(shifted) + "\n")
    with pytest.raises(CalibrationError, match="--calib") as info:
        open_sequence(sequence_dir)
    assert "rgb.txt" in str(info.value)
    calib = tmp_path / "cam.yaml"
    calib.write_text("fx: 500\nfy: 500\ncx: 319.5\ncy: 239.5\ndepth_scale: 5000\n")
    assert open_sequence(sequence_dir, calib=calib).calibration.fx == 500.0


def test_calibration_precedence_argument_over_sequence_yaml_over_tum_camera(tum, tmp_path):
    sequence_dir = _copy_tum(tum, tmp_path / "seq", count=2)
    (sequence_dir / "calibration.yaml").write_text("fx: 600\nfy: 600\ncx: 319.5\ncy: 239.5\ndepth_scale: 5000\n")
    sequence = open_sequence(sequence_dir)
    assert sequence.calibration == Calibration(600, 600, 319.5, 239.5, 5000)
    assert sequence.calibration_source.endswith("calibration.yaml")
    argument = tmp_path / "arg.yaml"
    argument.write_text("fx: 700\nfy: 700\ncx: 319.5\ncy: 239.5\ndepth_scale: 5000\n")
    assert open_sequence(sequence_dir, calib=argument).calibration.fx == 700.0
    assert open_sequence(sequence_dir, calib=ICL_CALIBRATION).calibration is ICL_CALIBRATION


def test_frames_are_read_on_demand(tum, tmp_path):
    sequence_dir = _copy_tum(tum, tmp_path / "seq", count=3, gt=False)
    sequence = open_sequence(sequence_dir)
    last_rgb = sequence_dir / _tum_entries(sequence_dir / "rgb.txt")[2][1]
    _truncate(last_rgb)
    sequence[1]  # unaffected
    with pytest.raises(ImageReadError) as info:
        sequence[2]
    assert last_rgb.name in str(info.value)


# ------------------------------------------------------------------------------------------------
# ICL-NUIM / Open3D layout (real data)
# ------------------------------------------------------------------------------------------------


def test_icl_clean_shapes_K_stamps_and_metric_depth(icl):
    sequence = open_sequence(icl, calib=ICL_CALIBRATION, max_frames=3)
    assert sequence.format == "icl" and detect_format(icl) == "icl"
    assert not sequence.has_gt and sequence.gt_poses is None and sequence.gt_path is None
    np.testing.assert_allclose(sequence.K, [[420.0, 0, 255.5], [0, 420.0, 191.5], [0, 0, 1]])
    np.testing.assert_allclose(sequence.stamps, [0.0, 1 / 30, 2 / 30])
    frame = sequence[2]
    _assert_network_frame(frame, sequence.K)
    assert frame.pose_gt is None and frame.name == "00002.jpg"
    # Nearest neighbour with pixel centres: output pixel u' samples raw pixel floor((u' + 0.5) / 0.8).
    raw = _raw_depth(icl / "depth" / "00002.png").astype(np.float64) / 1000.0
    rows = np.floor((np.arange(384) + 0.5) * 1.25).astype(int)
    columns = np.floor((np.arange(512) + 0.5) * 1.25).astype(int)
    np.testing.assert_allclose(frame.depth, raw[np.ix_(rows, columns)], atol=1e-3)
    assert 0.9 < np.median(frame.depth[frame.depth > 0]) < 2.8


def test_icl_with_calibration_yaml_in_a_copy(icl, tmp_path):
    sequence_dir = _copy_icl(icl, tmp_path / "seq", count=2)
    (sequence_dir / "calibration.yaml").write_text(ICL_CALIBRATION_YAML)
    sequence = open_sequence(sequence_dir)
    assert sequence.calibration == ICL_CALIBRATION and len(sequence) == 2


def test_redwood_noisy_reads_trajectory_log_as_gt(redwood):
    sequence = open_sequence(redwood, calib=ICL_CALIBRATION)
    assert sequence.format == "icl" and len(sequence) == 5
    assert sequence.gt_path == redwood / "trajectory.log"
    np.testing.assert_allclose(sequence.gt_poses, _read_open3d_log(redwood / "trajectory.log"))
    frames = list(sequence)
    np.testing.assert_allclose(frames[4].pose_gt, sequence.gt_poses[4])
    holes = np.mean([(frame.depth == 0).mean() for frame in frames])
    assert 0.05 < holes < 0.25  # about 13% missing at full resolution; nearest keeps the proportion


def _median_reprojection_dz(sequence_dir: Path, calibration: Calibration) -> float:
    """Median |dz| (m) of frame 0 back-projected with its GT pose into frame 4, at network resolution."""
    sequence = open_sequence(sequence_dir, calib=calibration)
    frame_0, frame_4 = sequence[0], sequence[4]
    K = sequence.K
    v, u = np.nonzero(frame_0.depth > 0)
    z = frame_0.depth[v, u].astype(np.float64)
    points_c0 = np.linalg.inv(K) @ np.stack([u * z, v * z, z])
    T_C4C0 = np.linalg.inv(frame_4.pose_gt) @ frame_0.pose_gt
    points_c4 = T_C4C0[:3, :3] @ points_c0 + T_C4C0[:3, 3:]
    projected = K @ points_c4
    u4 = np.round(projected[0] / projected[2]).astype(int)
    v4 = np.round(projected[1] / projected[2]).astype(int)
    h, w = sequence.out_shape
    inside = (points_c4[2] > 0) & (u4 >= 0) & (u4 < w) & (v4 >= 0) & (v4 < h)
    target = frame_4.depth[v4[inside], u4[inside]]
    dz = np.abs(points_c4[2, inside] - target)[target > 0]
    assert dz.size > 0.8 * u.size  # most of frame 0 is seen again in frame 4
    return float(np.median(dz))


def test_icl_clean_frames_0_and_4_agree_after_resampling(icl, tmp_path):
    """Physical check: back-project frame 0 with its GT pose into frame 4 and compare depths.

    The README measures a median |dz| of 0.6 mm at full resolution (we get about 0.8 mm at 512×384).
    The bound is looser than that because resampling adds error that is not a bug: nearest-neighbour
    depth carries the value of a raw pixel up to half a raw pixel away from its output pixel's ray,
    and the look-up in frame 4 snaps to a grid 1.25× coarser than the raw one; on surfaces seen at a
    slant both give mm of |dz|. Any gross error (wrong depth scale, K not rescaled, a pose
    inverted) gives cm to m. The finer distinction — ICL's own 481.2/480 intrinsics give 2.6 mm — is
    checked by comparison rather than by a tighter absolute bound.
    """
    sequence_dir = _copy_icl(icl, tmp_path / "seq", count=5)
    shutil.copy(icl / "trajectory_gt_frames0-4.log", sequence_dir / "trajectory.log")
    median_dz = _median_reprojection_dz(sequence_dir, ICL_CALIBRATION)
    assert median_dz < 0.005
    assert median_dz < 0.5 * _median_reprojection_dz(sequence_dir, Calibration(481.2, 480.0, 319.5, 239.5, 1000.0))


# ------------------------------------------------------------------------------------------------
# Synthetic copies of the other layouts (built from real frames)
# ------------------------------------------------------------------------------------------------


def _make_7scenes(icl: Path, dst: Path, count: int = 3) -> Path:
    dst.mkdir()
    poses = _read_open3d_log(icl / "trajectory_gt_frames0-4.log")
    for i in range(count):
        colour = cv2.imread(str(icl / "image" / f"{i:05d}.jpg"))
        cv2.imwrite(str(dst / f"frame-{i:06d}.color.png"), colour)
        shutil.copy(icl / "depth" / f"{i:05d}.png", dst / f"frame-{i:06d}.depth.png")
        np.savetxt(dst / f"frame-{i:06d}.pose.txt", poses[i])
    return dst


def test_7scenes_layout_with_invalid_65535_and_pose_files(icl, tmp_path):
    sequence_dir = _make_7scenes(icl, tmp_path / "seq-01")
    depth_path = sequence_dir / "frame-000001.depth.png"
    depth = _raw_depth(depth_path)
    depth[:, :100] = 65535  # 7-Scenes marks missing depth with 65535
    cv2.imwrite(str(depth_path), depth)
    sequence = open_sequence(sequence_dir, calib=ICL_CALIBRATION)
    assert sequence.format == "7scenes" and len(sequence) == 3
    assert sequence.gt_path is None and sequence.has_gt
    expected_poses = _read_open3d_log(icl / "trajectory_gt_frames0-4.log")[:3]
    np.testing.assert_allclose(sequence.gt_poses, expected_poses, atol=1e-12)
    frame = sequence[1]
    _assert_network_frame(frame, sequence.K)
    assert (frame.depth[:, :80] == 0).all()  # raw columns < 100 ↔ output columns < 80
    assert (frame.depth[:, 81:] < 10).all()
    np.testing.assert_allclose(frame.timestamp, 1 / 30)


def test_3dmatch_layout_reads_the_shared_kitchen(kitchen):
    # The 3DMatch / tsdf-fusion layout: JPEG colour, mm depth with 0 = invalid, per-frame pose files and
    # camera-intrinsics.txt as the sequence's own calibration (no --calib needed).
    sequence = open_sequence(kitchen, stride=8)
    assert sequence.format == "3dmatch" and len(sequence) == 63  # frames 0, 8, ..., 496
    assert sequence.calibration == Calibration(585.0, 585.0, 320.0, 240.0, 1000.0)
    assert sequence.calibration_source.endswith("camera-intrinsics.txt")
    # 640x480 -> 512x384: K scaled by 0.8 about integer pixel centres (cx' = 0.8·(320 + 0.5) - 0.5).
    np.testing.assert_allclose(sequence.K, [[468.0, 0, 255.9], [0, 468.0, 191.9], [0, 0, 1]], atol=1e-9)
    frame = sequence[2]
    assert frame.index == 16 and frame.name == "frame-000016.color.jpg"
    _assert_network_frame(frame, sequence.K)
    np.testing.assert_allclose(frame.timestamp, 16 / 30)
    raw = _raw_depth(kitchen / "frame-000016.depth.png")
    np.testing.assert_array_equal(frame.depth, Resampler(640, 480, sequence.calibration).depth(raw / np.float32(1000)))
    assert 0.3 < frame.depth[frame.depth > 0].min() and frame.depth.max() < 6.0  # Kinect v1 range, metres
    # The pose file, projected onto SO(3) (KinectFusion's rotations are orthonormal to 2.4e-4 only).
    pose = np.loadtxt(kitchen / "frame-000016.pose.txt")
    np.testing.assert_allclose(sequence.gt_poses[2], pose, atol=1e-3)
    R = sequence.gt_poses[2][:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_array_equal(sequence.gt_poses[2][:3, 3], pose[:3, 3])


def _copy_kitchen(kitchen: Path, dst: Path, count: int = 3) -> Path:
    dst.mkdir()
    shutil.copy(kitchen / "camera-intrinsics.txt", dst)
    for i in range(count):
        for suffix in ("color.jpg", "depth.png", "pose.txt"):
            shutil.copy(kitchen / f"frame-{i:06d}.{suffix}", dst)
    return dst


@pytest.mark.parametrize(("content", "rule"), [
    ("585 0 320\n0 585 240\n", "3 lines of 3 numbers"),
    ("585 0 320\n0 585 240\n0 0 2\n", "no skew, last row 0 0 1"),
    ("585 1 320\n0 585 240\n0 0 1\n", "no skew, last row 0 0 1"),
    ("585 0 x\n0 585 240\n0 0 1\n", "cannot parse intrinsic"),
    ("0 0 320\n0 585 240\n0 0 1\n", "non-zero"),
])
def test_3dmatch_malformed_intrinsics_is_one_line(kitchen, tmp_path, content, rule):
    sequence_dir = _copy_kitchen(kitchen, tmp_path / "seq")
    (sequence_dir / "camera-intrinsics.txt").write_text(content)
    with pytest.raises(CalibrationError) as info:
        open_sequence(sequence_dir)
    message = str(info.value)
    assert rule in message and "camera-intrinsics.txt" in message and "\n" not in message


@pytest.mark.parametrize(("matrix", "rule"), [
    (np.diag([2.0, 2.0, 2.0, 1.0]), "not a rigid 4x4 pose"),  # scaled
    (np.diag([1.0, 1.0, -1.0, 1.0]), "not a rigid 4x4 pose"),  # a reflection
    (np.array([[1, 0.3, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]), "not a rigid 4x4 pose"),  # shear
])
def test_3dmatch_pose_that_is_not_rigid_is_one_line(kitchen, tmp_path, matrix, rule):
    sequence_dir = _copy_kitchen(kitchen, tmp_path / "seq")
    np.savetxt(sequence_dir / "frame-000001.pose.txt", matrix)
    with pytest.raises(TrajectoryError) as info:
        open_sequence(sequence_dir)
    message = str(info.value)
    assert rule in message and "frame-000001.pose.txt" in message and "\n" not in message


def test_3dmatch_marks_65535_invalid_too_and_calib_wins(kitchen, tmp_path):
    sequence_dir = _copy_kitchen(kitchen, tmp_path / "seq")
    depth_path = sequence_dir / "frame-000001.depth.png"
    depth = _raw_depth(depth_path)
    depth[:, :100] = 65535
    cv2.imwrite(str(depth_path), depth)
    frame = open_sequence(sequence_dir)[1]
    assert (frame.depth[:, :80] == 0).all()
    other = Calibration(500.0, 500.0, 320.0, 240.0, 1000.0)
    assert open_sequence(sequence_dir, calib=other).calibration == other  # --calib > camera-intrinsics.txt
    # Without camera-intrinsics.txt PNG frames are plain 7-Scenes, JPEG ones no known layout.
    (sequence_dir / "camera-intrinsics.txt").unlink()
    with pytest.raises(FormatError):
        open_sequence(sequence_dir)


def test_7scenes_without_calib_uses_the_published_camera_with_one_warning(icl, tmp_path, caplog):
    sequence_dir = _make_7scenes(icl, tmp_path / "seq-01", count=1)
    with caplog.at_level("WARNING", logger="pow3rmap"):
        sequence = open_sequence(sequence_dir)
    assert sequence.calibration == Calibration(585.0, 585.0, 320.0, 240.0, 1000.0)
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1 and "fx 585, fy 585, cx 320, cy 240" in warnings[0] and "--calib" in warnings[0]
    assert open_sequence(sequence_dir, calib=ICL_CALIBRATION).calibration is ICL_CALIBRATION  # --calib still wins


def test_replica_layout_with_traj_txt(icl, tmp_path):
    sequence_dir = tmp_path / "room0"
    (sequence_dir / "results").mkdir(parents=True)
    poses = _read_open3d_log(icl / "trajectory_gt_frames0-4.log")
    for i in range(3):
        shutil.copy(icl / "image" / f"{i:05d}.jpg", sequence_dir / "results" / f"frame{i:06d}.jpg")
        shutil.copy(icl / "depth" / f"{i:05d}.png", sequence_dir / "results" / f"depth{i:06d}.png")
    np.savetxt(sequence_dir / "traj.txt", poses[:3].reshape(3, 16))
    sequence = open_sequence(sequence_dir, calib=ICL_CALIBRATION)
    assert sequence.format == "replica" and len(sequence) == 3
    assert sequence.gt_path == sequence_dir / "traj.txt"
    np.testing.assert_allclose(sequence.gt_poses, poses[:3])
    np.testing.assert_allclose(sequence.stamps, np.arange(3) / 30)
    _assert_network_frame(sequence[0], sequence.K)


def test_eth3d_layout_uses_calibration_txt_and_groundtruth(tum, tmp_path):
    sequence_dir = _copy_tum(tum, tmp_path / "sofa_1", count=2)
    (sequence_dir / "calibration.txt").write_text("517.3 516.5 318.6 255.3\n")
    sequence = open_sequence(sequence_dir)
    assert sequence.format == "eth3d"
    assert sequence.calibration == Calibration(517.3, 516.5, 318.6, 255.3, 5000.0)  # no distortion
    np.testing.assert_allclose(sequence.K[0], [0.8 * 517.3, 0, 0.8 * 319.1 - 0.5])
    assert sequence.has_gt and np.isfinite(sequence.gt_poses).all()
    assert open_sequence(sequence_dir, format="tum").calibration == TUM_FR1


def test_eth3d_malformed_calibration_txt(tum, tmp_path):
    sequence_dir = _copy_tum(tum, tmp_path / "sofa_1", count=1)
    (sequence_dir / "calibration.txt").write_text("517.3 516.5 318.6\n")
    with pytest.raises(CalibrationError, match="fx fy cx cy") as info:
        open_sequence(sequence_dir)
    assert "calibration.txt" in str(info.value)


def _make_folder(icl: Path, dst: Path, keys=("2", "10", "1")) -> Path:
    dst.mkdir()
    for i, key in enumerate(keys):
        shutil.copy(icl / "image" / f"{i:05d}.jpg", dst / f"{key}_rgb.jpg")
        shutil.copy(icl / "depth" / f"{i:05d}.png", dst / f"{key}_depth.png")
    return dst


def test_folder_layout_natural_sort_jpg_and_png(icl, tmp_path):
    sequence_dir = _make_folder(icl, tmp_path / "capture")
    png_colour = cv2.imread(str(sequence_dir / "1_rgb.jpg"))
    (sequence_dir / "1_rgb.jpg").unlink()
    cv2.imwrite(str(sequence_dir / "1_rgb.png"), png_colour)
    sequence = open_sequence(sequence_dir, calib=ICL_CALIBRATION)
    assert sequence.format == "folder" and not sequence.has_gt
    assert [frame.name for frame in sequence] == ["1_rgb.png", "2_rgb.jpg", "10_rgb.jpg"]
    np.testing.assert_allclose(sequence.stamps, [0, 1 / 30, 2 / 30])


def test_folder_layout_accepts_float_depth_in_metres(icl, tmp_path):
    sequence_dir = _make_folder(icl, tmp_path / "capture", keys=("000",))
    metres = _raw_depth(sequence_dir / "000_depth.png").astype(np.float32) / 1000
    (sequence_dir / "000_depth.png").unlink()
    np.save(sequence_dir / "000_depth.npy", metres)
    # depth_scale is ignored for float files: they are metres already.
    frame = open_sequence(sequence_dir, calib=Calibration(525, 525, 319.5, 239.5, 1.0))[0]
    np.testing.assert_array_equal(frame.depth, Resampler(640, 480, ICL_CALIBRATION).depth(metres))


# ------------------------------------------------------------------------------------------------
# Detection and bad input: one test per malformed input
# ------------------------------------------------------------------------------------------------


def test_markers_of_two_formats_ask_for_format(icl, tmp_path):
    sequence_dir = _make_7scenes(icl, tmp_path / "seq", count=1)
    (sequence_dir / "rgb.txt").write_text("0.0 frame-000000.color.png\n")
    (sequence_dir / "depth.txt").write_text("0.0 frame-000000.depth.png\n")
    with pytest.raises(FormatError, match="--format") as info:
        open_sequence(sequence_dir, calib=ICL_CALIBRATION)
    assert "tum" in str(info.value) and "7scenes" in str(info.value) and "seq" in str(info.value)
    assert open_sequence(sequence_dir, format="7scenes", calib=ICL_CALIBRATION).format == "7scenes"


def test_no_marker_lists_formats_and_markers(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(FormatError) as info:
        open_sequence(tmp_path / "empty")
    message = str(info.value)
    assert "empty" in message and all(name in message for name in FORMATS) and "rgb.txt" in message


def test_unknown_format_name_lists_valid_names(tum):
    with pytest.raises(FormatError, match="unknown dataset format 'kitti'") as info:
        open_sequence(tum, format="kitti")
    assert all(name in str(info.value) for name in FORMATS)


def test_explicit_format_without_its_files(icl):
    with pytest.raises(FormatError, match="rgb.txt"):
        open_sequence(icl, format="tum")


def test_missing_folder(tmp_path):
    with pytest.raises(DatasetError, match="does not exist") as info:
        open_sequence(tmp_path / "no_such_sequence")
    assert "no_such_sequence" in str(info.value)


def test_no_frames_in_icl_layout(tmp_path):
    (tmp_path / "seq" / "image").mkdir(parents=True)
    (tmp_path / "seq" / "depth").mkdir()
    with pytest.raises(DatasetError, match="no frames") as info:
        open_sequence(tmp_path / "seq", calib=ICL_CALIBRATION)
    assert "seq" in str(info.value)


def test_no_frames_in_rgb_txt(tmp_path):
    (tmp_path / "seq").mkdir()
    (tmp_path / "seq" / "rgb.txt").write_text("# color images\n# timestamp filename\n")
    (tmp_path / "seq" / "depth.txt").write_text("# depth maps\n")
    with pytest.raises(DatasetError, match="no frames") as info:
        open_sequence(tmp_path / "seq")
    assert "rgb.txt" in str(info.value)


def test_missing_calibration_names_what_was_looked_for(icl, tmp_path):
    sequence_dir = _copy_icl(icl, tmp_path / "seq", count=1)
    with pytest.raises(CalibrationError, match="--calib") as info:
        open_sequence(sequence_dir)
    assert "calibration.yaml" in str(info.value)


def test_unparsable_timestamp_names_file_and_line(tum, tmp_path):
    sequence_dir = _copy_tum(tum, tmp_path / "seq", count=3)
    lines = (sequence_dir / "rgb.txt").read_text().splitlines()
    lines[2] = "abc " + lines[2].split()[1]
    (sequence_dir / "rgb.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(TimestampError, match="line 3") as info:
        open_sequence(sequence_dir)
    assert "rgb.txt" in str(info.value) and "'abc'" in str(info.value)


def test_no_depth_within_20ms_is_a_timestamp_error(tum, tmp_path):
    sequence_dir = _copy_tum(tum, tmp_path / "seq", count=2)
    entries = _tum_entries(sequence_dir / "depth.txt")
    (sequence_dir / "depth.txt").write_text("".join(f"{float(s) + 5:.6f} {f}\n" for s, f in entries))
    with pytest.raises(TimestampError, match="0.02 s") as info:
        open_sequence(sequence_dir)
    assert "rgb.txt" in str(info.value)


def test_corrupt_depth_png_fails_at_open(tum, tmp_path):
    sequence_dir = _copy_tum(tum, tmp_path / "seq", count=2)
    depth_path = sequence_dir / _tum_entries(sequence_dir / "depth.txt")[0][1]
    _truncate(depth_path)
    with pytest.raises(ImageReadError, match="corrupt") as info:
        open_sequence(sequence_dir)
    assert depth_path.name in str(info.value)


def test_truncated_jpeg_is_detected(icl, tmp_path):
    sequence_dir = _copy_icl(icl, tmp_path / "seq", count=2)
    _truncate(sequence_dir / "image" / "00000.jpg", 0.8)  # OpenCV alone would decode it half grey
    with pytest.raises(ImageReadError, match="JPEG") as info:
        open_sequence(sequence_dir, calib=ICL_CALIBRATION)
    assert "00000.jpg" in str(info.value)


def test_deleted_depth_file_listed_in_depth_txt(tum, tmp_path):
    sequence_dir = _copy_tum(tum, tmp_path / "seq", count=3)
    depth_path = sequence_dir / _tum_entries(sequence_dir / "depth.txt")[1][1]
    depth_path.unlink()
    with pytest.raises(ImageReadError, match="does not exist") as info:
        open_sequence(sequence_dir)
    assert depth_path.name in str(info.value) and "depth.txt" in str(info.value)


def test_deleted_depth_file_in_icl_layout_is_a_count_mismatch(icl, tmp_path):
    sequence_dir = _copy_icl(icl, tmp_path / "seq", count=3)
    (sequence_dir / "depth" / "00001.png").unlink()
    with pytest.raises(DatasetError, match="count mismatch") as info:
        open_sequence(sequence_dir, calib=ICL_CALIBRATION)
    assert "00001.jpg" in str(info.value)


def test_deleted_depth_file_in_7scenes_layout(icl, tmp_path):
    sequence_dir = _make_7scenes(icl, tmp_path / "seq", count=2)
    (sequence_dir / "frame-000001.depth.png").unlink()
    with pytest.raises(DatasetError, match="count mismatch") as info:
        open_sequence(sequence_dir, calib=ICL_CALIBRATION)
    assert "frame-000001.color.png" in str(info.value)


def test_depth_of_another_size_than_colour(icl, tmp_path):
    sequence_dir = _copy_icl(icl, tmp_path / "seq", count=2)
    depth_path = sequence_dir / "depth" / "00000.png"
    cv2.imwrite(str(depth_path), cv2.resize(_raw_depth(depth_path), (320, 240), interpolation=cv2.INTER_NEAREST))
    with pytest.raises(DepthError, match="320x240") as info:
        open_sequence(sequence_dir, calib=ICL_CALIBRATION)
    assert "00000.png" in str(info.value)


def test_later_frame_of_another_size(icl, tmp_path):
    sequence_dir = _copy_icl(icl, tmp_path / "seq", count=2)
    for folder, name in (("image", "00001.jpg"), ("depth", "00001.png")):
        path = sequence_dir / folder / name
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(path), cv2.resize(image, (320, 240), interpolation=cv2.INTER_NEAREST))
    sequence = open_sequence(sequence_dir, calib=ICL_CALIBRATION)
    with pytest.raises(ImageReadError, match="one size") as info:
        sequence[1]
    assert "00001.jpg" in str(info.value)


def test_float_depth_with_nan(icl, tmp_path):
    sequence_dir = _make_folder(icl, tmp_path / "capture", keys=("000",))
    metres = _raw_depth(sequence_dir / "000_depth.png").astype(np.float32) / 1000
    metres[10, 10] = np.nan
    (sequence_dir / "000_depth.png").unlink()
    np.save(sequence_dir / "000_depth.npy", metres)
    with pytest.raises(DepthError, match="NaN") as info:
        open_sequence(sequence_dir, calib=ICL_CALIBRATION)
    assert "000_depth.npy" in str(info.value)


def test_float_depth_with_negative_values(icl, tmp_path):
    sequence_dir = _make_folder(icl, tmp_path / "capture", keys=("000",))
    metres = _raw_depth(sequence_dir / "000_depth.png").astype(np.float32) / 1000
    metres[:2] = -1.0
    (sequence_dir / "000_depth.png").unlink()
    assert cv2.imwrite(str(sequence_dir / "000_depth.tiff"), metres)  # 32-bit float TIFF
    with pytest.raises(DepthError, match="negative") as info:
        open_sequence(sequence_dir, calib=ICL_CALIBRATION)
    assert "000_depth.tiff" in str(info.value)


def test_malformed_trajectory_log_fails_at_open(redwood, tmp_path):
    sequence_dir = _copy_icl(redwood, tmp_path / "seq", count=2, colour_folder="color")
    lines = (redwood / "trajectory.log").read_text().splitlines()
    (sequence_dir / "trajectory.log").write_text("\n".join(lines[:7]) + "\n")
    with pytest.raises(TrajectoryError, match="incomplete pose block") as info:
        open_sequence(sequence_dir, calib=ICL_CALIBRATION)
    assert "trajectory.log" in str(info.value)


def test_malformed_groundtruth_line(tum, tmp_path):
    sequence_dir = _copy_tum(tum, tmp_path / "seq", count=1)
    (sequence_dir / "groundtruth.txt").write_text("1305031229.5 1 2 3 0 0 0\n")
    with pytest.raises(TrajectoryError, match="line 1") as info:
        open_sequence(sequence_dir)
    assert "groundtruth.txt" in str(info.value)
