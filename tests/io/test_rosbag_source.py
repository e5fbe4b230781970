"""ROS 1 and ROS 2 bags as an input (`pow3rmap.io.datasets.rosbag`): the same frames as the folder they were made
from, topic detection and the settings, and bad recordings refused in one line.

Bags are written here with rosbags' writers: the TUM fr1/rpy frames (colour as decoded from the PNGs, depth as the
folder reader's metres) with a CameraInfo holding the calibration the folder reader uses, or tiny synthetic images.
"""

from __future__ import annotations

import logging
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags", reason="the rosbag source needs the ros extra (pip install 'pow3rmap[ros]')")


from pow3rmap.cli import main  # noqa: E402
from pow3rmap.config import SourceConfig  # noqa: E402
from pow3rmap.errors import DatasetError, ImageReadError  # noqa: E402
from pow3rmap.io.datasets import claiming_source, open_input, open_sequence  # noqa: E402
from pow3rmap.io.datasets.images import read_depth, read_rgb  # noqa: E402
from pow3rmap.io.datasets.rosbag_record import BagWriter as Bag, stamp_ns, write_bag  # noqa: E402
from pow3rmap.io.datasets.tum import parse_stamped_list  # noqa: E402
from pow3rmap.io.preprocess import Calibration  # noqa: E402
from pow3rmap.testing import REPO, SHARED_DATA  # noqa: E402

TUM = SHARED_DATA / "tum_fr1_rpy_first30"
needs_tum = pytest.mark.skipif(not TUM.is_dir(), reason="needs ../shared/data/tum_fr1_rpy_first30")
COLOUR, DEPTH, INFO = "/camera/rgb/image_color", "/camera/depth/image", "/camera/rgb/camera_info"
RUN_FRAMES = 10  # of the 30: enough motion for a trajectory, little enough for a fast test


# ------------------------------------------------------------------------------------------------------------
# Writing bags
# ------------------------------------------------------------------------------------------------------------


def tum_frames(count: int) -> list[tuple[str, np.ndarray, str, np.ndarray]]:
    """The first ``count`` colour and ``count`` depth entries of the TUM lists: (stamp text, RGB uint8) and
    (stamp text, float32 metres exactly as the folder reader computes them)."""
    lines = {name: [ln.split() for ln in (TUM / name).read_text().splitlines() if ln and not ln.startswith("#")]
             for name in ("rgb.txt", "depth.txt")}
    assert len(parse_stamped_list(TUM / "rgb.txt")) >= count
    colour = [(t, read_rgb(TUM / f)) for t, f in lines["rgb.txt"][:count]]
    depth = [(t, read_depth(TUM / f, 5000.0, None)) for t, f in lines["depth.txt"][:count]]
    return [(ct, c, dt, d) for (ct, c), (dt, d) in zip(colour, depth)]


def write_tum_bag(path: Path, ros: int, frames, depth_encoding: str = "32FC1", compressed: bool = False,
                  mcap: bool = False) -> Path:
    """A bag of TUM frames: colour rgb8 (or PNG CompressedImage), depth 32FC1 metres (or 16UC1 millimetres), and
    the folder reader's calibration as the colour camera's CameraInfo."""
    calibration = open_sequence(TUM).calibration
    with Bag(path, ros, mcap) as bag:
        bag.camera_info(INFO, stamp_ns(frames[0][0]), calibration, 640, 480)
        for colour_stamp, rgb, depth_stamp, depth in frames:
            if compressed:
                _, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
                bag.compressed(COLOUR + "/compressed", stamp_ns(colour_stamp), png.tobytes(),
                               "rgb8; png compressed bgr8")
            else:
                bag.image(COLOUR, stamp_ns(colour_stamp), rgb, "rgb8")
            if depth_encoding == "16UC1":
                bag.image(DEPTH, stamp_ns(depth_stamp), np.round(depth * 1000).astype(np.uint16), "16UC1")
            else:
                bag.image(DEPTH, stamp_ns(depth_stamp), depth, "32FC1")
    return path


