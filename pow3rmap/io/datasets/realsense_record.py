"""`write_recording`: a sequence folder as a RealSense recording, written by librealsense itself.

librealsense's software device is a camera whose frames the program supplies; its recorder writes what that
device streams exactly as it writes a real camera's session. A recording written here therefore has the
layout, the topics and the stream descriptions of one from a camera, and plays through the same code
(`pow3rmap.io.datasets.realsense`): this is how pow3rmap tests RealSense input without a camera, and a way to
replay any sequence folder as if it came from one::

    from pow3rmap.io.datasets import open_sequence
    from pow3rmap.io.datasets.realsense_record import write_recording

    write_recording("fr1_rpy.db3", open_sequence("rgbd_dataset_freiburg1_rpy"))
    # pow3rmap run fr1_rpy.db3

Both streams get the sequence's raw calibration (its distortion as librealsense's Brown-Conrady, which is
OpenCV's model), depth being registered to colour in a sequence folder; the frames are its raw images, so a run
on the recording undistorts and resizes them as a run on the folder does.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pow3rmap.errors import CalibrationError, DatasetError, DepthError
from pow3rmap.io.preprocess import Calibration

from .realsense import import_pyrealsense2
from .sequence import Sequence

#: librealsense's Brown-Conrady model has five coefficients (OpenCV's k1 k2 p1 p2 k3).
_RS_COEFFICIENTS = 5
_Z16_MAX = np.iinfo(np.uint16).max


def write_recording(path: str | Path, sequence: Sequence, *, depth_units: float = 0.0002, fps: int = 30) -> int:
    """Write every kept frame of ``sequence`` to the RealSense recording ``path``; returns the frames written.

    Args:
        path: the file to write: ``.db3`` (rosbag2 SQLite) for librealsense 2.58 and later, ``.bag`` (ROS 1) up
            to 2.56; librealsense refuses the other.
        sequence: an opened folder (`open_sequence`; its stride and max_frames apply).
        depth_units: metres per depth unit of the recording's z16 depth (the depth sensor's ``depth_units``
            option); 0.0002 keeps TUM's 1/5000 m exactly, a D400 camera's default is 0.001.
        fps: the frame rate the streams declare.

    Each frame keeps its time stamp (``timestamp``, seconds; the colour and depth image of a frame get the same
    one, so that playback pairs them). Raises `DatasetError` when librealsense cannot write ``path``,
    `DepthError` for depth beyond 65535 units, `CalibrationError` for a distortion librealsense cannot hold.
    """
    rs = import_pyrealsense2()
    height, width = sequence.raw_shape
    intrinsics = _intrinsics(rs, sequence.calibration, width, height)
    device = rs.software_device()
    device.register_info(rs.camera_info.name, "pow3rmap software camera")
    depth_sensor, colour_sensor = device.add_sensor("Stereo Module"), device.add_sensor("RGB Camera")
    depth_profile = _video_stream(rs, depth_sensor, rs.stream.depth, rs.format.z16, 2, 0, intrinsics, fps)
    colour_profile = _video_stream(rs, colour_sensor, rs.stream.color, rs.format.rgb8, 3, 1, intrinsics, fps)
    # Playback reads the depth scale from this option, not from the frames.
    depth_sensor.add_read_only_option(rs.option.depth_units, float(depth_units))
    _register_identity(rs, depth_profile, colour_profile)  # depth is registered to colour: one camera
    try:
        recorder = rs.recorder(str(path), device)
    except RuntimeError as error:  # a wrong extension, an unwritable folder: librealsense's words
        raise DatasetError(f"librealsense cannot write the recording ({error})", path=path) from None
    sensors = ((depth_sensor, depth_profile), (colour_sensor, colour_profile))
    for sensor, profile in sensors:
        sensor.open(profile)
        sensor.start(lambda frame: None)  # the recorder records what the sensors stream; nothing else reads it
    try:
        for position in range(len(sequence)):
            rgb, metres = sequence.raw_images(position)
            stamp_ms = float(sequence.stamps[position]) * 1000.0
            _send(rs, depth_sensor, depth_profile, _depth_units(metres, depth_units, sequence, position), 2,
                  stamp_ms, position, depth_units)
            _send(rs, colour_sensor, colour_profile, rgb, 3, stamp_ms, position)
    finally:
        for sensor, _ in sensors:
            sensor.stop()
            sensor.close()
        recorder.pause()
        del recorder  # the file is complete once the recorder is released
    return len(sequence)


def _intrinsics(rs, calibration: Calibration, width: int, height: int):
    """librealsense intrinsics of a raw-resolution `Calibration` (distortion as Brown-Conrady)."""
    coefficients = list(calibration.distortion or ())
    if any(coefficients[_RS_COEFFICIENTS:]):
        raise CalibrationError(f"librealsense holds 5 distortion coefficients (k1 k2 p1 p2 k3); this calibration has "
                               f"{len(coefficients)}")
    intrinsics = rs.intrinsics()
    intrinsics.width, intrinsics.height = width, height
    intrinsics.fx, intrinsics.fy, intrinsics.ppx, intrinsics.ppy = (calibration.fx, calibration.fy, calibration.cx,
                                                                    calibration.cy)
    intrinsics.model = rs.distortion.brown_conrady if calibration.has_distortion else rs.distortion.none
    intrinsics.coeffs = (coefficients + [0.0] * _RS_COEFFICIENTS)[:_RS_COEFFICIENTS]
    return intrinsics


def _video_stream(rs, sensor, kind, fmt, bytes_per_pixel: int, uid: int, intrinsics, fps: int):
    stream = rs.video_stream()
    stream.type, stream.index, stream.uid = kind, 0, uid
    stream.width, stream.height, stream.fps = intrinsics.width, intrinsics.height, fps
    stream.bpp, stream.fmt, stream.intrinsics = bytes_per_pixel, fmt, intrinsics
    return sensor.add_video_stream(stream).as_video_stream_profile()


def _register_identity(rs, depth_profile, colour_profile) -> None:
    extrinsics = rs.extrinsics()
    extrinsics.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    extrinsics.translation = [0.0, 0.0, 0.0]
    depth_profile.register_extrinsics_to(colour_profile, extrinsics)


def _depth_units(metres: np.ndarray, depth_units: float, sequence: Sequence, position: int) -> np.ndarray:
    """(H, W) float32 metres → (H, W) uint16 depth units (rounded; 0 stays 0)."""
    units = np.rint(metres.astype(np.float64) / depth_units)
    if units.max(initial=0) > _Z16_MAX:
        raise DepthError(f"frame {position}: depth {float(metres.max()):.3f} m is beyond 16 bits of "
                         f"{depth_units} m units; choose larger depth_units", path=sequence.path)
    return units.astype(np.uint16)


def _send(rs, sensor, profile, image: np.ndarray, bytes_per_pixel: int, stamp_ms: float, number: int,
          depth_units: float | None = None) -> None:
    """Stream one image from a software sensor (to the recorder)."""
    frame = rs.software_video_frame()
    # pyrealsense2 copies the buffer when ``pixels`` is set: the frame owns its data, whatever becomes of image.
    frame.pixels = np.ascontiguousarray(image)
    frame.stride, frame.bpp = image.shape[1] * bytes_per_pixel, bytes_per_pixel
    # System time: a sequence's stamps are host (UNIX) time; playback gives each frame back its own stamp.
    frame.timestamp, frame.domain = stamp_ms, rs.timestamp_domain.system_time
    frame.frame_number, frame.profile = number, profile
    if depth_units is not None:
        frame.depth_units = float(depth_units)
    sensor.on_video_frame(frame)
