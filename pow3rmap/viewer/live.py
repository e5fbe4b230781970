"""A live 3D view of a run in the browser (``pow3rmap run --viewer [PORT]``), served by viser.

While the run goes on, the page shows the current camera (a frustum with the frame's image), the camera
path, each keyframe (a small frustum and its confident points), each map-only keyframe (its points: paper
Sec. III-F) and so the growing map. The world is the
first keyframe's camera frame, in OpenCV axes (x right, y down, z forward), so the scene's up is −y.

Tracking must not wait for the page: `LiveViewer.on_step` only keeps references (the step's pose, the frame)
under a lock and wakes a daemon thread. That thread reads the map it `watch`es (its keyframe and map-only
lists: a resumed map's keyframes are there from the start), subsamples their points and makes the viser
calls, at most ``max_rate_hz`` times a second; whatever arrived meanwhile is drawn together, in one update,
because each update makes the page draw for a moment (docs/performance.md measures what that costs).

Each keyframe is a scene node placed at the rigid part (R, t) of its pose, holding its points in its own
camera frame scaled by s, so the page shows s·R·X + t as `recording.py` writes it. A map-only keyframe, whose
pose is its keyframe's times T_kf = (s_f, R_f, t_f), is a child node of its keyframe's: at rotation R_f and
position s·t_f, its points scaled by s·s_f. Moving a keyframe is then one small pose message that moves its
map-only keyframes too: the nodes follow the backend's corrections as they happen, and at `finish` the
final keyframe poses and the final trajectory replace the live ones.

The server binds to 127.0.0.1 unless told otherwise, and it closes with the run (`close`): to look at a
finished map, record it (``pow3rmap view RUN --out FILE.rrd``) or use ``--record``.

viser is an optional extra (``pip install "pow3rmap[viewer-web]"``): it is imported only here.
"""

from __future__ import annotations

import contextlib
import errno
import io
import logging
import socket
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError
from ..geometry.lie import rigid_pose_and_scale
from .recording import keyframe_points, subsample_points

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"  # this machine only: a map of someone's home is not served to the network by default
DEFAULT_PORT = 8080
PATH_CHUNK = 500  # frames per path node: a long path is resent a chunk at a time, not whole on every draw

LIVE_PATH_RGB = (255, 160, 0)  # as the recording's live path
FINAL_PATH_RGB = (0, 200, 255)  # as the recording's final trajectory
CAMERA_RGB = (230, 40, 40)
KEYFRAME_RGB = (40, 90, 230)


def _viser():
    try:
        import viser
    except ImportError:
        raise ConfigError("the live viewer needs viser: pip install \"pow3rmap[viewer-web]\" (or viser)") from None
    return viser