def small_bag(path: Path, ros: int = 1, frames: int = 3, colour_topics=(COLOUR,), depth_topics=(DEPTH,),
              info: str | None = INFO, colour_size=(48, 64), depth_size=(48, 64), colour_encoding="rgb8",
              depth_encoding="16UC1", stamps_ms=None, depth_offset_ms: float = 1.0) -> Path:
    """A tiny synthetic bag: per frame one message on each topic, 33 ms apart (``stamps_ms`` overrides), depth
    ``depth_offset_ms`` after colour."""
    rng = np.random.default_rng(0)
    calibration = Calibration(50.0, 50.0, 31.5, 23.5, 1000.0)
    start = 1_600_000_000 * 1_000_000_000
    stamps_ms = [33.0 * i for i in range(frames)] if stamps_ms is None else stamps_ms
    channels = {"mono8": 1, "rgba8": 4, "bgra8": 4}.get(colour_encoding, 3)
    with Bag(path, ros) as bag:
        if info is not None:
            bag.camera_info(info, start, calibration, colour_size[1], colour_size[0])
        for ms in stamps_ms:
            ns = start + int(ms * 1e6)
            for topic in colour_topics:
                shape = colour_size + ((channels,) if channels > 1 else ())
                bag.image(topic, ns, rng.integers(0, 255, shape, dtype=np.uint8), colour_encoding)
            for topic in depth_topics:
                depth = rng.integers(500, 4000, depth_size).astype(np.uint16)
                bag.image(topic, ns + int(depth_offset_ms * 1e6), depth, depth_encoding)
    return path


@contextmanager
def logging_restored():
    """`main` gives the pow3rmap logger a handler on the stderr of the moment (capsys's, closed after its test);
    put the logger back, so that later log records do not go to a closed stream."""
    root = logging.getLogger("pow3rmap")
    handlers, level = list(root.handlers), root.level
    try:
        yield
    finally:
        root.handlers, root.level = handlers, level


@pytest.fixture(autouse=True)
def _cli_logging_restored():
    with logging_restored():
        yield


def opened(path: Path, long_side: int = 512, **settings):
    """``path`` opened as `pow3rmap run` opens it, with ``settings`` as the ``source`` section."""
    return open_input(path, long_side=long_side, settings=SourceConfig(**settings))


# ------------------------------------------------------------------------------------------------------------
# The goal: a bag gives the folder's run
# ------------------------------------------------------------------------------------------------------------


