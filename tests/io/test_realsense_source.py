"""RealSense input (`pow3rmap.io.datasets.realsense`): recordings written by librealsense itself, played back.

No camera is attached where these tests run. librealsense's software device and recorder write real recordings
(`write_recording`: the same file layout, topics and stream descriptions as a camera's session), and a
recording plays through `RealSenseStream`, whose code past the opening of the device is the live camera's too.

The recordings hold TUM fr1/rpy's raw frames with TUM's depth units (0.0002 m = 1/5000 m) and its Freiburg 1
calibration, distortion included, on both streams (TUM's depth is registered to its colour: one camera). A run on
the recording therefore undistorts and resizes the very images the folder run does, with the same coefficients,
and the two runs can be compared frame for frame. The one difference is librealsense's depth-to-colour
alignment, which is applied to every frameset as for a real camera: between two identical cameras it is the
identity in exact arithmetic, but its float rounding moves some rows of depth pixels by one (and leaves a few
rows empty), changing 1-2 % of them.
"""

from __future__ import annotations

import hashlib
import subprocess
import sys
import threading
import time
from dataclasses import replace
from importlib.util import find_spec
from pathlib import Path

import numpy as np
import pytest

from pow3rmap.errors import CalibrationError, DatasetError
from pow3rmap.io.datasets import claiming_source, open_input, open_sequence
from pow3rmap.io.datasets import realsense_files
from pow3rmap.runner import default_run_name
from pow3rmap.testing import REPO, SHARED_DATA

TUM = SHARED_DATA / "tum_fr1_rpy_first30"

FRAMES = 15  # half of the shared sequence keeps each run to a few seconds

requires_rs = pytest.mark.skipif(find_spec("pyrealsense2") is None,
                                 reason="pyrealsense2 is not installed (extra: realsense)")
requires_tum = pytest.mark.skipif(not TUM.is_dir(), reason=f"shared data {TUM} is not there")


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """TUM fr1/rpy's first `FRAMES` frames as a RealSense recording (about 8 MB, half a second to write)."""
    if find_spec("pyrealsense2") is None:
        pytest.skip("pyrealsense2 is not installed (extra: realsense)")
    if not TUM.is_dir():
        pytest.skip(f"shared data {TUM} is not there")
    from pow3rmap.io.datasets.realsense_record import write_recording

    path = tmp_path_factory.mktemp("realsense") / "fr1_rpy.db3"
    assert write_recording(path, open_sequence(TUM, max_frames=FRAMES), depth_units=0.0002) == FRAMES
    return path


