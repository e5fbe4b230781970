"""A rerun recording (``.rrd``) of a run: open it anywhere with ``rerun FILE.rrd`` (desktop or web viewer).

During a run (``pow3rmap run --record FILE.rrd``) every processed frame logs its camera (pose and
pinhole, OpenCV axes) on the ``frame`` timeline and the camera path so far; every keyframe logs its
confident points in the world frame, so scrubbing the timeline shows the map grow. At the end the
final map (after backend corrections) and the final trajectory are logged on top. ``pow3rmap view RUN
--out FILE.rrd`` writes the same final state from a finished run's outputs.

rerun is an optional extra (``pip install "pow3rmap[viewer]"``): it is imported only here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ConfigError
from ..geometry.lie import rigid_pose_and_scale

# Points per keyframe in the recording (a regular subsample of its confident pixels): enough to see the
# map, small enough that a long run's recording stays a few hundred MB.
POINTS_PER_KEYFRAME = 20000


def _rerun():
    try:
        import rerun as rr
    except ImportError:
        raise ConfigError("recording needs the rerun SDK: pip install \"pow3rmap[viewer]\" (or rerun-sdk)") from None
    return rr


def subsample_points(points: np.ndarray, colours: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    step = max(1, len(points) // n)
    return points[::step], colours[::step]


class RunRecording:
    """Streams a run into ``path`` (see the module docstring); `on_step` after every processed frame."""

    def __init__(self, path: str | Path, conf_threshold: float):
        rr = _rerun()
        self.rr = rr
        self.conf_threshold = conf_threshold
        self.rec = rr.RecordingStream("pow3rmap")
        self.rec.save(str(path))
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)  # x right, y down, z forward (OpenCV)
        self._path: list[np.ndarray] = []
        self._keyframes_logged = 0

    def on_step(self, outcome) -> None:
        """Log one processed frame (a `pow3rmap.pipeline.FrameOutcome` with a result): its camera, the path,
        and the keyframe it started, if any."""
        rr, rec = self.rr, self.rec
        result, frame = outcome.result, outcome.frame
        rec.set_time("frame", sequence=int(result.index))
        rigid, _ = rigid_pose_and_scale(result.T_WC)
        rec.log("world/camera", rr.Transform3D(translation=rigid[:3, 3], mat3x3=rigid[:3, :3]))
        H, W = frame.shape
        rec.log("world/camera/image", rr.Pinhole(image_from_camera=frame.K, width=W, height=H))
        self._path.append(rigid[:3, 3])
        rec.log("world/path", rr.LineStrips3D([np.stack(self._path)], colors=[(255, 160, 0)]))
        kf = outcome.new_keyframe
        if kf is not None:
            points, colours = keyframe_points(kf.pointmap, kf.T_WC, self.conf_threshold)
            points, colours = subsample_points(points, colours, POINTS_PER_KEYFRAME)
            rec.log(f"world/keyframes/{self._keyframes_logged}", rr.Points3D(points, colors=colours))
            self._keyframes_logged += 1

    def finish(self, keyframes, poses: list[np.ndarray], last_index: int) -> None:
        """The final map of ``keyframes`` (a `KeyframeMap`) and trajectory ``poses`` ((4, 4) T_WC each, after
        the backend) at frame ``last_index``, then close the file."""
        from ..mapping.store import MapSnapshot

        snapshot = MapSnapshot.from_keyframes(keyframes)
        log_final(self.rr, self.rec, snapshot, np.stack(poses), self.conf_threshold, time=int(last_index))
        self.rec.flush()


def keyframe_points(pointmap, T_WC: np.ndarray, conf_threshold: float) -> tuple[np.ndarray, np.ndarray]:
    keep = (pointmap.C > conf_threshold).reshape(-1).cpu().numpy()
    X = pointmap.X.reshape(-1, 3).float().cpu().numpy()[keep]
    rgb = pointmap.rgb.reshape(-1, 3).cpu().numpy()[keep]
    world = X @ T_WC[:3, :3].T + T_WC[:3, 3]  # Sim(3): s·R·X + t
    return world, rgb


def log_final(rr, rec, snapshot, poses: np.ndarray, conf_threshold: float, time: int, depth_max: float = 10.0) -> None:
    """Log a map snapshot's fused points and a trajectory (N, 4, 4) as the recording's final state."""
    rec.set_time("frame", sequence=time)
    points, colours = snapshot.world_points(conf_threshold, depth_max)
    n = POINTS_PER_KEYFRAME * max(1, len(snapshot.T_WC))
    points, colours = subsample_points(points, colours, n)
    rec.log("world/final/map", rr.Points3D(points, colors=colours))
    rec.log("world/final/trajectory", rr.LineStrips3D([poses[:, :3, 3]], colors=[(0, 200, 255)]))


def record_finished_run(run_dir: str | Path, out: str | Path, conf_threshold: float | None = None) -> int:
    """``pow3rmap view RUN --out FILE.rrd``: a recording of a finished run's map and trajectory; returns the
    number of map points logged."""
    from ..io.trajectory import read_tum
    from ..mapping.store import MapSnapshot

    run_dir = Path(run_dir)
    rr = _rerun()
    snapshot = MapSnapshot.load(run_dir / "map.npz")
    trajectory = read_tum(run_dir / "trajectory.txt")
    threshold = 0.5 if conf_threshold is None else conf_threshold
    rec = rr.RecordingStream("pow3rmap")
    rec.save(str(out))
    rec.log("world", rr.ViewCoordinates.RDF, static=True)
    log_final(rr, rec, snapshot, trajectory.matrices(), threshold, time=0)
    rec.flush()
    return int(len(snapshot.world_points(threshold, 10.0)[0]))