def trajectory(run: Path) -> tuple[list[str], np.ndarray]:
    """(timestamp texts, (N, 3) positions) of a run's trajectory.txt."""
    rows = [ln.split() for ln in (run / "trajectory.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    return [r[0] for r in rows], np.array([[float(v) for v in r[1:4]] for r in rows])


def run_cli(seq: Path, out: Path, *extra: str) -> int:
    return main(["-q", "run", str(seq), "--no-mesh", "--max-frames", str(RUN_FRAMES), "--out", str(out), *extra])


@pytest.fixture(scope="module")
def folder_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("folder") / "run"
    with logging_restored():
        assert run_cli(TUM, out) == 0
    return out


@needs_tum
@pytest.mark.parametrize("ros", [1, 2], ids=["ros1", "ros2"])
def test_a_bag_of_the_folders_frames_gives_the_folders_trajectory(ros, tmp_path, folder_run, capsys):
    bag = write_tum_bag(tmp_path / ("tum.bag" if ros == 1 else "tum_ros2"), ros, tum_frames(RUN_FRAMES + 2))
    assert run_cli(bag, tmp_path / "run") == 0, capsys.readouterr().err
    stamps, positions = trajectory(tmp_path / "run")
    folder_stamps, folder_positions = trajectory(folder_run)
    assert stamps == folder_stamps and len(stamps) == RUN_FRAMES
    difference = float(np.abs(positions - folder_positions).max())
    print(f"ROS {ros} bag vs folder: max |Δposition| = {difference:.3g} m over {len(stamps)} frames")
    assert difference <= 1e-6


@needs_tum
def test_write_bag_of_an_opened_folder_gives_the_folders_trajectory(tmp_path, folder_run, capsys):
    # The library's writer: the folder's raw frames, its stamps and its calibration as CameraInfo.
    written = write_bag(tmp_path / "tum_ros2", open_sequence(TUM, max_frames=RUN_FRAMES + 2), ros=2)
    assert written == RUN_FRAMES + 2
    assert run_cli(tmp_path / "tum_ros2", tmp_path / "run") == 0, capsys.readouterr().err
    stamps, positions = trajectory(tmp_path / "run")
    folder_stamps, folder_positions = trajectory(folder_run)
    assert stamps == folder_stamps
    # The same float32 depth and uint8 colour reach the tracker: the same numbers, up to float rounding.
    assert float(np.abs(positions - folder_positions).max()) <= 1e-6


@needs_tum
def test_16uc1_millimetre_depth_is_the_folders_depth_within_half_a_millimetre(tmp_path):
    frames = tum_frames(4)
    bag = opened(write_tum_bag(tmp_path / "mm.bag", 1, frames, depth_encoding="16UC1"))
    folder = open_sequence(TUM, max_frames=4)
    try:
        assert len(bag) == 4 and np.allclose(bag.K, folder.K, rtol=0, atol=1e-12)
        for read, reference in zip(bag.reads(), folder):
            assert read.error is None
            frame = read.frame
            assert frame.timestamp == reference.timestamp and frame.index == reference.index
            np.testing.assert_array_equal(frame.rgb, reference.rgb)
            assert ((frame.depth == 0) == (reference.depth == 0)).all()
            assert np.abs(frame.depth - reference.depth).max() <= 0.0005 + 1e-6
    finally:
        bag.close()


@needs_tum
def test_png_compressed_colour_gives_the_raw_colour_frames(tmp_path):
    frames = tum_frames(3)
    raw = opened(write_tum_bag(tmp_path / "raw.bag", 1, frames))
    # A ROS 2 bag in one .mcap file, read as that file: the other containers are covered on the way.
    mcap = write_tum_bag(tmp_path / "png", 2, frames, compressed=True, mcap=True)
    png = opened(next(mcap.glob("*.mcap")))
    try:
        assert png.colour_topic == COLOUR + "/compressed" and png.calibration == raw.calibration
        for a, b in zip(raw.reads(), png.reads()):
            np.testing.assert_array_equal(a.frame.rgb, b.frame.rgb)
            np.testing.assert_array_equal(a.frame.depth, b.frame.depth)
            assert a.frame.timestamp == b.frame.timestamp
    finally:
        raw.close()
        png.close()


# ------------------------------------------------------------------------------------------------------------
# What is claimed, topics, encodings, pairing
# ------------------------------------------------------------------------------------------------------------


def test_claims_bags_but_not_realsense_recordings_or_folders(tmp_path):
    # A RealSense recording is a ROS bag too: the realsense source, registered first, takes it.
    ros1 = small_bag(tmp_path / "a.bag")
    ros2 = small_bag(tmp_path / "b", ros=2)
    realsense = small_bag(tmp_path / "rs.bag", colour_topics=("/device_0/sensor_1/Color_0/image/data",),
                          depth_topics=("/device_0/sensor_0/Depth_0/image/data",), info=None)
    garbage = tmp_path / "garbage.bag"
    garbage.write_bytes(b"not a bag")
    claimed = {p: getattr(claiming_source(p), "name", None)
               for p in (ros1, ros2, next(ros2.glob("*.db3")), tmp_path / "missing.bag", garbage, realsense,
                         tmp_path, TUM)}
    assert claimed == {ros1: "rosbag", ros2: "rosbag", next(ros2.glob("*.db3")): "rosbag",
                       tmp_path / "missing.bag": "rosbag", garbage: "rosbag", realsense: "realsense", tmp_path: None,
                       TUM: None}


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "rgba8", "bgra8", "mono8"])
def test_colour_encodings_become_rgb(encoding, tmp_path):
    path = small_bag(tmp_path / "c.bag", frames=1, colour_encoding=encoding, colour_size=(48, 64))
    stream = opened(path)
    try:
        frame = next(stream.reads()).frame
    finally:
        stream.close()
    # The bag's pixels, converted by hand, resampled as the reader resamples them.
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as reader:
        connection = next(c for c in reader.connections if c.topic == COLOUR)
        msg = reader.deserialize(next(reader.messages([connection]))[2], connection.msgtype)
    channels = {"mono8": 1, "rgba8": 4, "bgra8": 4}.get(encoding, 3)
    pixels = msg.data.reshape(48, 64, channels)
    expected = {"rgb8": pixels, "bgr8": pixels[..., ::-1], "rgba8": pixels[..., :3], "bgra8": pixels[..., 2::-1],
                "mono8": np.repeat(pixels, 3, axis=2)}[encoding]
    np.testing.assert_array_equal(frame.rgb, stream._resampler.rgb(np.ascontiguousarray(expected)))