def _pow3rmap(*args, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pow3rmap", *map(str, args)], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


def _trajectory(path: Path) -> np.ndarray:
    """(N, 8) stamp, t, q rows of a TUM trajectory file."""
    return np.loadtxt(path, comments="#", ndmin=2)


# ------------------------------------------------------------------------------------------------
# The goal: a recording reproduces the folder's run


@requires_rs
@requires_tum
def test_a_run_on_the_recording_reproduces_the_folder_run(recording, tmp_path):
    folder = _pow3rmap("run", TUM, "--no-mesh", "--max-frames", FRAMES, "-q", "--out", tmp_path / "folder")
    played = _pow3rmap("run", recording, "--no-mesh", "--max-frames", FRAMES, "-q", "--out", tmp_path / "recording")
    assert folder.returncode == 0, folder.stderr
    assert played.returncode == 0, played.stderr
    expected = _trajectory(tmp_path / "folder" / "trajectory.txt")
    got = _trajectory(tmp_path / "recording" / "trajectory.txt")
    assert len(got) == len(expected) == FRAMES
    np.testing.assert_allclose(got[:, 0], expected[:, 0], rtol=0, atol=1e-6)  # the recording keeps TUM's stamps
    # Measured 1.02 mm at most (0.36 before ICP weighed depth by its noise, whose weights the few changed far pixels
    # move more; 2 CPU cores); the alignment's 1-2 % of changed depth pixels is all that differs. A wrong frame or
    # stamp would be centimetres off.
    assert np.linalg.norm(got[:, 1:4] - expected[:, 1:4], axis=1).max() < 2e-3
    import json

    summary = json.loads((tmp_path / "recording" / "summary.json").read_text())
    assert summary["format"] == "realsense" and summary["sequence"] == str(recording)


@requires_rs
@requires_tum
def test_opened_frames_match_the_folder(recording):
    folder = open_sequence(TUM, max_frames=FRAMES)
    stream = open_input(recording)
    try:
        assert claiming_source(recording).name == "realsense" and stream.format == "realsense"
        assert not stream.live and stream.gt_poses is None and stream.gt_path is None
        assert len(stream) == FRAMES  # from the recording's topic table, before any frame is read
        # Intrinsics, distortion and depth scale from the recording's streams (float32 there, TUM's decimals back).
        assert stream.calibration == replace(folder.calibration, width=640, height=480)
        assert stream.out_shape == folder.out_shape == (384, 512)
        np.testing.assert_array_equal(stream.K, folder.K)
        agreeing, pixels = 0, 0
        for read in stream.reads():
            frame, expected = read.frame, folder[read.position]
            assert read.error is None and frame.index == expected.index == read.position
            assert abs(frame.timestamp - expected.timestamp) < 1e-6
            assert frame.rgb.dtype == np.uint8 and frame.depth.dtype == np.float32 and frame.pose_gt is None
            np.testing.assert_array_equal(frame.rgb, expected.rgb)  # colour is stored losslessly and not aligned
            np.testing.assert_array_equal(frame.K, expected.K)
            close = np.abs(frame.depth - expected.depth) <= 2e-4
            # Per frame 97.96-99.38 % measured: the alignment's rounding (module docstring) grows with the depths.
            assert close.mean() >= 0.975, read.position
            agreeing, pixels = agreeing + int(close.sum()), pixels + close.size
        assert read.position == FRAMES - 1
        assert agreeing / pixels >= 0.98  # 98.7 % measured over the 15 frames
    finally:
        stream.close()


@requires_rs
@requires_tum
def test_stride_and_max_frames_apply(recording):
    stream = open_input(recording, stride=4, max_frames=3)
    try:
        assert len(stream) == 3
        assert [read.frame.index for read in stream.reads()] == [0, 4, 8]
    finally:
        stream.close()
    stream = open_input(recording, stride=4)
    try:
        assert len(stream) == 4 and [read.frame.index for read in stream.reads()] == [0, 4, 8, 12]
    finally:
        stream.close()


@requires_rs
@requires_tum
def test_a_calib_file_overrides_the_recordings_calibration(recording, tmp_path):
    calib = tmp_path / "calib.yaml"
    calib.write_text("fx: 500.0\nfy: 501.0\ncx: 320.0\ncy: 240.0\ndepth_scale: 1000\n")
    stream = open_input(recording, calib=str(calib), max_frames=1)
    try:
        assert (stream.calibration.fx, stream.calibration.depth_scale) == (500.0, 1000.0)
        assert stream.calibration_source == str(calib)
        frame = next(stream.reads()).frame
        # The same raw units, read as millimetres instead of fifths of a millimetre.
        reference = open_sequence(TUM, max_frames=1)[0].depth
        assert np.median(frame.depth[frame.depth > 0]) == pytest.approx(5 * np.median(reference[reference > 0]),
                                                                        rel=0.05)
    finally:
        stream.close()


# A ROS 1 bag written by librealsense 2.56 (the last to write them; 2.59 still plays them) with
# `write_recording` from `_tiny_folder`'s four frames, depth_units 0.001:
#   PYTHONPATH=<pyrealsense2 2.56.5 here>:. python -c "from pow3rmap.io.datasets import open_sequence; \
#   from pow3rmap.io.datasets.realsense_record import write_recording; \
#   write_recording('realsense_2.56_tiny.bag', open_sequence('TINY'), depth_units=0.001)"
LEGACY_BAG = Path(__file__).parent / "data" / "realsense_2.56_tiny.bag"


def _tiny_folder(root: Path) -> Path:
    """Four 64x48 frames in the ``folder`` layout (depth in mm, a 4x4 hole in a corner) with a calibration."""
    import cv2

    u, v = np.meshgrid(np.arange(64), np.arange(48))
    for k in range(4):
        rgb = np.stack([(u * 4 + k * 10) % 256, (v * 5) % 256, ((u + v) * 2) % 256], -1).astype(np.uint8)
        depth = (1000 + 10 * u + 5 * v + 100 * k).astype(np.uint16)
        depth[:4, :4] = 0
        cv2.imwrite(str(root / f"{k}_rgb.png"), rgb[..., ::-1])
        cv2.imwrite(str(root / f"{k}_depth.png"), depth)
    (root / "calibration.yaml").write_text("fx: 50.0\nfy: 51.0\ncx: 31.5\ncy: 23.5\ndepth_scale: 1000\n")
    return root


@requires_rs
def test_a_legacy_ros1_bag_plays(tmp_path):
    folder = open_sequence(_tiny_folder(tmp_path), long_side=64)  # 64x48 as recorded: one pixel is one pixel
    assert claiming_source(LEGACY_BAG).name == "realsense"
    stream = open_input(LEGACY_BAG, long_side=64)
    try:
        assert len(stream) == 4  # from the bag's index
        assert stream.calibration == replace(folder.calibration, width=64, height=48)
        frames = [read.frame for read in stream.reads()]
    finally:
        stream.close()
    # All four (librealsense's pipeline lost the first, 2.56 and 2.59 alike), whole, in order, with their stamps
    # (index / 30 s in a folder).
    assert [round(frame.timestamp * 30) for frame in frames] == [0, 1, 2, 3]
    for frame in frames:
        expected = folder[round(frame.timestamp * 30)]
        np.testing.assert_array_equal(frame.rgb, expected.rgb)
        # This depth changes by 10 mm per column, so the alignment's rounding (module docstring) shows: 12 % of the
        # pixels moved by one or emptied (measured 87.6-87.8 % equal), each an empty one or a neighbour's value.
        same = np.isclose(frame.depth, expected.depth, rtol=0, atol=1e-6)
        neighbour = frame.depth == 0
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                neighbour |= np.isclose(frame.depth, np.roll(expected.depth, (dy, dx), axis=(0, 1)), rtol=0, atol=1e-6)
        assert same.mean() >= 0.85 and neighbour.mean() >= 0.995


# ------------------------------------------------------------------------------------------------
# Every frame, every time: the sensors, the pairing, the alignment


def _plays(path: Path, times: int, **options) -> list[list[tuple]]:
    """(position, stamp, name, digest of the images) of every frame read, per play of ``path``; the last play's
    reader is slower than the player, which must then wait for it."""
    plays = []
    for play in range(times):
        stream = open_input(path, **options)
        try:
            frames = []
            for read in stream.reads():
                frame = read.frame
                digest = hashlib.sha1(frame.rgb.tobytes() + frame.depth.tobytes()).hexdigest()
                frames.append((read.position, frame.timestamp, frame.name, digest))
                if play == times - 1:
                    time.sleep(0.1)  # the stream's queue fills up: librealsense's player waits
            assert stream.unpaired == 0
        finally:
            stream.close()
        plays.append(frames)
    return plays


@requires_rs
@requires_tum
def test_a_recording_plays_every_frame_every_time(recording):
    # librealsense's pipeline gave 14 of these 15 frames in 2 of 7 plays.
    plays = _plays(recording, 5)
    expected = open_sequence(TUM, max_frames=FRAMES).stamps
    assert [len(frames) for frames in plays] == [FRAMES] * 5
    assert all(frames == plays[0] for frames in plays)  # same stamps, same images
    np.testing.assert_allclose([stamp for _, stamp, _, _ in plays[0]], expected, rtol=0, atol=1e-6)
    assert [name for _, _, name, _ in plays[0]] == [f"frame {k}" for k in range(FRAMES)]


@requires_rs
def test_a_legacy_bag_plays_every_frame_every_time():
    plays = _plays(LEGACY_BAG, 5, long_side=64)  # the pipeline gave 3 of its 4 frames, or 1
    assert [len(frames) for frames in plays] == [4] * 5 and all(frames == plays[0] for frames in plays)
    assert [round(stamp * 30) for _, stamp, _, _ in plays[0]] == [0, 1, 2, 3]


@requires_rs
def test_streams_are_paired_by_time_stamp(tmp_path):
    # A camera's depth and colour frames are not stamped alike: pairs are the frames less than half a frame
    # period (16.7 ms at 30 fps) apart. Colour here comes 10 ms after depth, with a lone colour frame first
    # (20 ms before the first depth) and a lone depth frame last.
    t0 = 1.7e12  # ms, host time
    period = 1000.0 / 30
    depth = [(t0 + k * period, np.full((48, 64), 1000 + 100 * k, np.uint16)) for k in range(4)]
    colour = [(t0 - 20.0, np.zeros((48, 64, 3), np.uint8))]
    colour += [(t0 + k * period + 10.0, np.full((48, 64, 3), 10 * (k + 1), np.uint8)) for k in range(3)]
    path = tmp_path / "offset.db3"
    _write_software_recording(path, [("depth", (64, 48), 50.0, depth), ("colour", (64, 48), 50.0, colour)])
    stream = open_input(path, long_side=64)
    try:
        frames = [read.frame for read in stream.reads()]
    finally:
        stream.close()
    assert stream.unpaired == 2  # the first colour frame and the last depth frame
    assert len(frames) == 3
    for k, frame in enumerate(frames):
        assert frame.timestamp == pytest.approx((t0 + k * period + 10.0) / 1000.0, abs=1e-6)  # the colour frame's
        assert np.all(frame.rgb == 10 * (k + 1))
        assert np.median(frame.depth) == pytest.approx(1.0 + 0.1 * k, abs=1e-6)  # depth k with colour k


@requires_rs
def test_depth_of_another_size_is_aligned_to_colour_by_librealsense(tmp_path):
    # Depth 128x96 (fx 100) and colour 64x48 (fx 50) from one place: colour pixel u sees depth columns 2u and
    # 2u+1. The depth rises 2 mm per depth column, so the aligned depth at u is 1000 + 4u or 1002 + 4u mm.
    u = np.arange(128)[None, :].repeat(96, 0)
    depth = [(1.7e12 + k * 1000 / 30, (1000 + 2 * u).astype(np.uint16)) for k in range(2)]
    colour = [(stamp, np.zeros((48, 64, 3), np.uint8)) for stamp, _ in depth]
    path = tmp_path / "sizes.db3"
    _write_software_recording(path, [("depth", (128, 96), 100.0, depth), ("colour", (64, 48), 50.0, colour)])
    stream = open_input(path, long_side=64)
    try:
        assert stream.raw_shape == stream.out_shape == (48, 64)  # the colour camera's
        assert (stream.calibration.fx, stream.calibration.cx) == (50.0, 31.5)
        frames = [read.frame for read in stream.reads()]
    finally:
        stream.close()
    assert len(frames) == 2
    columns = np.arange(64)[None, :]
    for frame in frames:
        millimetres = frame.depth * 1000.0
        assert np.all(np.isclose(millimetres, 1000 + 4 * columns, atol=1e-3)
                      | np.isclose(millimetres, 1002 + 4 * columns, atol=1e-3))


@requires_rs
@requires_tum
def test_a_camera_that_outpaces_the_reader_loses_its_oldest_pairs(recording):
    # A camera cannot wait for the reader: with a full queue its oldest pair goes, and the newest frames are
    # read. A player in real time (the recording's 30 fps) stands for the camera, opened as one (live). The reader
    # takes one pair, then nothing until the camera has sent its last frame (an event: the player stops), so the
    # camera has outpaced it by the whole recording, however loaded the machine.
    from pow3rmap.io.datasets.realsense import QUEUE_FRAMESETS, RealSenseStream, import_pyrealsense2, video_streams
    from pow3rmap.io.datasets.sources import SourceOptions

    rs = import_pyrealsense2()
    context = rs.context()
    device = context.load_device(str(recording))  # real time: librealsense's default for a player
    stream = RealSenseStream(rs, context, device, video_streams(device), "camera", live=True,
                             options=SourceOptions(), frames=0)
    player = device.as_playback()
    numbers = []
    try:
        for read in stream.reads():  # a camera does not end: read up to the recording's last frame
            numbers.append(int(read.frame.name.split()[-1]))
            if numbers[-1] == FRAMES - 1:
                break
            if len(numbers) == 1:
                _wait_for(lambda: player.current_status() == rs.playback_status.stopped, "the camera's last frame")
    finally:
        stream.close()
    assert numbers == sorted(set(numbers)) and numbers[-1] == FRAMES - 1
    assert len(numbers) <= 2 + QUEUE_FRAMESETS  # the first pair, the queue, and one being paired as it filled
    assert stream.dropped >= FRAMES - len(numbers) - stream.unpaired - 1  # at most one lost before the first read
    assert len(numbers) + stream.dropped + stream.unpaired <= FRAMES


def _wait_for(condition, what: str, polls: int = 6000) -> None:
    """Poll ``condition`` every 10 ms until it holds; fail after ``polls`` polls (a minute: a hang, not a pace)."""
    for _ in range(polls):
        if condition():
            return
        time.sleep(0.01)
    raise AssertionError(f"waited a minute for {what}")


# ------------------------------------------------------------------------------------------------
# Stopping


@requires_rs
@requires_tum
def test_close_wakes_a_read_that_waits_for_frames(recording):
    # A paused player stands for a camera that sends nothing: the reader waits for the next pair.
    stream = open_input(recording)
    got, failures = [], []
    two_read, pausing = threading.Event(), threading.Event()

    def read_all():
        try:
            for read in stream.reads():
                got.append(read.position)
                if len(got) == 2:  # the pause comes now, whatever the machine's load: not after the last frame
                    two_read.set()
                    pausing.wait()
        except BaseException as exc:  # noqa: BLE001 - reported by the test below
            failures.append(exc)

    reader = threading.Thread(target=read_all, daemon=True)
    reader.start()
    try:
        assert two_read.wait(timeout=120), "the first two frames were never read"
        # Paused from here, not from the reader: librealsense's pause waits for the frames in flight, which wait
        # for room in the stream's queue, which the reader makes (so it reads on as the pause begins). Those (a
        # few) still arrive: wait until no more come, so that the reader waits for a pair that will not come.
        pausing.set()
        stream.device.as_playback().pause()
        seen, deadline = -1, time.monotonic() + 120  # a hang guard
        while seen != len(got) and time.monotonic() < deadline:
            seen = len(got)
            time.sleep(0.3)
        assert reader.is_alive() and 2 <= len(got) < FRAMES
        stream.close()
        # A paused player never ends a read by itself (only a live camera has a silence limit): a reader that
        # returns was woken by close. The join's limit is reached only by a hang.
        reader.join(timeout=120)
        assert not reader.is_alive()
        assert failures == [] and got == list(range(len(got)))
    finally:
        stream.close()  # again: nothing to do when the test got this far
        reader.join(timeout=5)


@requires_rs
@requires_tum
def test_a_recording_ends_by_itself(recording):
    # The end is seen, not waited out: a player has no silence limit, so a missed end would wait for ever. The
    # reads run on a thread whose join's limit only such a hang reaches.
    stream = open_input(recording)
    reads: list = []
    reader = threading.Thread(target=lambda: reads.extend(stream.reads()), daemon=True)
    try:
        reader.start()
        reader.join(timeout=300)
        assert not reader.is_alive(), "the recording's end was not seen"
        assert len(reads) == FRAMES
    finally:
        stream.close()


# ------------------------------------------------------------------------------------------------
# Bad input: one line, exit 2, nothing written


def _write_software_recording(path: Path, streams) -> None:
    """A recording written by librealsense's recorder from a software device, one sensor per stream.

    ``streams``: per stream (kind "depth" or "colour", (width, height), fx, [(stamp_ms, image), ...]): a pinhole
    camera with fy = fx and the principal point at the image centre, all at one place (identity extrinsics), depth
    in millimetres (depth_units 0.001). The frames are sent in the order of their stamps."""
    import pyrealsense2 as rs

    device = rs.software_device()
    sensors, frames = [], []
    for uid, (kind, (width, height), fx, images) in enumerate(streams):
        depth = kind == "depth"
        sensor = device.add_sensor("Stereo Module" if depth else "RGB Camera")
        intrinsics = rs.intrinsics()
        intrinsics.width, intrinsics.height, intrinsics.fx, intrinsics.fy = width, height, fx, fx
        intrinsics.ppx, intrinsics.ppy, intrinsics.model = (width - 1) / 2, (height - 1) / 2, rs.distortion.none
        stream = rs.video_stream()
        stream.type, stream.index, stream.uid = (rs.stream.depth if depth else rs.stream.color), 0, uid
        stream.width, stream.height, stream.fps, stream.intrinsics = width, height, 30, intrinsics
        stream.bpp, stream.fmt = (2, rs.format.z16) if depth else (3, rs.format.rgb8)
        profile = sensor.add_video_stream(stream).as_video_stream_profile()
        if depth:
            sensor.add_read_only_option(rs.option.depth_units, 0.001)
        sensors.append((sensor, profile))
        frames += [(stamp, uid, number, image) for number, (stamp, image) in enumerate(images)]
    identity = rs.extrinsics()
    identity.rotation, identity.translation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0]
    for _, other in sensors[1:]:
        sensors[0][1].register_extrinsics_to(other, identity)
    recorder = rs.recorder(str(path), device)
    for sensor, profile in sensors:
        sensor.open(profile)
        sensor.start(lambda frame: None)
    for stamp, uid, number, image in sorted(frames, key=lambda f: (f[0], f[1])):
        sensor, profile = sensors[uid]
        frame = rs.software_video_frame()
        frame.pixels = np.ascontiguousarray(image)
        frame.bpp = 2 if image.dtype == np.uint16 else 3
        frame.stride = image.shape[1] * frame.bpp
        frame.timestamp, frame.domain = stamp, rs.timestamp_domain.system_time
        frame.frame_number, frame.profile = number, profile
        sensor.on_video_frame(frame)
    for sensor, _ in sensors:
        sensor.stop()
        sensor.close()
    recorder.pause()
    del recorder


