"""ROS 1 bags and ROS 2 bags as a source (``rosbag``): ``pow3rmap run recording.bag`` or ``run bag2_folder/``.

What it claims: a ROS 1 ``.bag`` file, a ROS 2 bag folder (``metadata.yaml`` beside ``.db3`` or ``.mcap``
files), or one ``.db3``/``.mcap`` file; not an Intel RealSense recording (a ROS bag whose topics start with
``/device_0/``), which the ``realsense`` source reads.

What it reads (with the ``rosbags`` package, pure Python, the ``ros`` extra):

- a colour topic: ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8) or ``sensor_msgs/CompressedImage``
  (JPEG or PNG, decoded by OpenCV);
- a depth topic, registered to colour at the same size: ``sensor_msgs/Image`` ``16UC1``/``mono16`` (millimetres,
  REP 118; a ``--calib`` file's ``depth_scale`` replaces the 1000) or ``32FC1`` (metres; NaN and ±inf, REP 118's
  "no reading", become 0);
- K and distortion from the ``sensor_msgs/CameraInfo`` in the colour topic's namespace
  (``/camera/rgb/camera_info`` for ``/camera/rgb/image_color`` or ``.../image_color/compressed``), else the
  depth topic's; ``plumb_bob`` and ``rational_polynomial`` are OpenCV's coefficient order. A rectified topic
  (``image_rect...``) is already undistorted: its K is the projection matrix P and it has no distortion.
  ``--calib`` replaces the CameraInfo.

Topics: ``source.color_topic`` / ``source.depth_topic``, or, when unset, the bag's only colour and only depth
image topic (depth: an Image with encoding 16UC1/32FC1/mono16, or a topic whose name contains "depth").

Colour and depth messages are paired by header stamp as TUM's folders are (`tum.associate`, within
`MAX_STAMP_DIFFERENCE_S`); unpaired messages are dropped and counted in one log line. A topic whose header
stamps are all zero (a driver that never sets them) is timed by its record times. ``stride`` and
``max_frames`` apply to the pairs. Opening reads the bag once for the stamps (no image is kept) and decodes
the first pair, so a broken recording fails before anything runs; `RosbagStream.reads` reads it again,
keeping only the messages of pairs not yet yielded.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np

from pow3rmap.errors import CalibrationError, DatasetError, DepthError, ImageReadError, TimestampError
from pow3rmap.frames import Frame, FrameRead
from pow3rmap.io.preprocess import Calibration, ResampledFrames, Resampler, load_calibration_yaml

from .images import decode_image_bytes
from .sequence import validated_sampling
from .sources import SourceOptions, StreamSource
from .tum import MAX_STAMP_DIFFERENCE_S, associate

logger = logging.getLogger(__name__)

NAME = "rosbag"
IMAGE = "sensor_msgs/msg/Image"  # rosbags names ROS 1 types the ROS 2 way too
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
#: Topic prefix of Intel RealSense recordings (the ``realsense`` source's).
REALSENSE_PREFIX = "/device_0/"
ROS2_FILES = (".db3", ".mcap")
INSTALL_HINT = "reading ROS bags needs the rosbags package: pip install 'pow3rmap[ros]'"

#: Colour encodings → (channels, OpenCV conversion to RGB or None).
COLOUR_ENCODINGS = {
    "rgb8": (3, None),
    "bgr8": (3, cv2.COLOR_BGR2RGB),
    "rgba8": (4, cv2.COLOR_RGBA2RGB),
    "bgra8": (4, cv2.COLOR_BGRA2RGB),
    "mono8": (1, cv2.COLOR_GRAY2RGB),
}
#: Depth encodings → pixel type (mono16 is 16UC1 under an image name; both are millimetres by REP 118).
DEPTH_ENCODINGS = {"16UC1": np.dtype(np.uint16), "mono16": np.dtype(np.uint16), "32FC1": np.dtype(np.float32)}
MILLIMETRES = 1000.0
#: CameraInfo distortion models whose coefficients are OpenCV's (k1 k2 p1 p2 k3 [k4 k5 k6]).
OPENCV_MODELS = ("plumb_bob", "rational_polynomial")
# image_transport's sub-topics: a compressed stream's CameraInfo is beside its base topic, not under it.
_TRANSPORTS = ("compressed", "compresseddepth", "theora")


# ----------------------------------------------------------------------------------------------------------
# What a path is, and claims
# ----------------------------------------------------------------------------------------------------------


def bag_kind(path: Path) -> str | None:
    """"ros1" (a ``.bag`` name), "ros2" (a ``.db3``/``.mcap`` name, or a folder holding ``metadata.yaml`` and a
    ``.db3``/``.mcap`` file), else None. Names only, so a missing ``x.bag`` is still a bag (open says it is
    missing)."""
    suffix = path.suffix.lower()
    if suffix == ".bag" and not path.is_dir():
        return "ros1"
    if suffix in ROS2_FILES and not path.is_dir():
        return "ros2"
    if path.is_dir() and (path / "metadata.yaml").is_file():
        if any(p.suffix.lower() in ROS2_FILES for p in path.iterdir()):
            return "ros2"
    return None


def _connection_topics(path: Path, kind: str) -> list[str]:
    """The topics in the bag's connection list, read without reading any message."""
    if kind == "ros1":
        from rosbags.rosbag1 import Reader
    else:
        from rosbags.rosbag2 import Reader
    with Reader(path) as reader:
        return [c.topic for c in reader.connections]