@contextlib.contextmanager
def _quiet():
    """viser prints a banner when its server starts and a line when it stops (through rich, to stdout,
    whatever its ``verbose``); the library never prints, so stdout is set aside around those two calls."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


def check_bindable(host: str, port: int) -> None:
    """Raise `ConfigError` when a server cannot listen on ``host:port``.

    Checked before viser starts because viser answers a port in use by silently taking the next free one,
    and an address it cannot bind by retrying forever.
    """
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise ConfigError(f"cannot serve the live viewer on {host}:{port}: unknown host ({exc.strerror})") from None
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as probe:
        # As asyncio's server does: a port left in TIME_WAIT by a finished run counts as free.
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(address)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise ConfigError(f"port {port} on {host} is in use; choose another (--viewer PORT)") from None
            raise ConfigError(f"cannot serve the live viewer on {host}:{port} ({exc.strerror})") from None


def url_of(host: str, port: int) -> str:
    """The address to open for a server bound to ``host:port`` (the machine's name for a wildcard host)."""
    if host in ("0.0.0.0", "::", ""):
        host = socket.gethostname()
    return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"


def pose_wxyz_position(T_WC: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(4, 4) Sim(3) T_WC → (quaternion w x y z of R, t in metres, scale s), the parts of a scene node pose."""
    from scipy.spatial.transform import Rotation

    rigid, s = rigid_pose_and_scale(T_WC)
    x, y, z, w = Rotation.from_matrix(rigid[:3, :3]).as_quat()
    return np.array([w, x, y, z]), rigid[:3, 3].copy(), s


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def vertical_fov(K: np.ndarray, height: int) -> float:
    """Vertical field of view in radians of intrinsics K (3, 3) for an image ``height`` pixels tall."""
    return float(2.0 * np.arctan2(height / 2.0, K[1, 1]))


@dataclass
class _KeyframeNode:
    """A keyframe on the page: the keyframe, its frame node (placed at R, t), its cloud (scaled by s), the pose
    they were placed at, and its map-only keyframes' nodes (children of the frame node)."""

    keyframe: object
    frame: object
    points: object
    T_WC: np.ndarray
    map_only: list = field(default_factory=list)  # (MapOnlyKeyframe, its frame node, its cloud)


class _Scene:
    """The viser calls: one method per thing on the page. Used by one thread at a time."""

    def __init__(self, server, conf_threshold: float, points_per_keyframe: int, image_stride: int):
        self.server = server
        self.scene = server.scene
        self.conf_threshold = conf_threshold
        self.points_per_keyframe = points_per_keyframe
        self.image_stride = image_stride
        self.scene.set_up_direction("-y")  # OpenCV world: y points down
        # The world is the first keyframe's camera: start behind and above it, looking where it looks.
        server.initial_camera.position = (0.0, -0.5, -1.0)  # metres
        server.initial_camera.look_at = (0.0, 0.0, 2.0)
        server.initial_camera.fov = np.deg2rad(60.0)
        self.status = server.gui.add_markdown("**pow3rmap**: waiting for the first frame")
        self.keyframes: dict[int, _KeyframeNode] = {}  # by id() of the keyframe (held by the node: ids stay unique)
        self.map_only_drawn = 0  # map-only keyframes on the page
        self._names = 0  # node names are never reused, so a removed node cannot be mistaken for a new one
        self.camera = None
        self.centres: list[np.ndarray] = []  # camera centres (3,) of the path drawn so far, metres
        self.path_nodes: list = []

    def _cloud(self, name: str, pointmap, scale: float):
        """A point cloud node of a pointmap's confident points (about points_per_keyframe) in its own camera frame."""
        points, colours = keyframe_points(pointmap, np.eye(4), self.conf_threshold)
        points, colours = subsample_points(points, colours, self.points_per_keyframe)
        return self.scene.add_point_cloud(name, points.astype(np.float32), colours, point_size=0.012,
                                          point_shape="square", scale=scale)

    def add_keyframe(self, keyframe) -> None:
        """A keyframe's node: a small frustum and its confident points (about points_per_keyframe), at its pose."""
        T_WC = keyframe.T_WC
        wxyz, position, s = pose_wxyz_position(T_WC)
        name = f"/keyframes/{self._names}"
        self._names += 1
        frame = self.scene.add_frame(name, show_axes=False, wxyz=wxyz, position=position)
        # Points in the keyframe's camera frame: the node's pose and the cloud's scale make s·R·X + t.
        cloud = self._cloud(f"{name}/points", keyframe.pointmap, s)
        H, W = keyframe.pointmap.C.shape
        self.scene.add_camera_frustum(f"{name}/frustum", fov=vertical_fov(keyframe.K, H), aspect=W / H, scale=0.06,
                                      thickness=2.0, thickness_units="screen", color=KEYFRAME_RGB)
        self.keyframes[id(keyframe)] = _KeyframeNode(keyframe, frame, cloud, T_WC)

    def add_map_only(self, node: _KeyframeNode, map_only) -> None:
        """A map-only keyframe's points, as a child of its keyframe's ``node`` (see the module docstring)."""
        wxyz, t_f, s_f = pose_wxyz_position(map_only.T_kf)
        s = rigid_pose_and_scale(node.T_WC)[1]
        name = f"{node.frame.name}/map_only/{self._names}"
        self._names += 1
        frame = self.scene.add_frame(name, show_axes=False, wxyz=wxyz, position=s * t_f)
        node.map_only.append((map_only, frame, self._cloud(f"{name}/points", map_only.pointmap, s * s_f)))
        self.map_only_drawn += 1

    def sync_keyframes(self, keyframes: list, map_only: list) -> None:
        """Make the page's keyframes those of ``keyframes`` and the map-only keyframes those of ``map_only``
        (whose ``keyframe`` indexes ``keyframes``): add the new ones, remove keyframes no longer there, and move
        those whose pose changed (the backend reassigns ``T_WC`` when it corrects it; the clouds themselves are
        not resent)."""
        wanted = {id(k) for k in keyframes}
        for key in [key for key in self.keyframes if key not in wanted]:
            node = self.keyframes.pop(key)
            self.map_only_drawn -= len(node.map_only)
            node.frame.remove()  # and its children
        for keyframe in keyframes:
            if id(keyframe) not in self.keyframes:
                self.add_keyframe(keyframe)
        for node in self.keyframes.values():
            keyframe = node.keyframe
            if keyframe.T_WC is node.T_WC:
                continue
            wxyz, position, s = pose_wxyz_position(keyframe.T_WC)
            with self.server.atomic():  # pose and scale in one update, not a frame apart
                node.frame.wxyz, node.frame.position = wxyz, position
                node.points.scale = s
                for child, frame, cloud in node.map_only:  # their offsets and scales follow the keyframe's scale
                    _, t_f, s_f = pose_wxyz_position(child.T_kf)
                    frame.position, cloud.scale = s * t_f, s * s_f
            node.T_WC = keyframe.T_WC
        drawn = {id(child) for node in self.keyframes.values() for child, _, _ in node.map_only}
        for child in map_only:
            if id(child) in drawn or not 0 <= child.keyframe < len(keyframes):
                continue
            node = self.keyframes.get(id(keyframes[child.keyframe]))
            if node is not None:
                self.add_map_only(node, child)

    def draw_camera(self, T_WC: np.ndarray, K: np.ndarray, rgb: np.ndarray) -> None:
        """The current camera: a frustum at the rigid part of T_WC showing the frame's image (rgb (H, W, 3) uint8)."""
        wxyz, position, _ = pose_wxyz_position(T_WC)
        image = np.ascontiguousarray(rgb[::self.image_stride, ::self.image_stride])
        if self.camera is None:
            H, W = rgb.shape[:2]
            self.camera = self.scene.add_camera_frustum(
                "/camera", fov=vertical_fov(K, H), aspect=W / H, scale=0.15, thickness=3.0, thickness_units="screen",
                color=CAMERA_RGB, image=image, format="jpeg", wxyz=wxyz, position=position)
            return
        with self.server.atomic():
            self.camera.wxyz, self.camera.position = wxyz, position
            self.camera.image = image

    def extend_path(self, poses: list[np.ndarray]) -> None:
        """Append the camera centres of ``poses`` ((4, 4) T_WC each) to the live path and redraw the chunks
        they touch (normally only the last one)."""
        if not poses:
            return
        before = len(self.centres)
        self.centres.extend(np.asarray(T, dtype=np.float64)[:3, 3] for T in poses)
        # Chunk k joins centres k·PATH_CHUNK … (k+1)·PATH_CHUNK; the first new segment ends at centre `before`.
        first = max(0, before - 1) // PATH_CHUNK
        for chunk in range(first, self._chunks()):
            self._draw_chunk(chunk, LIVE_PATH_RGB)

    def replace_path(self, poses: list[np.ndarray]) -> None:
        """The final trajectory ((4, 4) T_WC per processed frame, after the backend) instead of the live path."""
        for handle in self.path_nodes:
            handle.remove()
        self.path_nodes, self.centres = [], [np.asarray(T, dtype=np.float64)[:3, 3] for T in poses]
        for chunk in range(self._chunks()):
            self._draw_chunk(chunk, FINAL_PATH_RGB)

    def _chunks(self) -> int:
        """Path chunks needed for the centres so far (a chunk has ≥ 1 segment)."""
        return max(0, len(self.centres) - 2) // PATH_CHUNK + 1 if len(self.centres) >= 2 else 0

    def _draw_chunk(self, chunk: int, colour) -> None:
        c = np.stack(self.centres[chunk * PATH_CHUNK: (chunk + 1) * PATH_CHUNK + 1]).astype(np.float32)
        segments = np.stack([c[:-1], c[1:]], axis=1)  # (N, 2, 3): consecutive centres, shared ends
        handle = self.scene.add_line_segments(f"/path/{chunk}", segments, colour, thickness=2.0,
                                              thickness_units="screen")
        if chunk < len(self.path_nodes):
            self.path_nodes[chunk] = handle  # same name: viser replaced the node
        else:
            self.path_nodes.append(handle)

    def show_status(self, text: str) -> None:
        self.status.content = text


class LiveViewer:
    """Serves a run's live view at `url` (see the module docstring), fed like `RunRecording`.

    Args:
        host: address to bind (127.0.0.1: this machine only; 0.0.0.0: every interface).
        port: TCP port; 0 lets the system choose a free one (`port` then tells which).
        conf_threshold: keyframe points with a confidence at or below it are not drawn.
        points_per_keyframe: about this many points of each keyframe are sent to the page (at most twice as many).
        max_rate_hz: at most this many page updates a second.
        image_stride: the current frame's image is shown at 1/image_stride resolution.

    Raises:
        ConfigError: viser is missing, or ``host:port`` cannot be served (port in use, unknown address).
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, conf_threshold: float = 0.5,
                 points_per_keyframe: int = 20000, max_rate_hz: float = 2.0, image_stride: int = 4):
        viser = _viser()
        check_bindable(host, port)
        with _quiet():
            server = viser.ViserServer(host=host, port=port, label="pow3rmap", verbose=False)
        if port != 0 and server.get_port() != port:  # taken between the check and viser's bind
            self._stop_server(server)
            raise ConfigError(f"port {port} on {host} is in use; choose another (--viewer PORT)")
        self.server, self.host, self.port = server, host, server.get_port()
        self._scene = _Scene(server, conf_threshold, points_per_keyframe, image_stride)
        self._period = 1.0 / max_rate_hz
        self._lock = threading.Lock()  # guards what on_step hands over (the five fields below)
        self._map = None  # the KeyframeMap watched (`watch`), read by the drawing thread
        self._keyframes: list = []  # new keyframes of the steps, when no map is watched
        self._poses: list[np.ndarray] = []  # T_WC of every step not drawn yet
        self._camera: tuple | None = None  # (T_WC, K, rgb) of the latest frame
        self._status = ""
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._closed = False
        self._thread = threading.Thread(target=self._draw_loop, name="pow3rmap-live-viewer", daemon=True)
        self._thread.start()
        log.info("live viewer at %s (it closes when the run ends)", self.url)

    @property
    def url(self) -> str:
        """The page's address."""
        return url_of(self.host, self.port)

    def watch(self, keyframes) -> None:
        """Draw the keyframes and map-only keyframes of ``keyframes`` (a `KeyframeMap`, which the run keeps
        filling) from now on: those already there (a resumed map's) and those to come."""
        with self._lock:
            self._map = keyframes
        self._wake.set()

    def on_step(self, outcome) -> None:
        """Hand over one processed frame (a `pow3rmap.pipeline.FrameOutcome`): references only, no copy, no
        drawing; frames that were not processed are ignored. Without a watched map, the step's new keyframe
        is drawn (map-only keyframes need the map)."""
        result, frame = outcome.result, outcome.frame
        if result is None:
            return
        with self._lock:
            self._poses.append(result.T_WC)
            if frame is not None:
                self._camera = (result.T_WC, frame.K, frame.rgb)
            if outcome.new_keyframe is not None:
                self._keyframes.append(outcome.new_keyframe)
            self._status = f"frame {result.index}, {outcome.status}"
        self._wake.set()

    def finish(self, keyframes, poses: list[np.ndarray], last_index: int) -> None:
        """Draw the final state: every keyframe of ``keyframes`` (a `KeyframeMap`) at its final pose, and the
        trajectory ``poses`` ((4, 4) T_WC per processed frame, after the backend), ending at frame ``last_index``.
        The drawing thread is stopped first, so the page holds exactly this when `finish` returns."""
        self._stop_drawing()
        with self._lock:
            self._map, self._keyframes = keyframes, []
            self._poses, self._status = [], ""
        try:
            self._draw()
            self._scene.replace_path(list(poses))
            if len(poses) and self._camera is not None:
                self._scene.draw_camera(poses[-1], *self._camera[1:])
            self._scene.show_status(f"**pow3rmap**: finished at frame {last_index}, {self._scene_counts()} "
                                    "at their final poses")
        except Exception as exc:  # noqa: BLE001 - as in the drawing thread: the run's outputs come first
            log.warning("the live viewer could not draw the final map: %s: %s", type(exc).__name__, exc)

    def close(self) -> None:
        """Stop drawing and stop the server (the page shows it disconnected). Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        self._stop_drawing()
        self._stop_server(self.server)

    def __enter__(self) -> "LiveViewer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # The drawing thread.

    def _draw_loop(self) -> None:
        while not self._stop.is_set():
            self._wake.wait()
            self._wake.clear()
            if self._stop.is_set():
                return
            started = time.monotonic()
            try:
                self._draw()
            except Exception as exc:  # noqa: BLE001 - the page is a convenience: it must never stop the run
                log.warning("the live viewer stopped drawing: %s: %s", type(exc).__name__, exc)
                return
            # At most max_rate_hz draws a second: what arrives meanwhile is drawn together next time.
            self._stop.wait(max(0.0, self._period - (time.monotonic() - started)))

    def _draw(self) -> None:
        """Draw what arrived since the last draw: new keyframes, moved keyframes, the path, the camera."""
        with self._lock:
            poses, camera, status = self._poses, self._camera, self._status
            self._poses = []
            if self._map is None:
                keyframes, map_only = list(self._keyframes), []
            else:  # copies of the lists the tracking thread appends to (a list copy is atomic in CPython)
                keyframes, map_only = list(self._map.keyframes), list(self._map.map_only)
        scene = self._scene
        with self.server.atomic():  # one update of the page for everything that arrived
            scene.sync_keyframes(keyframes, map_only)
            scene.extend_path(poses)
            if camera is not None:
                scene.draw_camera(*camera)
            if status:
                scene.show_status(f"**pow3rmap**: {status}, {self._scene_counts()}")

    def _scene_counts(self) -> str:
        text = _count(len(self._scene.keyframes), "keyframe")
        if self._scene.map_only_drawn:
            text += f", {self._scene.map_only_drawn} map-only"
        return text

    def _stop_drawing(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join()

    @staticmethod
    def _stop_server(server) -> None:
        with _quiet():
            server.stop()