def _write_depth_only(path: Path, *, colour_stream: bool = False) -> None:
    """A two-frame 64x48 recording with a depth stream and no colour stream (or one without any image)."""
    depth = [(1000.0 * (1 + number / 30), np.full((48, 64), 1000, np.uint16)) for number in range(2)]
    colour = [("colour", (64, 48), 50.0, [])] if colour_stream else []
    _write_software_recording(path, [("depth", (64, 48), 50.0, depth), *colour])


def _assert_refused(result: subprocess.CompletedProcess, *words: str) -> None:
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2, result.stderr
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert all(word in lines[0] for word in words), lines[0]


@requires_rs
def test_a_recording_without_colour_is_refused(tmp_path):
    path = tmp_path / "depth_only.db3"
    _write_depth_only(path)
    assert claiming_source(path).name == "realsense"
    result = _pow3rmap("run", path, "--out", tmp_path / "out")
    _assert_refused(result, str(path), "no colour stream", "Depth 64x48 z16", "needs a depth and a colour stream")
    assert not (tmp_path / "out").exists()


@requires_rs
def test_a_recording_without_colour_images_is_refused(tmp_path):
    # The colour stream is declared, but not one colour frame was recorded: no depth image has a partner.
    path = tmp_path / "no_colour_images.db3"
    _write_depth_only(path, colour_stream=True)
    assert realsense_files.image_counts(path) == (2, 0)
    result = _pow3rmap("run", path, "--out", tmp_path / "out")
    _assert_refused(result, str(path), "recording holds 2 depth and 0 colour images; pow3rmap needs both")
    assert not (tmp_path / "out").exists()


