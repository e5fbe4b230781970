"""The live viewer (``pow3rmap run --viewer``, optional extra ``viewer-web``), tested as a user meets it.

The browser test starts ``pow3rmap run`` on the bundled sample (played forward, back and forward) with
``--viewer 0`` (a free port, read back from the URL line the CLI prints), loads the page in headless
Chromium during the run (WebGL through SwiftShader, so no GPU or display is needed) and takes screenshots
through the DevTools protocol until the run ends and closes the server. The reference is a screenshot of
an empty `LiveViewer` (same page, same camera, nothing fed): the best screenshot taken while frames were
being tracked (the page's status line says which frame) must differ from it in at least ``MIN_CHANGED``
of its pixels (the map points), and the run must still end with exit 0 and its outputs. Skipped when
Chromium is absent. How much the open page slows the run is measured, not tested (docs/performance.md).
"""

from __future__ import annotations

import base64
import itertools
import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from pow3rmap.testing import REPO, held_run_env

pytest.importorskip("viser", reason="the viewer-web extra (viser) is not installed")

CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="no chromium to load the page (apt-get install chromium)")

SIZE = (800, 600)  # the browser window, pixels
MIN_CHANGED = 0.02  # share of the page's pixels the map must change
HELD_AT = 60  # of the bounced sample's 118 frames: the run waits there until the page has drawn the map
# Where the best screenshot is kept (docs/viewer.png is one of them); a temporary folder when unset.
SHOTS = os.environ.get("POW3RMAP_SCREENSHOTS")


class Browser:
    """Headless Chromium driven through the DevTools protocol (a page target, one call at a time)."""

    def __init__(self, profile: Path):
        from websockets.sync.client import connect

        self.proc = subprocess.Popen(
            [CHROMIUM, "--headless=new", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox",
             f"--window-size={SIZE[0]},{SIZE[1]}", "--remote-debugging-port=0", f"--user-data-dir={profile}",
             "--no-first-run", "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = profile / "DevToolsActivePort"  # Chromium writes its debugging port there
        deadline = time.monotonic() + 300  # a hang guard: Chromium starts in seconds, slower on a busy machine
        while not (port_file.is_file() and port_file.read_text().count("\n") >= 1):
            assert time.monotonic() < deadline and self.proc.poll() is None, "chromium did not start"
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            page = next(t for t in json.load(r) if t["type"] == "page")
        self.ws = connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=30)
        self.ids = itertools.count(1)

        self.call("Page.enable")  # page events: the load of a navigation
        # The page itself SIZE (the window's size includes the browser's own bars).
        self.call("Emulation.setDeviceMetricsOverride", width=SIZE[0], height=SIZE[1], deviceScaleFactor=1,
                  mobile=False)

    def call(self, method: str, **params) -> dict:
        i = next(self.ids)
        self.ws.send(json.dumps({"id": i, "method": method, "params": params}))
        return self._wait(lambda msg: msg.get("id") == i)

    def _wait(self, match, timeout: float = 60) -> dict:
        """The first message ``match`` accepts (events of the page come in between); its result."""
        while True:
            msg = json.loads(self.ws.recv(timeout=timeout))
            if match(msg):
                assert "error" not in msg, msg["error"]
                return msg.get("result", msg.get("params", {}))

    def open(self, url: str) -> None:
        """Load ``url`` and wait for its load event (the page's script then opens the websocket)."""
        self.call("Page.navigate", url=url)
        self._wait(lambda msg: msg.get("method") == "Page.loadEventFired")

    def dismiss_notices(self) -> None:
        """Close the page's pop-up notices (viser's "software WebGL" notice), which would hide part of the scene."""
        self.call("Runtime.evaluate",
                  expression="document.querySelectorAll('.mantine-Notification-closeButton').forEach(b => b.click())")

    def status(self) -> str:
        """The viewer's status line (its control panel's text), e.g. ``pow3rmap: frame 12, tracked, 2 keyframes``."""
        text = self.call("Runtime.evaluate", expression="document.body.innerText", returnByValue=True)
        return next((line for line in text["result"].get("value", "").splitlines() if "pow3rmap:" in line), "")

    def screenshot(self) -> np.ndarray:
        """(H, W, 3) uint8 of the page as drawn now."""
        import cv2

        png = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)

    def close(self) -> None:
        self.ws.close()
        self.proc.terminate()
        self.proc.wait(timeout=30)


