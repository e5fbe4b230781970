"""Intel RealSense cameras (``realsense://``, ``realsense://SERIAL``) and their recordings (``.db3``, ``.bag``).

One `RealSenseStream` reads both: only the opening differs. A camera is opened with its depth (z16) and colour
(rgb8) streams at 640x480, 30 fps; a recording is loaded as librealsense's playback device, which plays the
file as fast as it is read (not at the recorded pace, so no frame is dropped), with the streams it holds. From
then on everything is the same code: the depth and the colour sensor are started with librealsense's
sensor-level API, both into one queue where their frames are paired by time stamp; librealsense aligns each
pair's depth to colour (``rs.align(rs.stream.color)``: the depth image is re-projected into the colour camera),
and the colour camera's intrinsics, its distortion and the depth sensor's depth units make the `Calibration`
of the frames (a ``--calib`` file overrides it). Frames are then resampled to network resolution exactly as a
folder's (`pow3rmap.io.preprocess.Resampler`).

Why not ``rs.pipeline``: its playback drops framesets nondeterministically (14 of 15 in 2 of 7 plays of the
same recording, 2.59; a ROS 1 bag's first one always). A player starts reading the file as soon as its first
sensor starts, and the frames of a sensor not started yet are lost (colour started 0.5 s before depth: 2 of 15
depth frames came); the pipeline starts its sensors one after another, the likely cause. Here the player is
held (paused) until both sensors are started, and then plays every frame, every time.

pyrealsense2 is an optional dependency (``pip install 'pow3rmap[realsense]'``), imported when a stream opens.
`pow3rmap.io.datasets.realsense_record.write_recording` writes a recording from a sequence folder through
librealsense's software device and recorder, which is how the playback and the code past the device opening are
tested without a camera.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from pow3rmap.errors import CalibrationError, DatasetError, ImageReadError
from pow3rmap.frames import Frame, FrameRead
from pow3rmap.io.preprocess import Calibration, ResampledFrames, Resampler, load_calibration_yaml

from .realsense_files import check_complete, image_counts, is_realsense_recording
from .sequence import validated_sampling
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
    validated_sampling(options.stride, options.max_frames)  # the rules of a folder, in one place
    if seq.lower().startswith(SCHEME):
        return _open_camera(seq, options)
    return _open_recording(Path(seq), options)


SOURCE = StreamSource(name="realsense", description="Intel RealSense camera (realsense://[SERIAL]) or recording "
                      "(.db3, .bag)", claims=_claims, open=open_realsense)


# ------------------------------------------------------------------------------------------------
# Opening: the only part that differs between a camera and a recording


def _open_camera(url: str, options: SourceOptions) -> "RealSenseStream":
    """The camera ``url`` names, with its depth (z16) and colour (rgb8) streams at `LIVE_SIZE`, `LIVE_FPS`."""
    rs = import_pyrealsense2()
    serial = url[len(SCHEME):].strip("/")
    context = rs.context()
    devices = {device.get_info(rs.camera_info.serial_number): device for device in context.query_devices()}
    if not devices:
        wanted = f"no camera with serial {serial}: " if serial else ""
        raise DatasetError(f"{url}: {wanted}no RealSense camera connected")
    if serial and serial not in devices:
        raise DatasetError(f"{url}: no camera with serial {serial} connected (connected: {', '.join(devices)})")
    device = devices[serial] if serial else next(iter(devices.values()))
    wanted = ((rs.stream.depth, rs.format.z16), (rs.stream.color, rs.format.rgb8))
    streams = [(index, sensor, profile) for index, sensor, profile in video_streams(device)
               if (profile.stream_type(), profile.format()) in wanted and profile.fps() == LIVE_FPS
               and _size(profile) == LIVE_SIZE]
    missing = [str(kind).split(".")[-1] for kind, _ in wanted if all(p.stream_type() != kind for _, _, p in streams)]
    if missing:
        raise DatasetError(f"{url}: the camera has no {' and no '.join(missing)} stream at "
                           f"{LIVE_SIZE[0]}x{LIVE_SIZE[1]}@{LIVE_FPS}")
    for sensor in device.query_sensors():
        if sensor.supports(rs.option.global_time_enabled):  # both streams stamped on the host's clock: pairs by time
            sensor.set_option(rs.option.global_time_enabled, 1)
    return RealSenseStream(rs, context, device, streams, url, live=True, options=options,
                           frames=options.max_frames or 0)


def _open_recording(path: Path, options: SourceOptions) -> "RealSenseStream":
    """The player of the recording ``path``, with every video stream it holds, playing as fast as it is read."""
    if not path.is_file():
        raise DatasetError("recording does not exist" if not path.exists() else "a recording must be a file",
                           path=path)
    try:
        check_complete(path)
    except OSError as error:  # no permission, a read error: the file, not pow3rmap
        raise DatasetError(f"cannot read the recording ({error.strerror or error})", path=path) from None
    rs = import_pyrealsense2()
    context = rs.context()
    try:
        device = context.load_device(str(path))
    except RuntimeError as error:
        raise DatasetError(f"librealsense cannot play the recording ({error})".replace("\n", " "), path=path) from None
    # Not real time: the player waits for each frame to be taken instead of dropping what is taken late.
    device.as_playback().set_real_time(False)
    streams = video_streams(device)
    counts = image_counts(path)
    recorded = {profile.stream_type() for _, _, profile in streams}
    if counts is not None and not min(counts) and {rs.stream.depth, rs.stream.color} <= recorded:
        # (a stream that is not there at all is the stream's rule: `RealSenseStream._streams`)
        raise DatasetError(f"recording holds {counts[0]} depth and {counts[1]} colour images; pow3rmap needs both",
                           path=path)
    total = min(counts) if counts is not None else 0
    frames = -(-total // options.stride)  # ceil: positions 0, stride, 2 stride... below total
    if options.max_frames is not None:
        frames = min(frames, options.max_frames)
    return RealSenseStream(rs, context, device, streams, str(path), live=False, options=options, frames=frames)


def video_streams(device) -> list[tuple]:
    """(sensor index, sensor, video stream profile) of every video stream a device offers (a recording's
    player: those it holds)."""
    return [(index, sensor, profile.as_video_stream_profile())
            for index, sensor in enumerate(device.query_sensors()) for profile in sensor.get_stream_profiles()
            if profile.is_video_stream_profile()]


# ------------------------------------------------------------------------------------------------
# The stream: everything past the opening

#: Aligned-to-be framesets (pairs of a depth and a colour frame) waiting to be read. A recording's player waits
#: while it is full; a camera's oldest pair is dropped (and counted) for the newest.
QUEUE_FRAMESETS = 4
#: Frames of one stream waiting for a partner of the other: beyond this the oldest has none and is dropped.
MAX_UNPAIRED = 32


class RealSenseStream(ResampledFrames):
    """A RealSense device (a camera or a recording's player) whose depth and colour sensors stream into one
    queue, as a `FrameStream`.

    The two sensors are started with the chosen depth and colour profiles, both feeding `_on_frame` (on
    librealsense's thread of each stream); frames are paired by time stamp there (within half a frame period:
    librealsense's own rule), and each pair is aligned by librealsense (depth into the colour camera) when it is
    read. A camera and a recording differ past the opening in three things only, each a consequence of what they
    are: a player is held while its sensors start (it reads from the file as soon as the first one starts, and
    would give the frames of the other to nobody), a full queue makes a player wait (a camera's oldest pair is
    dropped instead: it cannot wait), and a player ends.

    Attributes:
        path: the recording, or the camera URL as a path.
        name: the recording's path or the camera URL, as given.
        format: ``realsense``.
        live: a camera (frames come at its rate), not a recording.
        device: the pyrealsense2 device streamed from (``device.as_playback()`` for a recording).
        calibration: raw-resolution `Calibration` of the aligned frames (the colour camera's) and
            ``calibration_source`` where it came from.
        raw_shape: (H, W) of the colour stream; out_shape: (h, w) of every frame; K: (3, 3) float64 at out_shape.
        unpaired: frames that found no partner of the other stream so far (logged when the stream closes).
        dropped: a camera's pairs dropped because reading fell behind (logged when the stream closes).
        gt_poses, gt_path: None (a camera has no ground truth).
    """

    format = "realsense"
    gt_poses = None
    gt_path = None

    def __init__(self, rs, context, device, streams, name: str, *, live: bool, options: SourceOptions, frames: int):
        """``streams``: (sensor index, sensor, video stream profile) of every stream the device offers to choose
        the depth and the colour stream from."""
        self.name = name
        self.path = Path(name)
        self.live = live
        self.device = device
        self._rs = rs
        self._context = context  # the device's context lives as long as the stream
        self._options = options
        self._frames = frames
        self._where = {} if live else {"path": self.path}  # a file's errors name it; a URL is in the message
        self._depth, self._colour = self._streams(streams)
        depth, colour = self._depth[2], self._colour[2]
        self._colour_format = colour.format()
        self.calibration, self.calibration_source = self._calibration(colour)
        try:
            self._resampler = Resampler(colour.width(), colour.height(), self.calibration, options.long_side,
                                        options.multiple)
        except CalibrationError as error:
            raise CalibrationError(f"{error.rule} (calibration from {self.calibration_source})",
                                   **self._where) from None
        # librealsense pairs two streams' frames when their stamps are less than half a frame period apart.
        self._tolerance_ms = 500.0 / max(depth.fps(), colour.fps(), 1)
        self._align = _Aligner(rs)
        self._cond = threading.Condition()  # guards everything below up to _failure
        self._unpaired_frames = {rs.stream.depth: deque(), rs.stream.color: deque()}
        self._pairs: deque = deque()
        self._in_callbacks = 0
        self._stop = False
        self._failure: BaseException | None = None
        self.unpaired = self.dropped = 0
        self._librealsense = threading.Lock()  # alignment and stopping the sensors: never both at once
        self._sensors: list = []  # opened, to be closed
        self._started: list = []  # started, to be stopped
        self._closed = False
        self._start()

    def __len__(self) -> int:
        """Frames a recording gives (from its file, after stride and max_frames); a camera: max_frames, or 0
        when unbounded."""
        return self._frames

    def __repr__(self) -> str:
        h, w = self.out_shape
        return f"RealSenseStream({self.name!r}, live={self.live}, frames={len(self)}, out={w}x{h})"

    # -- opening ---------------------------------------------------------------------------------------------

    def _streams(self, streams):
        """The (sensor index, sensor, profile) of the depth and of the colour stream, or a `DatasetError` naming
        what the source has instead."""
        rs = self._rs
        chosen = {}
        for stream in streams:
            chosen.setdefault(stream[2].stream_type(), stream)  # the first of each kind (a recording has one)
        missing = [what for what, kind in (("depth", rs.stream.depth), ("colour", rs.stream.color))
                   if kind not in chosen]
        what = "camera" if self.live else "recording"
        if missing:
            has = ", ".join(_describe(profile) for _, _, profile in streams) or "no video stream"
            raise DatasetError(f"{what} has no {' and no '.join(missing)} stream (it has: {has}); pow3rmap needs a "
                               "depth and a colour stream", **self._where)
        depth, colour = chosen[rs.stream.depth], chosen[rs.stream.color]
        if depth[2].format() != rs.format.z16:
            raise DatasetError(f"depth stream is {_describe(depth[2])}; pow3rmap reads z16 depth", **self._where)
        if colour[2].format() not in _colour_converters(rs):
            raise DatasetError(f"colour stream is {_describe(colour[2])}; pow3rmap reads "
                               f"{', '.join(str(f).split('.')[-1] for f in _colour_converters(rs))}", **self._where)
        return depth, colour

    def _calibration(self, colour) -> tuple[Calibration, str]:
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

    def _start(self) -> None:
        """Open the sensors of the depth and the colour stream and start both into `_on_frame`."""
        profiles: dict[int, tuple] = {}
        for index, sensor, profile in (self._depth, self._colour):  # one sensor may hold both (a D405's)
            profiles.setdefault(index, (sensor, []))[1].append(profile)
        player = None if self.live else self.device.as_playback()
        try:
            if player is not None:
                # A player reads from the file once its first sensor starts; held until all are, no frame of the
                # others goes to nobody (librealsense's pipeline starts them one by one: hence its lost frames).
                player.pause()
            for sensor, wanted in profiles.values():
                sensor.open(wanted)
                self._sensors.append(sensor)
            for sensor in self._sensors:
                sensor.start(self._on_frame)
                self._started.append(sensor)
            if player is not None:
                player.resume()
        except RuntimeError as error:  # busy (a camera another program streams), or a file librealsense refuses
            self.close()
            what = f"{self.name}: cannot start the camera's" if self.live else "cannot start the recording's"
            raise DatasetError(f"{what} depth and colour streams ({error})".replace("\n", " "),
                               **self._where) from None

    # -- librealsense's threads ------------------------------------------------------------------------------

    def _on_frame(self, frame) -> None:
        """A frame of either stream (librealsense's thread of that stream): kept until paired and read."""
        with self._cond:
            self._in_callbacks += 1
        try:
            frame.keep()  # held beyond librealsense's frame pool, which would otherwise run dry while pairs wait
            kind = frame.get_profile().stream_type()
            with self._cond:
                if self._stop:
                    return
                waiting = self._unpaired_frames[kind]
                waiting.append(frame)
                if len(waiting) > MAX_UNPAIRED:  # the other stream has had nothing for this long
                    waiting.popleft()
                    self.unpaired += 1
                self._pair()
                self._cond.notify_all()
                while len(self._pairs) > QUEUE_FRAMESETS and not self._stop:
                    if self.live:  # a camera does not wait: the newest pairs are worth more
                        self._pairs.popleft()
                        self.dropped += 1
                    else:  # the player waits for the reader (it is not real time): no frame is lost
                        self._cond.wait(POLL_S)
        except Exception as error:  # noqa: BLE001 - librealsense would swallow it: the reader raises it instead
            with self._cond:
                self._failure = error
                self._cond.notify_all()
        finally:
            with self._cond:
                self._in_callbacks -= 1
                self._cond.notify_all()

    def _pair(self) -> None:
        """Move the oldest depth and colour frames into `_pairs` while their stamps agree; a frame older than the
        other stream's oldest by more than the tolerance has no partner left and is dropped. Decides only when
        both streams have a frame, so that the pairs depend on the stamps alone, not on the threads' timing."""
        depth, colour = self._unpaired_frames[self._rs.stream.depth], self._unpaired_frames[self._rs.stream.color]
        while depth and colour:
            difference = depth[0].get_timestamp() - colour[0].get_timestamp()
            if abs(difference) <= self._tolerance_ms:
                self._pairs.append((depth.popleft(), colour.popleft()))
            else:
                (depth if difference < 0 else colour).popleft()
                self.unpaired += 1

    def _ended(self) -> bool:
        """A recording's player has given every frame of its file: it stops by itself once the last frame's
        callback has returned."""
        return self.device.as_playback().current_status() == self._rs.playback_status.stopped

    # -- reading ---------------------------------------------------------------------------------------------

    def reads(self) -> Iterator[FrameRead]:
        """Every ``stride``-th pair of a depth and a colour frame, up to ``max_frames``, as `FrameRead` items; ends
        at the end of a recording or when `close` is called."""
        stride, limit = self._options.stride, self._options.max_frames
        position, index = 0, 0
        while limit is None or position < limit:
            pair = self._next_pair()
            if pair is None:
                return
            index += 1
            if (index - 1) % stride:
                continue
            try:
                read = FrameRead(position, self._frame(*pair, index - 1))
            except ImageReadError as error:  # one bad frameset is skipped, as a folder's unreadable image
                read = FrameRead(position, None, error.with_traceback(None))  # whose frames hold the pair
            del pair  # no librealsense frame waits in this generator (see close)
            yield read
            position += 1

    def _next_pair(self):
        """The next (depth, colour) frame pair; None at the end of a recording or after `close`.

        Waits `POLL_S` at a time for the condition, so that `close` (from another thread) is seen within that."""
        silent_since = time.monotonic()
        with self._cond:
            while not self._stop:
                if self._failure is not None:
                    raise self._failure
                if self._pairs:
                    pair = self._pairs.popleft()
                    self._cond.notify_all()  # a player waiting for room goes on
                    return pair
                if not self.live and not self._in_callbacks and self._ended():
                    return None
                if self.live and time.monotonic() - silent_since > LIVE_SILENCE_S:
                    raise DatasetError(f"{self.name}: the camera sent no frame for {LIVE_SILENCE_S:.0f} s "
                                       "(unplugged, or its USB link reset)")
                self._cond.wait(POLL_S)
        return None

    def _frame(self, depth, colour, index: int) -> Frame:
        """A depth and a colour frame → a `Frame` at network resolution (depth aligned to colour, in metres,
        0 = no depth)."""
        with self._librealsense:
            if self._closed:
                raise ImageReadError(f"frameset {index}: the stream was closed", **self._where)
            aligned = self._align(depth, colour)
            colour, depth = aligned.get_color_frame(), aligned.get_depth_frame()
            # Copies: no frame read keeps librealsense's memory (and so its device) alive.
            rgb = _colour_converters(self._rs)[self._colour_format](np.array(colour.get_data()))
            raw_depth = np.array(depth.get_data())
            stamp_s, number = colour.get_timestamp() / 1000.0, colour.get_frame_number()
        if rgb.shape[:2] != self.raw_shape or raw_depth.shape != self.raw_shape:
            raise ImageReadError(f"frameset {index} has a {rgb.shape[1]}x{rgb.shape[0]} colour and a "
                                 f"{raw_depth.shape[1]}x{raw_depth.shape[0]} aligned depth image; the stream is "
                                 f"{self.raw_shape[1]}x{self.raw_shape[0]}", **self._where)
        metres = raw_depth.astype(np.float32) / np.float32(self.calibration.depth_scale)
        return Frame(index=index, timestamp=stamp_s, rgb=self._resampler.rgb(rgb),
                     depth=self._resampler.depth(metres), K=self.K, pose_gt=None, name=f"frame {number}")

    def close(self) -> None:
        """Stop and close the sensors (the camera, or the player and its file). A read waiting for a pair on
        another thread returns None within `POLL_S`; calling it again does nothing."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()  # librealsense's threads waiting for room return: stopping waits for them
        with self._librealsense:  # never under an alignment
            if self._closed:
                return
            self._closed = True
            if not self.live:  # the player stops reading first: no frame is handed to a sensor that stops
                self.device.as_playback().pause()
            for sensor in self._started:
                try:
                    sensor.stop()
                except RuntimeError as error:  # already stopped by librealsense (the end of the file, a camera gone)
                    logger.debug("%s: stopping a sensor: %s", self.name, error)
            for sensor in self._sensors:
                try:
                    sensor.close()
                except RuntimeError as error:
                    logger.debug("%s: closing a sensor: %s", self.name, error)
            with self._cond:
                if not self.live:  # what is left at the end of a file has no partner (a camera's is in flight)
                    self.unpaired += sum(len(frames) for frames in self._unpaired_frames.values())
                for frames in (*self._unpaired_frames.values(), self._pairs):
                    frames.clear()
            # Nothing of librealsense outlives the stream: a device destroyed late (at interpreter exit, by the
            # garbage collector on one of its own threads) aborts the process.
            self._sensors, self._started, self._depth, self._colour = [], [], None, None
            self._align = self.device = self._context = None
        if self.unpaired:
            logger.info("%s: %d frames had no frame of the other stream within %.1f ms", self.name, self.unpaired,
                        self._tolerance_ms)
        if self.dropped:
            logger.warning("%s: %d framesets dropped: reading fell behind the camera", self.name, self.dropped)


class _Aligner:
    """librealsense's depth-to-colour alignment (``rs.align(rs.stream.color)``) of a depth and a colour frame.

    ``rs.align`` takes a frameset; librealsense makes one (a composite frame) only inside a processing block, so
    a block that puts the two frames together hands the frameset to the alignment."""

    def __init__(self, rs):
        colour = self._colour = []  # the block's function holds this list, not the aligner: no cycle through C++

        def compose(depth, source) -> None:
            source.frame_ready(source.allocate_composite_frame([depth, colour[0]]))

        self._frameset = rs.processing_block(compose)
        self._framesets = rs.frame_queue(1)
        self._frameset.start(self._framesets)
        self._align = rs.align(rs.stream.color)

    def __call__(self, depth, colour):
        """The aligned frameset: the colour frame and the depth re-projected into the colour camera."""
        self._colour.append(colour)
        try:
            self._frameset.invoke(depth)
            frameset = self._framesets.wait_for_frame().as_frameset()
        finally:
            self._colour.clear()
        return self._align.process(frameset)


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


def _size(profile) -> tuple[int, int]:
    """(width, height) of a video stream profile."""
    return profile.width(), profile.height()


def _describe(stream) -> str:
    """``Depth 640x480 z16`` for messages."""
    return f"{stream.stream_name()} {stream.width()}x{stream.height()} {str(stream.format()).split('.')[-1]}"