def test_32fc1_nan_and_inf_are_no_reading(tmp_path):
    depth = np.full((48, 64), 1.5, dtype=np.float32)
    depth[0, :3] = [np.nan, np.inf, -np.inf]
    with Bag(tmp_path / "f.bag") as bag:
        bag.camera_info(INFO, 10**18, Calibration(50.0, 50.0, 31.5, 23.5, 1000.0), 64, 48)
        bag.image(COLOUR, 10**18, np.zeros((48, 64, 3), np.uint8), "rgb8")
        bag.image(DEPTH, 10**18, depth, "32FC1")
    stream = opened(tmp_path / "f.bag", long_side=64)
    try:
        frame = next(stream.reads()).frame
    finally:
        stream.close()
    assert (frame.depth[0, :3] == 0).all() and np.isfinite(frame.depth).all() and frame.depth[1:].min() == 1.5


def test_topics_are_detected_or_set(tmp_path):
    one = opened(small_bag(tmp_path / "one.bag"))
    one.close()
    assert (one.colour_topic, one.depth_topic) == (COLOUR, DEPTH)
    two = small_bag(tmp_path / "two.bag", colour_topics=(COLOUR, "/camera/rgb/image_mono"))
    with pytest.raises(DatasetError) as info:
        opened(two)
    message = str(info.value)
    assert "two.bag" in message and "source.color_topic" in message and COLOUR in message and "/camera/rgb/image_mono" \
        in message and "\n" not in message
    chosen = opened(two, color_topic="/camera/rgb/image_mono")
    chosen.close()
    assert chosen.colour_topic == "/camera/rgb/image_mono"
    # The depth topic by its encoding alone (no "depth" in the name).
    by_encoding = opened(small_bag(tmp_path / "enc.bag", depth_topics=("/camera/aligned/image_raw",)))
    by_encoding.close()
    assert by_encoding.depth_topic == "/camera/aligned/image_raw"


def test_the_cli_takes_the_topic_settings(tmp_path, capsys):
    two = small_bag(tmp_path / "two.bag", colour_topics=(COLOUR, "/camera/rgb/image_mono"), frames=2)
    assert main(["-q", "run", str(two), "--out", str(tmp_path / "bad"), "--no-mesh"]) == 2
    assert "source.color_topic" in capsys.readouterr().err
    assert main(["-q", "run", str(two), "--out", str(tmp_path / "ok"), "--no-mesh", "--format", "rosbag", "--set",
                 f"source.color_topic={COLOUR}", "--set", f"source.depth_topic={DEPTH}"]) == 0, capsys.readouterr()
    assert (tmp_path / "ok" / "trajectory.txt").is_file()


def test_pairs_within_20_ms_unpaired_dropped_then_stride_and_max_frames(tmp_path, caplog):
    # Depth 1 ms after each colour, except the third frame's, 30 ms after: that colour and that depth go.
    path = tmp_path / "p.bag"
    with Bag(path) as bag:
        bag.camera_info(INFO, 10**18, Calibration(50.0, 50.0, 31.5, 23.5, 1000.0), 64, 48)
        for i in range(7):
            ns = 10**18 + i * 100_000_000
            bag.image(COLOUR, ns, np.full((48, 64, 3), i, np.uint8), "rgb8")
            bag.image(DEPTH, ns + (30 if i == 2 else 1) * 1_000_000, np.full((48, 64), 1000, np.uint16), "16UC1")
    with caplog.at_level(logging.INFO, logger="pow3rmap"):
        every = opened(path)
    every.close()
    assert len(every) == 6
    assert any("1 colour and 1 depth messages have no partner" in r.getMessage() for r in caplog.records)
    sampled = open_input(path, stride=2, max_frames=2)
    try:
        frames = [r.frame for r in sampled.reads()]
    finally:
        sampled.close()
    # Pairs 0, 1, 2(colour 3), 3(4), ...: stride 2 keeps pairs 0 and 2, which hold colour frames 0 and 3.
    assert len(sampled) == 2 and [f.index for f in frames] == [0, 2]
    assert [int(f.rgb[0, 0, 0]) for f in frames] == [0, 3]
    assert frames[1].timestamp == pytest.approx(1e9 + 0.3, abs=1e-6)


def test_calib_file_overrides_the_camera_info(tmp_path):
    calib = tmp_path / "calib.yaml"
    calib.write_text("fx: 40\nfy: 41\ncx: 30\ncy: 22\ndepth_scale: 5000\n")
    stream = open_input(small_bag(tmp_path / "c.bag", frames=1), calib=calib, long_side=64)
    try:
        frame = next(stream.reads()).frame
    finally:
        stream.close()
    assert stream.calibration_source == str(calib) and stream.K[0, 0] == pytest.approx(40.0)
    assert frame.depth.max() < 4000 / 5000 + 1e-6  # the file's depth_scale, not the millimetres


