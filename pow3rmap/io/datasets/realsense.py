"""Intel RealSense cameras (``realsense://``, ``realsense://SERIAL``) and their recordings (``.db3``, ``.bag``).

One `RealSenseStream` reads both: only the opening differs. A camera is started with a depth (z16) and a colour
(rgb8) stream at 640x480, 30 fps; a recording is played by librealsense from the file, as fast as it is read
(not at the recorded pace, so no frame is dropped), with the streams it holds. From then on every frameset goes
the same way: librealsense aligns depth to colour (``rs.align(rs.stream.color)``: the depth image is re-projected
into the colour camera), and the colour camera's intrinsics, its distortion and the depth sensor's depth units
make the `Calibration` of the frames (a ``--calib`` file overrides it). Frames are then resampled to network
resolution exactly as a folder's (`pow3rmap.io.preprocess.Resampler`).

pyrealsense2 is an optional dependency (``pip install 'pow3rmap[realsense]'``), imported when a stream opens.
`pow3rmap.io.datasets.realsense_record.write_recording` writes a recording from a sequence folder through
librealsense's software device and recorder, which is how the playback and the code past the device opening are
tested without a camera.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from pow3rmap.errors import CalibrationError, DatasetError, ImageReadError
from pow3rmap.frames import Frame, FrameRead
from pow3rmap.io.preprocess import Calibration, ResampledFrames, Resampler, load_calibration_yaml

from .realsense_files import check_complete, image_counts, is_realsense_recording
from .sources import SourceOptions, StreamSource

logger = logging.getLogger(__name__)

#: ``SEQ`` of a live camera: ``realsense://`` (the first one connected) or ``realsense://SERIAL``.
SCHEME = "realsense://"
#: Live capture: (width, height) and frames per second of both streams (every D400 camera offers them).
LIVE_SIZE, LIVE_FPS = (640, 480), 30
#: How long one wait for a frameset lasts: `RealSenseStream.close` is seen within this (seconds).
POLL_S = 0.1
#: A camera that sends no frameset for this long has stopped (unplugged, USB reset): seconds.
LIVE_SILENCE_S = 5.0

_INSTALL = "pip install 'pow3rmap[realsense]'"


def import_pyrealsense2():
    """The ``pyrealsense2`` module, or a one-line `DatasetError` saying how to install it."""
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise DatasetError(f"RealSense input needs pyrealsense2, which is not installed: {_INSTALL}") from None
    return rs


def _claims(seq: str) -> bool:
    """Camera URLs always; a ``.db3``/``.bag`` file only when it holds a RealSense device's topics (a generic ROS
    bag is left to a source registered after this one). Never raises."""
    return seq.lower().startswith(SCHEME) or is_realsense_recording(seq)


def open_realsense(seq: str, options: SourceOptions) -> "RealSenseStream":
    """Open a camera URL or a recording. Raises `DatasetError` (one line: the file or URL and the rule)."""
    _validated_sampling(options)
    if seq.lower().startswith(SCHEME):
        return _open_camera(seq, options)
    return _open_recording(Path(seq), options)


SOURCE = StreamSource(name="realsense", description="Intel RealSense camera (realsense://[SERIAL]) or recording "
                      "(.db3, .bag)", claims=_claims, open=open_realsense)


# ------------------------------------------------------------------------------------------------
# Opening: the only part that differs between a camera and a recording


def _open_camera(url: str, options: SourceOptions) -> "RealSenseStream":
    """Start the camera ``url`` names with a depth and a colour stream at `LIVE_SIZE`, `LIVE_FPS`."""
    rs = import_pyrealsense2()
    serial = url[len(SCHEME):].strip("/")
    connected = [device.get_info(rs.camera_info.serial_number) for device in rs.context().query_devices()]
    if not connected:
        wanted = f"no camera with serial {serial}: " if serial else ""
        raise DatasetError(f"{url}: {wanted}no RealSense camera connected")
    if serial and serial not in connected:
        raise DatasetError(f"{url}: no camera with serial {serial} connected (connected: {', '.join(connected)})")
    config = rs.config()
    config.enable_device(serial or connected[0])
    config.enable_stream(rs.stream.depth, *LIVE_SIZE, rs.format.z16, LIVE_FPS)
    config.enable_stream(rs.stream.color, *LIVE_SIZE, rs.format.rgb8, LIVE_FPS)
    pipeline = rs.pipeline()
    try:
        profile = pipeline.start(config)
    except RuntimeError as error:  # busy, or no 640x480@30 mode: librealsense says which
        raise DatasetError(f"{url}: cannot start the camera's depth and colour streams at "
                           f"{LIVE_SIZE[0]}x{LIVE_SIZE[1]}@{LIVE_FPS} ({error})") from None
    try:
        return RealSenseStream(rs, pipeline, profile, url, live=True, options=options,
                               frames=options.max_frames or 0)
    except BaseException:
        pipeline.stop()
        raise


def _open_recording(path: Path, options: SourceOptions) -> "RealSenseStream":
    """Play the recording ``path`` with every stream it holds, as fast as it is read."""
    if not path.is_file():
        raise DatasetError("recording does not exist" if not path.exists() else "a recording must be a file",
                           path=path)
    try:
        check_complete(path)
    except OSError as error:  # no permission, a read error: the file, not pow3rmap
        raise DatasetError(f"cannot read the recording ({error.strerror or error})", path=path) from None
    rs = import_pyrealsense2()
    config = rs.config()
    config.enable_device_from_file(str(path), repeat_playback=False)
    pipeline = rs.pipeline()
    try:
        profile = pipeline.start(config)
    except RuntimeError as error:
        raise DatasetError(f"librealsense cannot play the recording ({error})".replace("\n", " "), path=path) from None
    try:
        # Not real time: the player waits for each frame to be read instead of dropping what is read late.
        # (librealsense's pipeline loses the first frameset of a ROS 1 .bag whatever is done here: see the docs.)
        profile.get_device().as_playback().set_real_time(False)
        counts = image_counts(path)
        total = min(counts) if counts is not None else 0
        frames = -(-total // options.stride)  # ceil: positions 0, stride, 2 stride... below total
        if options.max_frames is not None:
            frames = min(frames, options.max_frames)
        return RealSenseStream(rs, pipeline, profile, str(path), live=False, options=options, frames=frames)
    except BaseException:
        pipeline.stop()
        raise


def _validated_sampling(options: SourceOptions) -> None:
    from .sequence import _validated_sampling as validated  # the rules of a folder, in one place

    validated(options.stride, options.max_frames)


# ------------------------------------------------------------------------------------------------
# The stream: everything past the opening


class RealSenseStream(ResampledFrames):
    """A started librealsense pipeline (a camera or a recording's player) as a `FrameStream`.

    Attributes:
        path: the recording, or the camera URL as a path.
        name: the recording's path or the camera URL, as given.
        format: ``realsense``.
        live: a camera (frames come at its rate), not a recording.
        device: the pyrealsense2 device streamed from (``device.as_playback()`` for a recording).
        calibration: raw-resolution `Calibration` of the aligned frames (the colour camera's) and
            ``calibration_source`` where it came from.
        raw_shape: (H, W) of the colour stream; out_shape: (h, w) of every frame; K: (3, 3) float64 at out_shape.
        gt_poses, gt_path: None (a camera has no ground truth).
    """

    format = "realsense"
    gt_poses = None
    gt_path = None

    def __init__(self, rs, pipeline, profile, name: str, *, live: bool, options: SourceOptions, frames: int):
        self.name = name
        self.path = Path(name)
        self.live = live
        self.device = profile.get_device()
        self._rs = rs
        self._pipeline = pipeline
        self._options = options
        self._frames = frames
        self._where = {} if live else {"path": self.path}  # a file's errors name it; a URL is in the message
        depth, colour = self._streams(profile)
        self._colour_format = colour.format()
        self.calibration, self.calibration_source = self._calibration(depth, colour)
        intrinsics = colour.get_intrinsics()
        try:
            self._resampler = Resampler(intrinsics.width, intrinsics.height, self.calibration, options.long_side,
                                        options.multiple)
        except CalibrationError as error:
            raise CalibrationError(f"{error.rule} (calibration from {self.calibration_source})",
                                   **self._where) from None
        self._align = rs.align(rs.stream.color)
        self._stop = threading.Event()
        self._waiting = threading.Lock()  # held while a read waits on the pipeline, which close() must not stop
        self._stopped = False

    def __len__(self) -> int:
        """Frames a recording gives (from its file, after stride and max_frames); a camera: max_frames, or 0
        when unbounded."""
        return self._frames

    def __repr__(self) -> str:
        h, w = self.out_shape
        return f"RealSenseStream({self.name!r}, live={self.live}, frames={len(self)}, out={w}x{h})"

    # -- opening ---------------------------------------------------------------------------------------------

    def _streams(self, profile):
        """The depth and colour video stream profiles, or a `DatasetError` naming what the source has instead."""
        rs = self._rs
        streams = {s.stream_type(): s.as_video_stream_profile() for s in profile.get_streams()
                   if s.is_video_stream_profile()}
        missing = [what for what, kind in (("depth", rs.stream.depth), ("colour", rs.stream.color))
                   if kind not in streams]
        if missing:
            has = ", ".join(_describe(s) for s in streams.values()) or "no video stream"
            what = "camera" if self.live else "recording"
            raise DatasetError(f"{what} has no {' and no '.join(missing)} stream (it has: {has}); pow3rmap needs a "
                               "depth and a colour stream", **self._where)
        depth, colour = streams[rs.stream.depth], streams[rs.stream.color]
        if depth.format() != rs.format.z16:
            raise DatasetError(f"depth stream is {_describe(depth)}; pow3rmap reads z16 depth", **self._where)
        if colour.format() not in _colour_converters(rs):
            raise DatasetError(f"colour stream is {_describe(colour)}; pow3rmap reads "
                               f"{', '.join(str(f).split('.')[-1] for f in _colour_converters(rs))}", **self._where)
        return depth, colour

    def _calibration(self, depth, colour) -> tuple[Calibration, str]:
        """The colour camera's intrinsics (aligned depth has them) and the depth sensor's units, or ``--calib``."""
        calib = self._options.calib
        if isinstance(calib, Calibration):
            return calib, "the calibration given"
        if calib is not None:
            return load_calibration_yaml(calib), str(calib)
        try:
            units = _float32_decimal(self.device.first_depth_sensor().get_depth_scale())
        except RuntimeError:  # a depth sensor without the depth-units option (librealsense: not supported)
            units = 0.0
        if not units > 0:
            raise CalibrationError("the depth sensor does not give its depth units; give them (depth_scale) with "
                                   "--calib", **self._where)
        intrinsics = colour.get_intrinsics()
        k = [_float32_decimal(v) for v in (intrinsics.fx, intrinsics.fy, intrinsics.ppx, intrinsics.ppy)]
        distortion = opencv_distortion(self._rs, intrinsics)
        source = "the recording's colour stream" if not self.live else "the camera's colour stream"
        return Calibration(*k, 1.0 / units, distortion, intrinsics.width, intrinsics.height), source

    # -- reading ---------------------------------------------------------------------------------------------

    def reads(self) -> Iterator[FrameRead]:
        """Every ``stride``-th frameset with both images, up to ``max_frames``, as `FrameRead` items; ends at the
        end of a recording or when `close` is called."""
        stride, limit = self._options.stride, self._options.max_frames
        position, index = 0, 0
        while limit is None or position < limit:
            frameset = self._next_frameset()
            if frameset is None:
                return
            index += 1
            if (index - 1) % stride:
                continue
            try:
                yield FrameRead(position, self._frame(frameset, index - 1))
            except ImageReadError as error:  # one bad frameset is skipped, as a folder's unreadable image
                yield FrameRead(position, None, error)
            position += 1

    def _next_frameset(self):
        """The next aligned frameset holding depth and colour, or None at the end of a recording or after close.

        Waits `POLL_S` at a time, so that `close` (from another thread) is seen within that."""
        silent_since = time.monotonic()
        while not self._stop.is_set():
            with self._waiting:
                if self._stop.is_set():
                    return None
                arrived, frameset = self._pipeline.try_wait_for_frames(int(POLL_S * 1000))
            if arrived:
                aligned = self._align.process(frameset)
                if aligned.get_depth_frame() and aligned.get_color_frame():
                    return aligned
                continue  # a lone depth or colour frame (its partner was dropped by the camera)
            if not self.live and self._finished():
                return None
            if self.live and time.monotonic() - silent_since > LIVE_SILENCE_S:
                raise DatasetError(f"{self.name}: the camera sent no frame for {LIVE_SILENCE_S:.0f} s "
                                   "(unplugged, or its USB link reset)")
        return None

    def _finished(self) -> bool:
        return self.device.as_playback().current_status() == self._rs.playback_status.stopped

    def _frame(self, frameset, index: int) -> Frame:
        """An aligned frameset → a `Frame` at network resolution (depth in metres, 0 = no depth)."""
        colour, depth = frameset.get_color_frame(), frameset.get_depth_frame()
        rgb = _colour_converters(self._rs)[self._colour_format](np.asanyarray(colour.get_data()))
        raw_depth = np.asanyarray(depth.get_data())
        if rgb.shape[:2] != self.raw_shape or raw_depth.shape != self.raw_shape:
            raise ImageReadError(f"frameset {index} has a {rgb.shape[1]}x{rgb.shape[0]} colour and a "
                                 f"{raw_depth.shape[1]}x{raw_depth.shape[0]} aligned depth image; the stream is "
                                 f"{self.raw_shape[1]}x{self.raw_shape[0]}", **self._where)
        metres = raw_depth.astype(np.float32) / np.float32(self.calibration.depth_scale)
        return Frame(index=index, timestamp=colour.get_timestamp() / 1000.0, rgb=self._resampler.rgb(rgb),
                     depth=self._resampler.depth(metres), K=self.K, pose_gt=None,
                     name=f"frame {colour.get_frame_number()}")

    def close(self) -> None:
        """Stop the pipeline (the camera, or the player and its file). A read waiting for a frameset on another
        thread returns None within `POLL_S`; calling it again does nothing."""
        self._stop.set()
        with self._waiting:  # librealsense must not be stopped under a thread that waits on it
            if self._stopped:
                return
            self._stopped = True
            try:
                self._pipeline.stop()
            except RuntimeError as error:  # already stopped by librealsense (a camera that went away)
                logger.debug("%s: stopping the pipeline: %s", self.name, error)


# ------------------------------------------------------------------------------------------------
# librealsense's conventions → pow3rmap's


def opencv_distortion(rs, intrinsics) -> tuple[float, ...] | None:
    """OpenCV ``(k1, k2, p1, p2, k3)`` of a librealsense stream's distortion, None when it has none.

    librealsense's Brown-Conrady is OpenCV's model, coefficient for coefficient. Its other models (the inverse
    and modified Brown-Conrady of some colour cameras, Kannala-Brandt, F-theta) are fitted: librealsense projects
    a grid of points over the image with its own model, and the five OpenCV coefficients that project them
    the same way are solved for (linear least squares: the model is linear in them). A model that the fit
    misses by more than `MAX_FIT_ERROR_PX` is refused, asking for ``--calib``.
    """
    coefficients = [_float32_decimal(c) for c in intrinsics.coeffs]
    if not any(coefficients) or intrinsics.model == rs.distortion.none:
        return None
    if intrinsics.model == rs.distortion.brown_conrady:
        return tuple(coefficients[:5])
    return _fitted_distortion(rs, intrinsics)


#: Largest projection difference (pixels) between librealsense's model and the OpenCV fit that stands for it.
MAX_FIT_ERROR_PX = 0.05


def _fitted_distortion(rs, intrinsics) -> tuple[float, ...]:
    """OpenCV coefficients fitted to librealsense's projection of a 17x13 grid of points spread over the image."""
    u, v = np.meshgrid(np.linspace(0, intrinsics.width - 1, 17), np.linspace(0, intrinsics.height - 1, 13))
    # Undistorted normalised coordinates that reach the image: the pinhole rays through the grid.
    x = ((u - intrinsics.ppx) / intrinsics.fx).ravel()
    y = ((v - intrinsics.ppy) / intrinsics.fy).ravel()
    projected = np.array([rs.rs2_project_point_to_pixel(intrinsics, [float(a), float(b), 1.0]) for a, b in zip(x, y)])
    xd = (projected[:, 0] - intrinsics.ppx) / intrinsics.fx
    yd = (projected[:, 1] - intrinsics.ppy) / intrinsics.fy
    r2 = x * x + y * y
    # OpenCV: xd = x (1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2 x²), yd alike: linear in k1 k2 p1 p2 k3.
    rows_x = np.stack([x * r2, x * r2 ** 2, 2 * x * y, r2 + 2 * x * x, x * r2 ** 3], axis=1)
    rows_y = np.stack([y * r2, y * r2 ** 2, r2 + 2 * y * y, 2 * x * y, y * r2 ** 3], axis=1)
    A = np.concatenate([rows_x, rows_y])
    b = np.concatenate([xd - x, yd - y])
    coefficients, *_ = np.linalg.lstsq(A, b, rcond=None)
    residual = (A @ coefficients - b).reshape(2, -1) * np.array([[intrinsics.fx], [intrinsics.fy]])
    error = float(np.hypot(*residual).max())
    if error > MAX_FIT_ERROR_PX:
        raise CalibrationError(f"the colour stream's {intrinsics.model} distortion is {error:.2f} px away from any "
                               "OpenCV (k1 k2 p1 p2 k3) model; give the camera's calibration with --calib")
    logger.info("%s distortion fitted by OpenCV coefficients %s (largest difference %.3f px)", intrinsics.model,
                np.round(coefficients, 6).tolist(), error)
    return tuple(float(c) for c in coefficients)


def _float32_decimal(value: float) -> float:
    """librealsense keeps intrinsics and depth units as float32: the shortest decimal that is that float32
    (0.0002 rather than 0.00019999999494757503), i.e. the number that was written."""
    return float(str(np.float32(value)))


def _colour_converters(rs) -> dict:
    """Colour stream format → function of its (H, W, C) or (H, W, 2) uint8 image → (H, W, 3) RGB uint8."""
    import cv2

    return {
        rs.format.rgb8: lambda image: np.ascontiguousarray(image),
        rs.format.bgr8: lambda image: np.ascontiguousarray(image[..., ::-1]),
        rs.format.rgba8: lambda image: np.ascontiguousarray(image[..., :3]),
        rs.format.bgra8: lambda image: np.ascontiguousarray(image[..., 2::-1]),
        rs.format.yuyv: lambda image: cv2.cvtColor(image.reshape(image.shape[0], -1, 2), cv2.COLOR_YUV2RGB_YUYV),
    }


def _describe(stream) -> str:
    """``Depth 640x480 z16`` for messages."""
    return f"{stream.stream_name()} {stream.width()}x{stream.height()} {str(stream.format()).split('.')[-1]}"