def claims(seq: str) -> bool:
    """Whether ``seq`` is a ROS bag this source reads (never raises): a bag by `bag_kind`, except a RealSense
    recording. A bag whose connection list cannot be read is claimed, so that `open_rosbag` says what is wrong."""
    path = Path(seq)
    kind = bag_kind(path)
    if kind is None:
        return False
    if not path.exists():
        return True
    try:
        topics = _connection_topics(path, kind)
    except Exception:  # noqa: BLE001 - claims never raises: a corrupt bag or a missing rosbags is open's to report
        return True
    return not any(t.startswith(REALSENSE_PREFIX) for t in topics)


# ----------------------------------------------------------------------------------------------------------
# The bag: opening, topics, stamps
# ----------------------------------------------------------------------------------------------------------


def _rosbags(path: Path) -> SimpleNamespace:
    """The parts of rosbags used here, imported now (it is an optional dependency)."""
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise DatasetError(INSTALL_HINT, path=path) from None
    return SimpleNamespace(AnyReader=AnyReader, Stores=Stores, get_typestore=get_typestore)


def _reason(error: BaseException) -> str:
    """An exception as one short line (rosbags' messages may quote message definitions over many lines)."""
    text = " ".join(" ".join(str(a) for a in error.args).split()) or type(error).__name__
    return text if len(text) <= 160 else text[:157] + "..."


def _unreadable(path: Path, error: BaseException) -> DatasetError:
    return DatasetError(f"cannot read the bag ({_reason(error)}); is the file truncated or corrupt?", path=path)