@requires_rs
@requires_tum
def test_a_truncated_recording_is_refused(recording, tmp_path):
    data = recording.read_bytes()
    for fraction in (0.5, 0.999):  # the topic table is intact either way: still claimed as a RealSense recording
        path = tmp_path / f"cut_{fraction}.db3"
        path.write_bytes(data[:int(len(data) * fraction)])
        assert claiming_source(path).name == "realsense"
        with pytest.raises(DatasetError, match="truncated"):
            open_input(path)
    result = _pow3rmap("run", path, "--out", tmp_path / "out")
    _assert_refused(result, str(path), "recording is truncated", f"{len(data)}")
    assert not (tmp_path / "out").exists()


@requires_rs
def test_no_camera_is_one_line(tmp_path):
    import pyrealsense2 as rs

    if len(rs.context().query_devices()):
        pytest.skip("a RealSense camera is connected here")
    result = _pow3rmap("run", "realsense://", "--out", tmp_path / "out")
    _assert_refused(result, "realsense://", "no RealSense camera connected")
    with pytest.raises(DatasetError, match="no camera with serial 0123: no RealSense camera connected"):
        open_input("realsense://0123")
    assert not (tmp_path / "out").exists()


def test_without_pyrealsense2_the_error_says_how_to_install_it(monkeypatch):
    from pow3rmap.io.datasets.realsense import import_pyrealsense2

    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # import fails, as when it is not installed
    with pytest.raises(DatasetError, match=r"pip install 'pow3rmap\[realsense\]'"):
        import_pyrealsense2()