def test_a_rectified_topic_takes_p_and_no_distortion(tmp_path):
    distorted = Calibration(50.0, 50.0, 31.5, 23.5, 1000.0, (0.1, 0.0, 0.0, 0.0, 0.0))
    with Bag(tmp_path / "r.bag") as bag:
        bag.camera_info(INFO, 10**18, distorted, 64, 48)
        bag.image("/camera/rgb/image_rect_color", 10**18, np.zeros((48, 64, 3), np.uint8), "rgb8")
        bag.image(DEPTH, 10**18, np.ones((48, 64), np.uint16), "16UC1")
    stream = opened(tmp_path / "r.bag")
    stream.close()
    assert stream.calibration.distortion is None and stream.calibration_source == f"CameraInfo {INFO}"


def test_a_frame_that_cannot_be_decoded_is_a_read_error(tmp_path):
    with Bag(tmp_path / "d.bag") as bag:
        bag.camera_info(INFO, 10**18, Calibration(50.0, 50.0, 31.5, 23.5, 1000.0), 64, 48)
        for i in range(3):
            ns = 10**18 + i * 33_000_000
            _, png = cv2.imencode(".png", np.zeros((48, 64, 3), np.uint8))
            bag.compressed(COLOUR + "/compressed", ns, png.tobytes()[: 40 if i == 1 else None], "png")
            bag.image(DEPTH, ns, np.ones((48, 64), np.uint16), "16UC1")
    stream = opened(tmp_path / "d.bag")
    try:
        reads = list(stream.reads())
    finally:
        stream.close()
    assert [r.frame is None for r in reads] == [False, True, False]
    assert isinstance(reads[1].error, ImageReadError) and "d.bag" in str(reads[1].error)


def test_without_rosbags_the_error_says_what_to_install(tmp_path, monkeypatch):
    path = small_bag(tmp_path / "x.bag", frames=1)
    monkeypatch.setitem(sys.modules, "rosbags.highlevel", None)  # import now raises ImportError
    with pytest.raises(DatasetError, match=r"pip install 'pow3rmap\[ros\]'"):
        opened(path)


# ------------------------------------------------------------------------------------------------------------
# Bad recordings: one line naming the file and the rule, exit 2, nothing written
# ------------------------------------------------------------------------------------------------------------


def _truncated(path: Path) -> Path:
    small_bag(path, frames=3)
    path.write_bytes(path.read_bytes()[:-300])
    return path


def _corrupt(path: Path) -> Path:
    path.write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 4)
    return path


BAD = {
    "missing topic": (lambda p: small_bag(p), ["--set", "source.depth_topic=/camera/nothing"],
                      "source.depth_topic=/camera/nothing is not an image topic"),
    "no CameraInfo": (lambda p: small_bag(p, info=None), [], "no sensor_msgs/CameraInfo"),
    "sizes disagree": (lambda p: small_bag(p, depth_size=(24, 32)), [], "depth must be registered to colour"),
    "truncated": (_truncated, [], "truncated or corrupt"),
    "corrupt": (_corrupt, [], "truncated or corrupt"),
    "unknown colour encoding": (lambda p: small_bag(p, colour_encoding="yuv422"), [], "colour encoding 'yuv422'"),
    "unknown depth encoding": (lambda p: small_bag(p, depth_encoding="8UC1"), [],
                               "depth is encoding '8UC1'"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_a_bad_recording_is_one_line_exit_2_and_nothing_written(case, tmp_path, capsys):
    make, extra, rule = BAD[case]
    bag = make(tmp_path / "bad_recording.bag")
    out = tmp_path / "out"
    assert main(["-q", "run", str(bag), "--no-mesh", "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert "bad_recording.bag" in err and rule in err and "\n" not in err and "Traceback" not in err, err
    assert not out.exists() or not any(out.iterdir())


def test_a_bad_recording_exits_2_from_the_command(tmp_path):
    bag = _truncated(tmp_path / "cut.bag")
    proc = subprocess.run([sys.executable, "-m", "pow3rmap", "run", str(bag), "--no-mesh", "--out",
                           str(tmp_path / "out")], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "cut.bag" in lines[0] and "truncated or corrupt" in lines[0], proc.stderr
    assert not (tmp_path / "out").exists()