class Bag:
    """An open bag: its topics by message type, and its messages read through rosbags' `AnyReader`.

    Every failure of the reader (a truncated, corrupt or unindexed file) is a `DatasetError` naming the file; a
    message that cannot be deserialised is an `ImageReadError`. What rosbags raises on a damaged file is not a
    closed set (its own errors, but also failed assertions, apsw's and struct's errors), so each call into it
    takes any exception as the bag's; the calls are kept to single statements so that no bug of this module is
    taken for a damaged bag.
    """

    def __init__(self, path: Path):
        self.path = path
        rosbags = _rosbags(path)
        kind = bag_kind(path)
        if not path.exists():
            raise DatasetError("bag does not exist", path=path)
        if kind is None:
            raise DatasetError("not a ROS bag: expected a .bag file, a .db3/.mcap file or a ROS 2 bag folder "
                               "(metadata.yaml with .db3/.mcap files)", path=path)
        # A ROS 2 bag without message definitions (before Iron) is decoded with the standard types.
        store = rosbags.get_typestore(rosbags.Stores.ROS1_NOETIC if kind == "ros1" else rosbags.Stores.LATEST)
        self._reader = rosbags.AnyReader([path], default_typestore=store)
        try:
            self._reader.open()
        except Exception as error:  # noqa: BLE001 - see the class docstring
            raise _unreadable(path, error) from None
        self._open = True

    def topics(self) -> dict[str, str]:
        """{topic: message type} (ROS 2 spelling: ``sensor_msgs/msg/Image``)."""
        return {c.topic: c.msgtype for c in self._reader.connections}

    def messages(self, topics: Sequence[str]) -> Iterator[tuple[str, int, tuple[str, Any]]]:
        """(topic, record time ns, raw message) of ``topics``, in record-time order (the same order every time);
        a raw message is (message type, serialised bytes), for `decode`."""
        connections = [c for c in self._reader.connections if c.topic in topics]
        if not connections:
            return
        stream = self._reader.messages(connections=connections)
        while True:
            try:
                item = next(stream, None)
            except Exception as error:  # noqa: BLE001 - see the class docstring
                raise _unreadable(self.path, error) from None
            if item is None:
                return
            connection, record_ns, data = item
            yield connection.topic, record_ns, (connection.msgtype, data)

    def decode(self, raw: tuple[str, Any], what: str) -> Any:
        """A raw message from `messages` → the message; ``what`` names it in the `ImageReadError` raised when it
        cannot be deserialised."""
        msgtype, data = raw
        try:
            return self._reader.deserialize(data, msgtype)
        except Exception as error:  # noqa: BLE001 - see the class docstring
            raise ImageReadError(f"{what}: message cannot be deserialised ({_reason(error)})", path=self.path) \
                from None

    def first(self, topic: str) -> Any:
        """The first message of ``topic``, deserialised.

        Raises:
            DatasetError: no message, or one that cannot be deserialised.
        """
        with closing(self.messages([topic])) as stream:
            item = next(stream, None)
        if item is None:
            raise DatasetError(f"topic {topic} has no messages", path=self.path)
        try:
            return self.decode(item[2], f"first message of {topic}")
        except ImageReadError as error:
            raise DatasetError(error.rule, path=self.path) from None

    def close(self) -> None:
        if self._open:  # closing twice would raise
            self._open = False
            self._reader.close()


def _header_ns(message: Any) -> int:
    stamp = message.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


# ----------------------------------------------------------------------------------------------------------
# Choosing the topics and the CameraInfo
# ----------------------------------------------------------------------------------------------------------


def _is_depth(topic: str, message: Any) -> bool:
    """A depth image: by its encoding (Image) or, failing that, by its topic's name."""
    encoding = getattr(message, "encoding", "")
    return encoding in DEPTH_ENCODINGS or "depth" in topic.lower()


def _choose(path: Path, kind: str, setting: str, wanted: str | None, candidates: list[str],
            image_topics: list[str]) -> str:
    """The topic named by the setting, or the only candidate; else a one-line error naming the setting."""
    listed = ", ".join(image_topics) or "none"
    if wanted is not None:
        if wanted not in image_topics:
            raise DatasetError(f"{setting}={wanted} is not an image topic of the bag (image topics: {listed})",
                               path=path)
        return wanted
    if len(candidates) == 1:
        return candidates[0]
    found = f"{len(candidates)} {kind} image topics ({', '.join(candidates)})" if candidates else \
        f"no {kind} image topic (image topics: {listed})"
    raise DatasetError(f"{found}; choose one with --set {setting}=TOPIC", path=path)


def choose_topics(bag: Bag, settings: Any) -> tuple[str, str]:
    """(colour topic, depth topic): those of the settings (``source.color_topic``/``depth_topic``), else the
    bag's only colour and only depth image topic (depth by encoding or name; the first message tells)."""
    topics = bag.topics()
    image_topics = sorted(t for t, m in topics.items() if m in (IMAGE, COMPRESSED))
    wanted_colour = getattr(settings, "color_topic", None)
    wanted_depth = getattr(settings, "depth_topic", None)
    detect = wanted_colour is None or wanted_depth is None  # else no message needs reading
    depth = [t for t in image_topics if detect and t != wanted_colour and _is_depth(t, bag.first(t))]
    colour = [t for t in image_topics if t not in depth and t != wanted_depth]
    colour_topic = _choose(bag.path, "colour", "source.color_topic", wanted_colour, colour, image_topics)
    depth_topic = _choose(bag.path, "depth", "source.depth_topic", wanted_depth, depth, image_topics)
    if colour_topic == depth_topic:
        raise DatasetError(f"source.color_topic and source.depth_topic are both {colour_topic}; they must differ",
                           path=bag.path)
    return colour_topic, depth_topic