# ------------------------------------------------------------------------------------------------
# Claims and the files themselves (no librealsense needed)


def _write_ros1_bag(path: Path, topics: dict[str, int], compression=None) -> None:
    """A ROS 1 bag with ``topics[name]`` std_msgs/String messages per topic, written by `rosbags`."""
    rosbag1 = pytest.importorskip("rosbags.rosbag1", reason="rosbags writes the ROS 1 bags of this test")
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    writer = rosbag1.Writer(path)
    if compression is not None:
        writer.set_compression(getattr(rosbag1.Writer.CompressionFormat, compression))
    writer.open()
    message = store.serialize_ros1(store.types["std_msgs/msg/String"](data="x" * 100), "std_msgs/msg/String")
    for topic, count in topics.items():
        connection = writer.add_connection(topic, "std_msgs/msg/String", typestore=store)
        for number in range(count):
            writer.write(connection, 1_000_000 + number, message)
    writer.close()


def test_claims(tmp_path, monkeypatch):
    claims = __import__("pow3rmap.io.datasets.realsense", fromlist=["SOURCE"]).SOURCE.claims
    assert claims("realsense://") and claims("realsense://0123456789") and claims("RealSense://x")
    other = tmp_path / "other.db3"
    import sqlite3

    with sqlite3.connect(other) as db:  # a ROS 2 bag of something else
        db.execute("CREATE TABLE topics (id INTEGER PRIMARY KEY, name TEXT)")
        db.execute("INSERT INTO topics VALUES (1, '/camera/color/image_raw')")
    (tmp_path / "text.bag").write_text("#ROSBAG V2.0\nnot really\n")
    (tmp_path / "folder.bag").mkdir()
    (tmp_path / "device.txt").write_text("/device_0/ but not a bag")
    for path in (other, tmp_path / "text.bag", tmp_path / "folder.bag", tmp_path / "missing.db3",
                 tmp_path / "device.txt", TUM):
        assert not claims(str(path)), path
        # Not RealSense's: a ROS bag goes to the generic rosbag source, anything else to the folder formats.
        assert getattr(claiming_source(path), "name", None) != "realsense"
    monkeypatch.chdir(tmp_path)
    assert not claims("")