@pytest.fixture
def browser(tmp_path):
    b = Browser(tmp_path / "profile")
    yield b
    b.close()


def changed_share(a: np.ndarray, b: np.ndarray) -> float:
    """Share of pixels whose colour differs by more than 30 (of 255) in some channel."""
    return float((np.abs(a.astype(np.int16) - b.astype(np.int16)).max(axis=2) > 30).mean())


def gizmo_drawn(shot: np.ndarray) -> bool:
    """Whether the WebGL canvas has drawn: its axes gizmo, saturated colour in the page's bottom-left corner
    (an undrawn canvas is blank there, and the page's own panels are grey)."""
    corner = shot[-80:, :80].astype(np.int16)
    return int(((corner.max(axis=2) - corner.min(axis=2)) > 100).sum()) > 50


def drawn_page(browser: Browser, deadline_s: float = 300) -> np.ndarray:
    """A screenshot of the page once it has drawn (a page state, not a time: WebGL in software is slow to start,
    and slower on a busy machine): the status line has come over the websocket, the canvas has drawn its gizmo,
    and two screenshots agree, so no notice is still sliding away. ``deadline_s`` is reached only by a hang."""
    deadline, previous = time.monotonic() + deadline_s, None
    while True:
        browser.dismiss_notices()
        shot = browser.screenshot()
        if browser.status() and gizmo_drawn(shot) and previous is not None and changed_share(shot, previous) == 0:
            return shot
        assert time.monotonic() < deadline, f"the page never drew (status {browser.status()!r})"
        previous = shot
        time.sleep(0.3)


def save(image: np.ndarray, name: str, tmp_path: Path) -> Path:
    import cv2

    folder = Path(SHOTS) if SHOTS else tmp_path
    folder.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / name), image, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return folder / name


def bounced_sample(folder: Path) -> Path:
    """The bundled sample played forward, back and forward again (118 frames, links to its files): the
    40-frame run alone tracks for only a few seconds, less than a page in software WebGL may take to load."""
    from pow3rmap.testing import BUNDLED_SAMPLE

    order = [*range(40), *range(38, -1, -1), *range(1, 40)]
    for sub, suffix in (("image", ".jpg"), ("depth", ".png")):
        (folder / sub).mkdir(parents=True)
        for i, source in enumerate(order):
            (folder / sub / f"{i:05d}{suffix}").symlink_to(BUNDLED_SAMPLE / sub / f"{source:05d}{suffix}")
    shutil.copy(BUNDLED_SAMPLE / "calibration.yaml", folder / "calibration.yaml")
    return folder


def start_run(out: Path, *flags: str, env: dict[str, str] | None = None) -> tuple[subprocess.Popen, list[str]]:
    """``pow3rmap run`` in the background (``flags`` may name the sequence); its stderr lines are collected as
    they come."""
    proc = subprocess.Popen([sys.executable, "-m", "pow3rmap", "-q", "run", "--out", str(out), "--no-mesh", *flags],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True).start()
    return proc, lines