def _base_topic(topic: str) -> list[str]:
    """An image topic's parts without an image_transport sub-topic (``/camera/rgb/image_color/compressed`` →
    ``["", "camera", "rgb", "image_color"]``)."""
    parts = topic.rstrip("/").split("/")
    return parts[:-1] if len(parts) > 2 and parts[-1].lower() in _TRANSPORTS else parts


def _namespace(topic: str) -> str:
    """The namespace an image topic's CameraInfo lives in (``/camera/rgb`` for ``/camera/rgb/image_color`` and
    for ``/camera/rgb/image_color/compressed``)."""
    return "/".join(_base_topic(topic)[:-1])


def is_rectified(topic: str) -> bool:
    """An ``image_rect...`` topic (image_proc's naming): undistorted already."""
    return "rect" in _base_topic(topic)[-1].lower()


def camera_info_topic(topics: dict[str, str], image_topics: Sequence[str]) -> tuple[str, str] | None:
    """(CameraInfo topic, the image topic it is for): the first of ``image_topics`` (colour, then depth) with a
    ``camera_info`` in its namespace; None when none has one."""
    for image_topic in image_topics:
        candidate = f"{_namespace(image_topic)}/camera_info"
        if topics.get(candidate) == CAMERA_INFO:
            return candidate, image_topic
    return None


def _info_field(info: Any, name: str) -> np.ndarray:
    # ROS 1 spells the matrices K D R P, ROS 2 k d r p.
    value = getattr(info, name, None)
    return np.asarray(value if value is not None else getattr(info, name.upper()), dtype=np.float64)


def calibration_from_camera_info(info: Any, depth_scale: float, rectified: bool) -> Calibration:
    """A `Calibration` at the raw size from a CameraInfo message; ``rectified`` images (``image_rect``) are
    undistorted already, so their K is P's left 3×3 and they have no distortion.

    Raises:
        CalibrationError: an uncalibrated camera (K all zeros), an unknown distortion model or bad values.
    """
    K = _info_field(info, "p").reshape(3, 4)[:, :3] if rectified else _info_field(info, "k").reshape(3, 3)
    if not K.any():
        raise CalibrationError(f"the CameraInfo's {'P' if rectified else 'K'} is all zeros (camera not calibrated)")
    coefficients = _info_field(info, "d")
    distortion = None
    if not rectified and coefficients.any():
        if info.distortion_model not in OPENCV_MODELS:
            raise CalibrationError(f"distortion model {info.distortion_model!r} is not supported "
                                   f"({', '.join(OPENCV_MODELS)})")
        distortion = tuple(float(c) for c in coefficients)
    return Calibration(K[0, 0], K[1, 1], K[0, 2], K[1, 2], depth_scale, distortion,
                       int(info.width) or None, int(info.height) or None)


def _depth_scale(depth_encoding: str) -> float:
    # Float depth is metres and ignores the scale; Calibration needs a positive one all the same.
    return MILLIMETRES if DEPTH_ENCODINGS[depth_encoding].kind == "u" else 1.0


def resolve_bag_calibration(bag: Bag, calib: Any, colour_topic: str, depth_topic: str,
                            depth_encoding: str) -> tuple[Calibration, str]:
    """(raw-size calibration, where it came from): ``calib`` (a YAML file or a `Calibration`) when given, else
    the CameraInfo of the colour topic's namespace, else the depth topic's.

    Raises:
        CalibrationError: no CameraInfo and no ``calib``, or a CameraInfo that is not a usable calibration.
    """
    if isinstance(calib, Calibration):
        return calib, "calib argument"
    if calib is not None:
        return load_calibration_yaml(calib), str(calib)
    topics = bag.topics()
    found = camera_info_topic(topics, (colour_topic, depth_topic))
    if found is None:
        infos = ", ".join(sorted(t for t, m in topics.items() if m == CAMERA_INFO)) or "none in the bag"
        raise CalibrationError(
            f"no sensor_msgs/CameraInfo beside {colour_topic} or {depth_topic} (expected "
            f"{_namespace(colour_topic)}/camera_info; CameraInfo topics: {infos}); pass --calib with a calibration "
            "YAML", path=bag.path)
    info_topic, image_topic = found
    try:
        calibration = calibration_from_camera_info(bag.first(info_topic), _depth_scale(depth_encoding),
                                                   is_rectified(image_topic))
    except CalibrationError as error:
        raise CalibrationError(f"{info_topic}: {error.rule}; pass --calib with a calibration YAML",
                               path=bag.path) from None
    return calibration, f"CameraInfo {info_topic}"