@pytest.mark.parametrize("compression", [None, "LZ4", "BZ2"])
def test_ros1_bags_are_claimed_by_their_topics_and_counted_from_their_index(tmp_path, compression):
    realsense = tmp_path / "camera.bag"
    _write_ros1_bag(realsense, {"/file_version": 1, "/device_0/sensor_0/Depth_0/image/data": 7,
                                "/device_0/sensor_0/Depth_0/image/metadata": 7,
                                "/device_0/sensor_1/Color_0/image/data": 5}, compression)
    assert realsense_files.is_realsense_recording(realsense)
    assert realsense_files.image_counts(realsense) == (7, 5)
    realsense_files.check_complete(realsense)
    cut = tmp_path / "cut.bag"
    data = realsense.read_bytes()
    for size in (len(data) - 10, len(data) // 2):  # part of the index at the end is gone; all of it
        cut.write_bytes(data[:size])
        with pytest.raises(DatasetError, match="truncated or was never closed"):
            realsense_files.check_complete(cut)
    generic = tmp_path / "robot.bag"
    _write_ros1_bag(generic, {"/camera/color/image_raw": 3}, compression)
    assert not realsense_files.is_realsense_recording(generic)  # left to a generic ROS-bag source


def test_image_topics():
    image = realsense_files._is_image_topic
    assert image("/device_0/sensor_0/Depth_0/image/data", "Depth")
    assert image("/device_0/sensor_0/Depth_0/image/data/compressedDepth", "Depth")
    assert image("/device_0/sensor_1/Color_0/image/data/compressed", "Color")
    assert not image("/device_0/sensor_0/Depth_0/image/metadata", "Depth")
    assert not image("/device_0/sensor_1/Color_0/image/data", "Depth")
    assert not image("/camera/Depth_0/image/data", "Depth")


def test_default_run_folder_of_a_camera_url():
    assert default_run_name("realsense://") == "realsense"
    assert default_run_name("realsense://0123") == "realsense-0123"
    assert default_run_name("/data/rec/fr1.db3") == "fr1.db3"
    assert default_run_name("data/rgbd_dataset_freiburg1_rpy/") == "rgbd_dataset_freiburg1_rpy"


# ------------------------------------------------------------------------------------------------
# librealsense's distortion models → OpenCV's


@requires_rs
def test_distortion_models_map_to_opencv():
    import cv2
    import pyrealsense2 as rs

    from pow3rmap.io.datasets.realsense import opencv_distortion

    def intrinsics(model, coeffs):
        i = rs.intrinsics()
        i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = 640, 480, 600.0, 601.0, 318.0, 242.0
        i.model, i.coeffs = model, coeffs
        return i

    assert opencv_distortion(rs, intrinsics(rs.distortion.inverse_brown_conrady, [0.0] * 5)) is None
    tum = [0.2624, -0.9531, -0.0054, 0.0026, 1.1633]
    assert opencv_distortion(rs, intrinsics(rs.distortion.brown_conrady, tum)) == tuple(tum)
    # A D400 colour camera's small inverse Brown-Conrady terms: fitted, and OpenCV then projects as librealsense.
    camera = intrinsics(rs.distortion.inverse_brown_conrady, [-0.055, 0.065, 0.0004, 0.0008, -0.021])
    fitted = opencv_distortion(rs, camera)
    points = np.array([[x, y, 1.0] for x in np.linspace(-0.5, 0.5, 9) for y in np.linspace(-0.38, 0.38, 7)])
    K = np.array([[600.0, 0, 318.0], [0, 601.0, 242.0], [0, 0, 1]])
    opencv, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K, np.array(fitted))
    theirs = np.array([rs.rs2_project_point_to_pixel(camera, list(p)) for p in points])
    assert np.abs(opencv[:, 0] - theirs).max() < 0.05
    # A fisheye lens is not a Brown-Conrady one: refused, asking for --calib.
    fisheye = intrinsics(rs.distortion.kannala_brandt4, [-0.0077, 0.0431, -0.0406, 0.0077, 0.0])  # T265-like
    fisheye.width, fisheye.height, fisheye.fx, fisheye.fy, fisheye.ppx, fisheye.ppy = 848, 800, 285.7, 285.8, 424, 400
    with pytest.raises(CalibrationError, match="px away from any OpenCV .* --calib"):
        opencv_distortion(rs, fisheye)