def wait_for_url(proc: subprocess.Popen, lines: list[str], timeout: float = 300) -> str:
    """The page's address from the CLI's ``live viewer at URL`` line."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for line in list(lines):
            if "live viewer at " in line:
                return line.split("live viewer at ", 1)[1].split()[0]
        assert proc.poll() is None, f"the run ended before serving the viewer: {''.join(lines)}"
        time.sleep(0.1)
    raise AssertionError("no 'live viewer at URL' line")


def listening_address(port: int) -> str | None:
    """The IPv4 address a TCP socket listens on at ``port`` (Linux /proc/net/tcp), or None; "?" where the
    system has no /proc/net/tcp (the address is then not checked)."""
    if not Path("/proc/net/tcp").is_file():
        return "?"
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        address, hex_port = local.split(":")
        if int(hex_port, 16) == port and state == "0A":  # 0A: LISTEN
            return socket.inet_ntoa(bytes.fromhex(address)[::-1])
    return None


def prepared_source(kind: str, tmp_path: Path) -> tuple[list[str], int]:
    """The arguments of a run of the bounced sample from source ``kind`` (its screenshot shows in the README), and
    the keyframes already in the map when the run starts (a resumed map's)."""
    sample = bounced_sample(tmp_path / "seq")
    if kind == "folder":
        return [str(sample)], 0
    if kind == "rosbag":
        pytest.importorskip("rosbags", reason="the ros extra (rosbags) writes and reads the bag")
        from pow3rmap.io.datasets import open_sequence
        from pow3rmap.io.datasets.rosbag_record import write_bag

        write_bag(tmp_path / "seq.bag", open_sequence(sample), ros=1)
        return [str(tmp_path / "seq.bag")], 0
    if kind == "realsense":  # a recording written by librealsense's software device and recorder
        pytest.importorskip("pyrealsense2", reason="the realsense extra (pyrealsense2) writes and plays the recording")
        from pow3rmap.io.datasets import open_sequence
        from pow3rmap.io.datasets.realsense_record import write_recording

        write_recording(tmp_path / "seq.db3", open_sequence(sample))
        return [str(tmp_path / "seq.db3")], 0
    if kind == "resume":  # a first session on the sample, then the bounced sample resumes its map
        from pow3rmap.testing import BUNDLED_SAMPLE

        first = tmp_path / "first"
        r = _cli("-q", "run", str(BUNDLED_SAMPLE), "--out", str(first), "--no-mesh")
        assert r.returncode == 0, r.stderr
        return [str(sample), "--resume", str(first)], json.loads((first / "summary.json").read_text())["keyframes"]
    raise AssertionError(kind)


@needs_chromium
@pytest.mark.parametrize("kind", ["folder", "rosbag", "realsense", "resume"])
def test_the_page_shows_the_map_while_the_run_goes_on(kind, tmp_path, browser):
    from pow3rmap.viewer.live import LiveViewer

    with LiveViewer(port=0) as empty:  # the same page with nothing fed: the reference
        browser.open(empty.url)
        reference = drawn_page(browser)
    source, resumed_keyframes = prepared_source(kind, tmp_path)
    out = tmp_path / "out"
    # The run holds after HELD_AT frames, inside its frame loop, until the page has drawn the map (or a deadline
    # that only a hang reaches): on a fast machine the 118 frames were done before the page drew one of them.
    held, release = tmp_path / "held", tmp_path / "release"
    proc, lines = start_run(out, *source, "--viewer", "0", env=held_run_env(held, after=HELD_AT, release=release))
    try:
        url = wait_for_url(proc, lines)
        port = int(url.rsplit(":", 1)[1])
        assert url.startswith("http://127.0.0.1:") and listening_address(port) in ("127.0.0.1", "?")
        browser.open(url)
        shots = []  # (share of pixels changed, status line, screenshot) while the run is tracking
        deadline = time.monotonic() + 300
        while not (held.exists() and shots and shots[-1][0] >= MIN_CHANGED and "pow3rmap: frame " in shots[-1][1]):
            assert proc.poll() is None, "".join(lines)
            assert time.monotonic() < deadline, f"the page never drew the map: {[s for _, s, _ in shots][-5:]}"
            browser.dismiss_notices()
            # Status after the screenshot: a status of a frame (not 'finished') means the shot is of tracking too.
            shot, status = browser.screenshot(), browser.status()
            shots.append((changed_share(shot, reference), status, shot))
            time.sleep(0.3)
        release.touch()
        assert proc.wait(timeout=300) == 0, "".join(lines)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert (out / "trajectory.txt").is_file() and (out / "pointcloud.ply").is_file()
    assert json.loads((out / "summary.json").read_text())["frames"] == 118
    print(f"{kind}: screenshots while the server was up:", [f"{share:.1%} ({status})" for share, status, _ in shots])
    # The map is on the page while frames are being tracked, not only once the final map is drawn.
    tracking = [shot for shot in shots if "pow3rmap: frame " in shot[1]]
    assert tracking, f"no screenshot while the run was tracking: {[status for _, status, _ in shots]}"
    share, status, best = max(tracking, key=lambda shot: shot[0])
    path = save(best, "viewer.png" if kind == "folder" else f"viewer_{kind}.png", tmp_path)
    if kind == "folder":
        save(reference, "viewer_empty.png", tmp_path)
    assert share >= MIN_CHANGED, f"only {share:.2%} of the page changed at '{status}' ({path})"
    if resumed_keyframes:
        # The resumed map is on the page from the session's first drawn frame: all its keyframes are counted.
        counted = int(tracking[0][1].split(", ")[2].split()[0])
        assert counted >= resumed_keyframes, f"'{tracking[0][1]}' shows fewer than the map's {resumed_keyframes}"


# ------------------------------------------------------------------------------------------------
# Without a browser: the address, the errors, what the scene holds.


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pow3rmap", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=300)


def test_it_binds_to_localhost_unless_told_otherwise(capsys):
    from pow3rmap.cli import build_parser
    from pow3rmap.viewer.live import LiveViewer

    args = build_parser().parse_args(["run", "--viewer"])
    assert args.viewer == 8080 and args.viewer_host is None  # None: the viewer's default, 127.0.0.1
    with LiveViewer(port=0) as viewer:
        assert listening_address(viewer.port) in ("127.0.0.1", "?")
        assert viewer.url == f"http://127.0.0.1:{viewer.port}"
    with LiveViewer(host="0.0.0.0", port=0) as viewer:
        assert listening_address(viewer.port) in ("0.0.0.0", "?")
    assert capsys.readouterr().out == ""  # viser's banner and goodbye are kept off stdout: the library never prints


def test_a_port_in_use_is_one_line_and_exit_2(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        r = _cli("run", "--out", str(tmp_path / "out"), "--viewer", str(port))
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [f"pow3rmap: error: port {port} on 127.0.0.1 is in use; choose another "
                                             "(--viewer PORT)"]
    assert not (tmp_path / "out").exists()  # refused before anything ran


def test_the_cli_serves_on_the_host_it_is_given(tmp_path):
    # 192.0.2.1 (TEST-NET-1) is no address of this machine: the refusal shows the host reached the server.
    r = _cli("run", "--out", str(tmp_path / "out"), "--viewer", "0", "--viewer-host", "192.0.2.1")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "cannot serve the live viewer on 192.0.2.1:0" in r.stderr
    r = _cli("run", "--out", str(tmp_path / "out"), "--viewer-host", "0.0.0.0")
    assert r.returncode == 2 and "--viewer-host needs --viewer" in r.stderr


def test_a_sequence_after_a_bare_viewer_flag_is_explained(capsys):
    from pow3rmap.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["run", "--viewer", "some/sequence"])
    assert exc.value.code == 2
    assert "put SEQ before --viewer" in capsys.readouterr().err


def _outcomes(n: int, keyframe_every: int):
    """``n`` FrameOutcomes of a camera moving 1 cm a frame along x, a keyframe every ``keyframe_every``."""
    import torch

    from pow3rmap.frames import Frame
    from pow3rmap.mapping.keyframes import Keyframe
    from pow3rmap.pipeline import FrameOutcome, StepResult
    from pow3rmap.types import Pointmap

    H, W = 48, 64
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    X = torch.zeros(H, W, 3)
    X[..., 2] = 2.0
    C = torch.ones(H, W)
    C[:, : W // 2] = 0.0  # half the pixels below any threshold
    pointmap = Pointmap(X, C, torch.full((H, W, 3), 128, dtype=torch.uint8))
    for i in range(n):
        T = np.eye(4)
        T[0, 3] = 0.01 * i
        frame = Frame(i, i / 30, np.zeros((H, W, 3), np.uint8), np.ones((H, W), np.float32), K)
        kf = Keyframe(i, i / 30, T, K, pointmap, frame) if i % keyframe_every == 0 else None
        yield FrameOutcome(i, "tracked", StepResult(i, i / 30, T, "tracked", kf is not None), frame, kf)


def test_the_scene_follows_the_run_and_ends_at_the_final_poses():
    from pow3rmap.mapping.keyframes import KeyframeMap
    from pow3rmap.viewer.live import PATH_CHUNK, LiveViewer

    n = PATH_CHUNK + 20  # two path chunks
    with LiveViewer(port=0, conf_threshold=0.5, points_per_keyframe=500) as viewer:
        outcomes = list(_outcomes(n, keyframe_every=100))
        handed = 0
        for outcome in outcomes:
            viewer.on_step(outcome)
            if outcome.frame is not None:
                # References only, no copy (a step costs the tracker nothing): the viewer holds the run's own arrays.
                camera = viewer._camera
                assert camera[0] is outcome.result.T_WC and camera[2] is outcome.frame.rgb
                handed += 1
        keyframes = [o.new_keyframe for o in outcomes if o.new_keyframe is not None]
        # The backend corrects a keyframe by assigning it a new (Sim(3)) pose: its node follows at finish.
        corrected = np.diag([2.0, 2.0, 2.0, 1.0])
        corrected[:3, 3] = (0.3, -0.1, 0.2)
        keyframes[2].T_WC = corrected
        final = [np.eye(4) for _ in outcomes]
        final_map = KeyframeMap()
        for keyframe in keyframes[:-1]:  # a keyframe the final map no longer holds leaves the page
            final_map.add(keyframe)
        viewer.finish(final_map, final, n - 1)
        scene = viewer._scene
        assert len(keyframes) == 6 and [node.keyframe for node in scene.keyframes.values()] == keyframes[:-1]
        node = scene.keyframes[id(keyframes[2])]
        assert np.allclose(node.frame.position, (0.3, -0.1, 0.2)) and np.allclose(node.frame.wxyz, (1, 0, 0, 0))
        assert node.points.scale == pytest.approx(2.0)  # s of s·R·X + t, on the cloud in the camera frame
        assert 500 <= len(node.points.points) <= 1000  # a regular subsample of the confident half (1536 points)
        assert np.allclose(np.asarray(node.points.points, np.float32)[:, 2], 2.0, atol=1e-2)  # float16 on the wire
        assert len(scene.path_nodes) == 2 and np.allclose(np.stack(scene.centres), 0.0)  # the final trajectory
    assert handed > 0


def _sim3(s: float, angle: float, t) -> np.ndarray:
    """A (4, 4) Sim(3): scale s, rotation by ``angle`` radians about y, translation t (metres)."""
    c, n = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:3, :3] = s * np.array([[c, 0, n], [0, 1, 0], [-n, 0, c]])
    T[:3, 3] = t
    return T


def _page_points(server_node_chain, points: np.ndarray) -> np.ndarray:
    """Where the page draws ``points`` (N, 3) of a cloud under a chain of frame nodes, outermost first, each
    (wxyz, position), the cloud's own scale applied first: what three.js composes."""
    from scipy.spatial.transform import Rotation

    *frames, scale = server_node_chain
    P = points * scale
    for wxyz, position in reversed(frames):
        w, x, y, z = wxyz
        P = P @ Rotation.from_quat([x, y, z, w]).as_matrix().T + np.asarray(position)
    return P


def test_a_watched_map_draws_resumed_and_map_only_keyframes_where_the_map_puts_them():
    from pow3rmap.mapping.keyframes import EntryImage, KeyframeMap, MapOnlyKeyframe
    from pow3rmap.viewer.live import LiveViewer

    outcome = next(_outcomes(1, keyframe_every=1))
    keyframe = outcome.new_keyframe
    keyframe.T_WC = _sim3(2.0, 0.4, (0.3, -0.1, 0.2))  # a resumed map's keyframe, in the map before the run
    watched = KeyframeMap()
    watched.add(keyframe)
    with LiveViewer(port=0, points_per_keyframe=500) as viewer:
        viewer.watch(watched)
        # A map-only keyframe tracked against it: T_WC = T_WC[keyframe] · T_kf.
        child = MapOnlyKeyframe(0, _sim3(1.5, -1.1, (0.1, 0.05, -0.2)), 7, 7 / 30, keyframe.K,
                                EntryImage.of(keyframe.pointmap))
        watched.map_only.append(child)
        keyframe.T_WC = _sim3(0.5, 0.9, (-0.2, 0.4, 1.0))  # then the backend corrects the keyframe
        viewer.finish(watched, [keyframe.T_WC], 7)
        scene = viewer._scene
        node = scene.keyframes[id(keyframe)]
        assert scene.map_only_drawn == 1 and len(node.map_only) == 1
        _, frame, cloud = node.map_only[0]
        X = np.asarray(cloud.points, np.float64)
        drawn = _page_points([(node.frame.wxyz, node.frame.position), (frame.wxyz, frame.position), cloud.scale], X)
        T = keyframe.T_WC @ child.T_kf
        expected = X @ T[:3, :3].T + T[:3, 3]
        # The composition of node poses in float64: exact up to rounding (the points are ~2 m from the camera).
        assert np.abs(drawn - expected).max() < 1e-9
        assert "1 map-only" in scene.status.content


def test_a_missing_viser_names_the_extra(monkeypatch):
    from pow3rmap.errors import ConfigError
    from pow3rmap.viewer.live import LiveViewer

    monkeypatch.setitem(sys.modules, "viser", None)
    with pytest.raises(ConfigError, match=r"pip install \"pow3rmap\[viewer-web\]\""):
        LiveViewer(port=0)
