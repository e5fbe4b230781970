"""`write_bag`: a sequence folder as a ROS 1 or ROS 2 bag, written with rosbags' writers.

The bag holds what a ROS RGB-D driver publishes: colour as ``sensor_msgs/Image`` rgb8 on ``/camera/rgb/image_color``,
depth as 32FC1 metres (or 16UC1 millimetres) on ``/camera/depth/image``, and the folder's raw calibration as the
colour camera's ``sensor_msgs/CameraInfo`` (``plumb_bob``: OpenCV's k1 k2 p1 p2 k3). Each frame keeps its time stamp.
A run on the bag (`pow3rmap.io.datasets.rosbag`) therefore reads the folder's frames and calibration, which is how
the bag source is tested, and a way to feed any sequence folder to ROS tools::

    from pow3rmap.io.datasets import open_sequence
    from pow3rmap.io.datasets.rosbag_record import write_bag

    write_bag("fr1_rpy.bag", open_sequence("rgbd_dataset_freiburg1_rpy"), ros=1)   # or a folder, ros=2
    # pow3rmap run fr1_rpy.bag

rosbags is an optional dependency (the ``ros`` extra), imported when a bag is written.
"""

from __future__ import annotations

from decimal import Decimal
from pathlib import Path

import numpy as np

from pow3rmap.errors import DatasetError
from pow3rmap.io.preprocess import Calibration

from .sequence import Sequence

COLOUR_TOPIC = "/camera/rgb/image_color"
DEPTH_TOPIC = "/camera/depth/image"
INFO_TOPIC = "/camera/rgb/camera_info"  # in the colour topic's namespace, where the reader looks for it


def stamp_ns(seconds: float | str) -> int:
    """A time stamp in seconds → integer nanoseconds, exactly as written: decimal text as it reads, a float as its
    shortest decimal form (``repr``), so a stamp read from a list file ("1305031229.764848") comes back from the
    bag as the same float, not one rounded at the nanosecond (float64 holds ~16 digits; such stamps have 16)."""
    text = seconds if isinstance(seconds, str) else repr(float(seconds))
    return int((Decimal(text) * 1_000_000_000).to_integral_value())


class BagWriter:
    """Writes a ROS 1 bag (``ros=1``) or a ROS 2 bag (``ros=2``; SQLite, or MCAP with ``mcap``) message by message;
    a context manager (the file is complete when it exits)."""

    def __init__(self, path: str | Path, ros: int = 1, mcap: bool = False):
        try:
            from rosbags.rosbag1 import Writer as Writer1
            from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
            from rosbags.typesys import Stores, get_typestore
        except ImportError:
            raise DatasetError("writing a ROS bag needs rosbags: pip install 'pow3rmap[ros]'", path=path) from None
        if ros not in (1, 2):
            raise ValueError(f"ros must be 1 or 2, got {ros}")
        self.ros = ros
        self.store = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
        plugin = StoragePlugin.MCAP if mcap else StoragePlugin.SQLITE3
        self.writer = Writer1(Path(path)) if ros == 1 else Writer2(Path(path), version=9, storage_plugin=plugin)
        self.connections: dict[str, object] = {}

    def __enter__(self) -> "BagWriter":
        self.writer.open()
        return self

    def __exit__(self, *exc) -> None:
        self.writer.close()

    def _type(self, name: str):
        return self.store.types[name]

    def header(self, ns: int):
        Header, Time = self._type("std_msgs/msg/Header"), self._type("builtin_interfaces/msg/Time")
        extra = {"seq": 0} if self.ros == 1 else {}
        return Header(stamp=Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id="camera", **extra)

    def write(self, topic: str, msg, record_ns: int) -> None:
        if topic not in self.connections:
            self.connections[topic] = self.writer.add_connection(topic, msg.__msgtype__, typestore=self.store)
        serialise = self.store.serialize_ros1 if self.ros == 1 else self.store.serialize_cdr
        self.writer.write(self.connections[topic], record_ns, serialise(msg, msg.__msgtype__))

    def image(self, topic: str, ns: int, pixels: np.ndarray, encoding: str) -> None:
        """A sensor_msgs/Image of ``pixels`` ((H, W) or (H, W, C), little-endian) stamped ``ns``."""
        data = np.ascontiguousarray(pixels).view(np.uint8).reshape(-1)
        height, width = pixels.shape[:2]
        Image = self._type("sensor_msgs/msg/Image")
        self.write(topic, Image(header=self.header(ns), height=height, width=width, encoding=encoding, is_bigendian=0,
                                step=data.size // height, data=data), ns)

    def compressed(self, topic: str, ns: int, encoded: bytes, fmt: str) -> None:
        """A sensor_msgs/CompressedImage of ``encoded`` bytes (``fmt`` as image_transport writes it)."""
        Compressed = self._type("sensor_msgs/msg/CompressedImage")
        self.write(topic, Compressed(header=self.header(ns), format=fmt,
                                     data=np.frombuffer(encoded, dtype=np.uint8)), ns)

    def camera_info(self, topic: str, ns: int, calibration: Calibration, width: int, height: int,
                    model: str = "plumb_bob") -> None:
        """A sensor_msgs/CameraInfo of ``calibration`` (K, distortion; R = I, P = [K | 0]) for width × height."""
        CameraInfo, Roi = self._type("sensor_msgs/msg/CameraInfo"), self._type("sensor_msgs/msg/RegionOfInterest")
        K = calibration.K()
        P = np.hstack([K, np.zeros((3, 1))])
        d = np.array(calibration.distortion or (), dtype=np.float64)
        matrices = {"d": d, "k": K.reshape(-1), "r": np.eye(3).reshape(-1), "p": P.reshape(-1)}
        if self.ros == 1:
            matrices = {name.upper(): value for name, value in matrices.items()}
        roi = Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        self.write(topic, CameraInfo(header=self.header(ns), height=height, width=width, distortion_model=model,
                                     binning_x=0, binning_y=0, roi=roi, **matrices), ns)


def write_bag(path: str | Path, sequence: Sequence, *, ros: int = 2, depth_encoding: str = "32FC1") -> int:
    """Write every kept frame of ``sequence`` (an opened folder: its stride and max_frames apply) to the bag
    ``path``: a ROS 1 ``.bag`` file (``ros=1``) or a ROS 2 bag folder (``ros=2``). Depth is ``32FC1`` metres
    (exactly the folder reader's) or ``16UC1`` millimetres (rounded). Returns the frames written."""
    if depth_encoding not in ("32FC1", "16UC1"):
        raise ValueError(f"depth_encoding must be 32FC1 or 16UC1, got {depth_encoding!r}")
    height, width = sequence.raw_shape
    with BagWriter(path, ros) as bag:
        bag.camera_info(INFO_TOPIC, stamp_ns(sequence.stamps[0]), sequence.calibration, width, height)
        for position in range(len(sequence)):
            rgb, metres = sequence.raw_images(position)
            ns = stamp_ns(sequence.stamps[position])
            bag.image(COLOUR_TOPIC, ns, rgb, "rgb8")
            if depth_encoding == "16UC1":
                bag.image(DEPTH_TOPIC, ns, np.round(np.nan_to_num(metres) * 1000).astype(np.uint16), "16UC1")
            else:
                bag.image(DEPTH_TOPIC, ns, metres.astype(np.float32), "32FC1")
    return len(sequence)