# ----------------------------------------------------------------------------------------------------------
# Decoding images
# ----------------------------------------------------------------------------------------------------------


def _pixels(message: Any, dtype: np.dtype, channels: int, what: str, path: Path) -> np.ndarray:
    """A sensor_msgs/Image's pixels → (H, W) or (H, W, channels) array of ``dtype`` in native byte order (rows
    may be padded to ``step`` bytes; ``is_bigendian`` says the byte order of multi-byte pixels)."""
    height, width, step = int(message.height), int(message.width), int(message.step)
    row_bytes = width * channels * dtype.itemsize
    data = np.frombuffer(message.data, dtype=np.uint8)
    if height < 1 or width < 1 or step < row_bytes or data.size < step * height:
        raise ImageReadError(f"{what}: {width}x{height} {message.encoding} image with step {step} needs "
                             f"{max(step, row_bytes) * height} bytes, the message has {data.size}", path=path)
    rows = data[: step * height].reshape(height, step)[:, :row_bytes]
    order = ">" if message.is_bigendian else "<"
    pixels = np.ascontiguousarray(rows).view(dtype.newbyteorder(order)).reshape(height, width, channels)
    pixels = pixels.astype(dtype, copy=True)  # native order, and writable (the message's buffer is not)
    return pixels[:, :, 0] if channels == 1 else pixels


def decode_colour(message: Any, msgtype: str, what: str, path: Path) -> np.ndarray:
    """A colour Image or CompressedImage → (H, W, 3) uint8 RGB. ``what`` names the message in errors."""
    if msgtype == COMPRESSED:
        if "compresseddepth" in message.format.lower():
            raise ImageReadError(f"{what}: a compressedDepth image is not colour", path=path)
        bgr = decode_image_bytes(bytes(message.data), cv2.IMREAD_COLOR, path, what)
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if message.encoding not in COLOUR_ENCODINGS:
        raise ImageReadError(f"{what}: colour encoding {message.encoding!r} is not one of "
                             f"{', '.join(COLOUR_ENCODINGS)}", path=path)
    channels, conversion = COLOUR_ENCODINGS[message.encoding]
    pixels = _pixels(message, np.dtype(np.uint8), channels, what, path)
    return pixels if conversion is None else cv2.cvtColor(pixels, conversion)


def decode_depth(message: Any, msgtype: str, depth_scale: float, what: str, path: Path) -> np.ndarray:
    """A depth Image → (H, W) float32 metres, 0 = invalid: 16UC1/mono16 divided by ``depth_scale`` (raw units
    per metre), 32FC1 as metres with NaN/±inf (REP 118's no reading) set to 0.

    Raises:
        ImageReadError: a CompressedImage or an unknown encoding. DepthError: negative float depth.
    """
    if msgtype != IMAGE or message.encoding not in DEPTH_ENCODINGS:
        encoding = "compressed" if msgtype != IMAGE else repr(message.encoding)
        raise ImageReadError(f"{what}: depth encoding {encoding} is not one of {', '.join(DEPTH_ENCODINGS)} "
                             "(sensor_msgs/Image)", path=path)
    dtype = DEPTH_ENCODINGS[message.encoding]
    raw = _pixels(message, dtype, 1, what, path)
    if dtype.kind == "u":
        return raw.astype(np.float32) / np.float32(depth_scale)  # as the folder reader does, for equal floats
    depth = np.where(np.isfinite(raw), raw, np.float32(0.0))
    negative = int((depth < 0).sum())
    if negative:
        raise DepthError(f"{what}: {negative} negative depth values; depth must be ≥ 0 metres", path=path)
    return depth


# ----------------------------------------------------------------------------------------------------------
# The stream
# ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Pair:
    """One colour/depth pair: its position in the bag's pairs (``Frame.index``), the two messages' ordinals in
    their topics (0-based, in record order) and the colour stamp (s)."""

    index: int
    colour: int
    depth: int
    stamp: float


def _topic_stamps(bag: Bag, topics: tuple[str, str]) -> dict[str, np.ndarray]:
    """{topic: (N,) int64 stamps ns} of every message of ``topics`` in record order: header stamps, or record
    times for a topic whose header stamps are all zero. A message whose header cannot be decoded is counted
    and dropped (stamp -1: it pairs with nothing)."""
    header = {t: [] for t in topics}
    record = {t: [] for t in topics}
    unreadable = 0
    for topic, record_ns, raw in bag.messages(topics):
        try:
            stamp = _header_ns(bag.decode(raw, topic))
        except ImageReadError:
            stamp, unreadable = -1, unreadable + 1
        header[topic].append(stamp)
        record[topic].append(record_ns)
    if unreadable:
        logger.warning("%s: %d image messages cannot be decoded and are dropped", bag.path, unreadable)
    stamps = {}
    for topic in topics:
        if not header[topic]:
            raise DatasetError(f"topic {topic} has no messages", path=bag.path)
        if not any(s > 0 for s in header[topic]):
            logger.info("%s: %s has no header stamps; its record times are used", bag.path, topic)
            header[topic] = record[topic]
        stamps[topic] = np.array(header[topic], dtype=np.int64)
    return stamps


def _seconds(stamps_ns: np.ndarray) -> np.ndarray:
    # int / int is correctly rounded in Python: the same float64 as the decimal stamp a TUM list holds.
    return np.array([int(ns) / 1_000_000_000 for ns in stamps_ns], dtype=np.float64)


def pair_messages(path: Path, colour_ns: np.ndarray, depth_ns: np.ndarray) -> list[Pair]:
    """Colour and depth messages paired by nearest stamp within `MAX_STAMP_DIFFERENCE_S` (`tum.associate`),
    in colour order; ``colour_ns`` (N,) and ``depth_ns`` (M,) int64 ns, -1 for a message that pairs with nothing.

    Raises:
        TimestampError: no pair at all.
    """
    colour_ok, depth_ok = np.flatnonzero(colour_ns >= 0), np.flatnonzero(depth_ns >= 0)
    colour_s = _seconds(colour_ns[colour_ok])
    matched = associate(colour_s, _seconds(depth_ns[depth_ok]), MAX_STAMP_DIFFERENCE_S)
    if not matched:
        raise TimestampError(f"no colour message has a depth message within {MAX_STAMP_DIFFERENCE_S} s",
                             path=path)
    colour_left, depth_left = len(colour_ns) - len(matched), len(depth_ns) - len(matched)
    if colour_left or depth_left:
        logger.info("%s: %d colour and %d depth messages have no partner within %.2f s and are dropped",
                    path, colour_left, depth_left, MAX_STAMP_DIFFERENCE_S)
    return [Pair(i, int(colour_ok[c]), int(depth_ok[d]), float(colour_s[c])) for i, (c, d) in enumerate(matched)]


def raw_pairs(bag: Bag, topics: tuple[str, str], pairs: Sequence[Pair]) -> Iterator[tuple[int, Any, Any]]:
    """(position, raw colour message, raw depth message) of each of ``pairs`` in order, from one pass over the
    bag's ``topics`` (colour, depth); only messages of pairs not yet given are held (a pair's two messages are
    close in record time). Stops reading after the last pair."""
    if not pairs:
        return
    colour_topic, depth_topic = topics
    wanted = {colour_topic: {p.colour: n for n, p in enumerate(pairs)},
              depth_topic: {p.depth: n for n, p in enumerate(pairs)}}
    ordinals = {colour_topic: -1, depth_topic: -1}
    pending: dict[int, dict[str, Any]] = {}  # position → the messages of it read so far
    position = 0  # the next pair to give
    for topic, _, raw in bag.messages(topics):
        ordinals[topic] += 1
        held = wanted[topic].get(ordinals[topic])
        if held is None:
            continue
        pending.setdefault(held, {})[topic] = raw
        while len(pending.get(position, ())) == 2:
            both = pending.pop(position)
            yield position, both[colour_topic], both[depth_topic]
            position += 1
            if position == len(pairs):
                return
    raise DatasetError(f"pair {position} was in the bag when it was opened but is not there now", path=bag.path)


def decode_pair(bag: Bag, topics: tuple[str, str], pair: Pair, colour_raw: Any, depth_raw: Any,
                depth_scale: float) -> tuple[str, np.ndarray, np.ndarray]:
    """(name, (H, W, 3) uint8 RGB, (H, W) float32 metres) of a pair's raw messages, at the bag's size; the name
    (colour topic and stamp) is the frame's, for messages.

    Raises:
        ImageReadError, DepthError: a message that cannot be decoded, or depth not at colour's size.
    """
    what = f"{topics[0]} at {pair.stamp:.6f} s"
    rgb = decode_colour(bag.decode(colour_raw, what), colour_raw[0], what, bag.path)
    depth_what = f"{topics[1]} paired with {what}"
    depth = decode_depth(bag.decode(depth_raw, depth_what), depth_raw[0], depth_scale, depth_what, bag.path)
    if depth.shape != rgb.shape[:2]:
        raise DepthError(f"{what}: depth image is {depth.shape[1]}x{depth.shape[0]} but colour is "
                         f"{rgb.shape[1]}x{rgb.shape[0]}; depth must be registered to colour at the same size",
                         path=bag.path)
    return what, rgb, depth


class RosbagStream(ResampledFrames):
    """A ROS bag's colour/depth pairs as `Frame`s at network resolution (a `FrameStream`). Build it with
    `open_rosbag`.

    Attributes:
        path: the bag. format: "rosbag". live: False (a recording is read as fast as it is asked for).
        colour_topic, depth_topic: the topics read.
        calibration: raw-size `Calibration`; ``calibration_source`` says where it came from.
        raw_shape, out_shape: (H, W) of the bag's images and of every frame. K: (3, 3) float64 at ``out_shape``.
        stamps: (N,) float64 seconds of the kept pairs (colour stamps).
        gt_poses, gt_path: None (a bag holds no ground truth this reader knows).
    """

    format = NAME
    live = False
    gt_path = None
    gt_poses = None

    def __init__(self, bag: Bag, topics: tuple[str, str], pairs: list[Pair], calibration: Calibration,
                 calibration_source: str, resampler: Resampler):
        self.path = bag.path
        self.colour_topic, self.depth_topic = topics
        self.calibration = calibration
        self.calibration_source = calibration_source
        self._bag = bag
        self._pairs = pairs
        self._resampler = resampler
        stamps = np.array([p.stamp for p in pairs], dtype=np.float64)
        stamps.flags.writeable = False
        self.stamps = stamps

    def __len__(self) -> int:
        return len(self._pairs)

    def frame(self, position: int, colour_raw: Any, depth_raw: Any) -> Frame:
        """The kept pair at ``position`` from its raw messages (`raw_pairs`): decoded, checked, resampled.

        Raises:
            ImageReadError, DepthError: a message that cannot be decoded, or a size other than the first pair's.
        """
        pair = self._pairs[position]
        topics = (self.colour_topic, self.depth_topic)
        what, rgb, depth = decode_pair(self._bag, topics, pair, colour_raw, depth_raw, self.calibration.depth_scale)
        if rgb.shape[:2] != self.raw_shape:
            raise ImageReadError(f"{what}: colour image is {rgb.shape[1]}x{rgb.shape[0]}, but the first pair's is "
                                 f"{self.raw_shape[1]}x{self.raw_shape[0]}; all frames must have one size",
                                 path=self.path)
        return Frame(index=pair.index, timestamp=pair.stamp, rgb=self._resampler.rgb(rgb),
                     depth=self._resampler.depth(depth), K=self.K, pose_gt=None, name=what)

    def reads(self) -> Iterator[FrameRead]:
        """Every kept pair in order as `FrameRead` items; a pair that cannot be decoded is an item with its error
        (the run skips it). A bag that stops being readable raises `DatasetError`."""
        for position, colour_raw, depth_raw in raw_pairs(self._bag, (self.colour_topic, self.depth_topic),
                                                         self._pairs):
            try:
                yield FrameRead(position, self.frame(position, colour_raw, depth_raw))
            except (ImageReadError, DepthError) as error:
                yield FrameRead(position, None, error)

    def close(self) -> None:
        """Release the bag's files (a second call does nothing)."""
        self._bag.close()

    def __repr__(self) -> str:
        h, w = self.out_shape
        return (f"RosbagStream({str(self.path)!r}, {self.colour_topic} + {self.depth_topic}, frames={len(self)}, "
                f"out={w}x{h})")


def _first_encodings(bag: Bag, colour_topic: str, depth_topic: str) -> str:
    """Check that the topics' first messages have encodings this reader knows; the depth encoding."""
    colour = bag.first(colour_topic)
    if bag.topics()[colour_topic] == IMAGE and colour.encoding not in COLOUR_ENCODINGS:
        raise DatasetError(f"{colour_topic}: colour encoding {colour.encoding!r} is not one of "
                           f"{', '.join(COLOUR_ENCODINGS)} (or a JPEG/PNG CompressedImage)", path=bag.path)
    depth = bag.first(depth_topic)
    encoding = getattr(depth, "encoding", None)
    if encoding not in DEPTH_ENCODINGS:
        found = f"encoding {encoding!r}" if encoding is not None else "a CompressedImage"
        raise DatasetError(f"{depth_topic}: depth is {found}, not a sensor_msgs/Image of "
                           f"{', '.join(DEPTH_ENCODINGS)}", path=bag.path)
    return encoding


def open_rosbag(seq: str | Path, options: SourceOptions) -> RosbagStream:
    """Open a ROS bag for streaming (see the module docstring for what is read).

    Raises:
        ConfigError: stride < 1 or max_frames < 1.
        DatasetError (ImageReadError, DepthError, TimestampError): rosbags missing, a missing, truncated or
            corrupt bag, topics missing or ambiguous, unknown encodings, colour/depth sizes that differ.
        CalibrationError: no CameraInfo and no ``--calib``, or one that is not usable.
        Each message names the bag and the rule.
    """
    validated_sampling(options.stride, options.max_frames)
    bag = Bag(Path(seq))
    try:
        return _open(bag, options)
    except BaseException:
        bag.close()
        raise


def _open(bag: Bag, options: SourceOptions) -> RosbagStream:
    topics = choose_topics(bag, options.settings)
    depth_encoding = _first_encodings(bag, *topics)
    # Before the pass over every message: a bag without a calibration fails at once.
    calibration, source = resolve_bag_calibration(bag, options.calib, *topics, depth_encoding)
    stamps = _topic_stamps(bag, topics)
    pairs = pair_messages(bag.path, stamps[topics[0]], stamps[topics[1]])
    kept = pairs[:: options.stride][: options.max_frames]
    # Decode the first pair now: a broken recording fails before anything runs, and it fixes the size.
    with closing(raw_pairs(bag, topics, kept[:1])) as first:
        _, colour_raw, depth_raw = next(first)
    _, rgb, _ = decode_pair(bag, topics, kept[0], colour_raw, depth_raw, calibration.depth_scale)
    height, width = rgb.shape[:2]
    try:
        resampler = Resampler(width, height, calibration, options.long_side, options.multiple)
    except CalibrationError as error:
        raise CalibrationError(f"{error.rule} (calibration from {source})", path=bag.path) from None
    logger.info("%s: %s + %s, %d pairs (%d kept), calibration from %s", bag.path, *topics, len(pairs), len(kept),
                source)
    return RosbagStream(bag, topics, kept, calibration, source, resampler)


SOURCE = StreamSource(
    name=NAME,
    description="ROS 1 .bag file, ROS 2 bag folder or .db3/.mcap file",
    claims=claims,
    open=open_rosbag,
)
