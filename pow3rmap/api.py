"""The Python API for apps that feed their own frames: `Mapper` (docs/api.md).

    import pow3rmap
    with pow3rmap.Mapper(model="sensor") as m:
        for rgb, depth, K, t in frames:          # rgb (H, W, 3) uint8, depth (H, W) float32 metres (0 = invalid)
            r = m.track(rgb, depth, K, timestamp=t)
        m.save("run_dir")

`Mapper` is the `Pipeline` that ``pow3rmap run`` drives, with the same preprocessing (undistortion from ``K`` and
``dist``, resizing to the network's resolution), the same skip policy and the same outputs: the same frames
through `Mapper` and through ``pow3rmap run`` give the same files.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, overload

import numpy as np

from .config import Config, load_config
from .frames import Frame, FrameRead
from .pipeline import FrameStatus

if TYPE_CHECKING:
    import open3d as o3d

# A depth map whose median exceeds this many metres was given in millimetres (or raw sensor units) by mistake.
MAX_MEDIAN_DEPTH_M = 20.0


@dataclass(frozen=True)
class TrackResult:
    """What `Mapper.track` reports for one frame.

    Attributes:
        pose: (4, 4) float64 camera-to-world T_WC when the frame was processed (the backend may refine it later:
            `Mapper.poses`); the last pose for a frame that was skipped.
        status: a `FrameStatus` (a ``str`` Enum that compares equal to its word): ``init``, ``tracked``,
            ``lost``, ``relocalised``, or ``skipped`` (too little valid depth).
        keyframe: the frame became a keyframe.
        index: the frame's position among the frames given to the mapper (`Pose.index`).
    """

    pose: np.ndarray
    status: FrameStatus
    keyframe: bool
    index: int


@dataclass(frozen=True)
class Pose:
    """One processed frame's pose as `Mapper.poses` gives it, a row of ``trajectory.txt``.

    Attributes:
        index: the frame's position among the frames given to the mapper (`TrackResult.index`).
        timestamp: seconds.
        T_WC: (4, 4) float64 camera-to-world pose, at the backend's current estimate.
        mark: ``""`` for a posed row, else why trajectory.txt writes it as a ``# <mark>`` comment (a `FrameMark`:
            ``lost``, ``unverified``, ``disconnected``).
    """

    index: int
    timestamp: float
    T_WC: np.ndarray
    mark: str


class Mapper:
    """SLAM and dense mapping of frames handed in one at a time (the module docstring).

    Args:
        config: a YAML path or a preset name (``datasets/tum``), a dict ``{section: {key: value}}``, or a
            `Config`; None: the defaults.
        model: ``sensor``, ``pow3r`` or ``oracle`` (``model.name``); None: the config's (default ``sensor``).
            The oracle needs every frame's ground-truth pose (`track`'s ``pose_gt``).
        device: ``auto``, ``cpu`` or ``cuda`` (``runtime.device``); None: the config's (default ``auto``).
        **overrides: ``section__key=value`` (or ``**{"section.key": value}``), applied last.

    An argument not given never overrides the configuration: ``Mapper(config="datasets/tum")`` runs what that
    preset says, as ``pow3rmap run --config datasets/tum`` does.

    Raises:
        ConfigError: an unknown or invalid setting.
    """

    def __init__(self, config: str | Path | dict | Config | None = None, model: str | None = None,
                 device: str | None = None, **overrides: Any):
        import torch

        from .device import deterministic_open3d, resolve_device
        from .pipeline import Pipeline

        given = {"model.name": model, "runtime.device": device}
        self.cfg = _config(config, {**{k: v for k, v in given.items() if v is not None}, **overrides})
        self.device = resolve_device(self.cfg.runtime.device)
        # Process-wide settings are given back when the mapper closes: torch's thread count, and (as `pow3rmap
        # run`) Open3D on one thread while the mapper lives (runtime.deterministic), so the same frames give the
        # same files.
        self._runtime = contextlib.ExitStack()
        if self.cfg.runtime.threads is not None:
            self._runtime.callback(torch.set_num_threads, torch.get_num_threads())
            torch.set_num_threads(self.cfg.runtime.threads)
        try:
            self._runtime.enter_context(deterministic_open3d(self.cfg.runtime.deterministic))
            self.pipeline = Pipeline(self.cfg, self.device)
        except BaseException:
            self._runtime.close()
            raise
        self._resampler: Any = None
        self._camera: tuple | None = None
        self._seconds = 0.0
        self._given = 0  # frames handed to `track`, processed or passed over
        self._last_pose = np.eye(4)

    # -- frames ------------------------------------------------------------------------------------

    def track(self, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, timestamp: float | None = None,
              dist: np.ndarray | None = None, depth_scale: float | None = None,
              pose_gt: np.ndarray | None = None) -> TrackResult:
        """Track one frame and grow the map with it.

        Args:
            rgb: (H, W, 3) uint8, RGB order, registered to depth.
            depth: (H, W) float32 (or float64) metres, 0 = invalid; or integer sensor units (uint16) with
                ``depth_scale``.
            K: (3, 3) intrinsics at (H, W); ``dist``: optional OpenCV distortion ``(k1, k2, p1, p2[, k3])``.
            timestamp: seconds (default: the frame's position / 30).
            depth_scale: integer depth's units per metre, as Open3D's RGB-D functions take it (1000.0 for
                millimetres, 5000.0 for TUM's PNGs); only with integer depth (float depth is metres).
            pose_gt: (4, 4) ground-truth camera-to-world pose, needed by ``model="oracle"`` for every frame.

        Raises:
            ValueError: the frame breaks a rule (shape, dtype, depth in millimetres, a singular ``K``, integer depth
                without ``depth_scale``, the oracle without ``pose_gt``); the message names it. A frame that cannot
                be tracked is a status (``lost``), not an error.
        """
        gt = self._ground_truth(pose_gt)
        index, self._given = self._given, self._given + 1
        stamp = index / 30.0 if timestamp is None else float(timestamp)
        frame = self._frame(index, rgb, metres(depth, depth_scale), K, dist, stamp, gt)
        t0 = time.perf_counter()
        outcome = self.pipeline.process(FrameRead(index, frame))
        self._seconds += time.perf_counter() - t0
        if outcome.result is not None:
            self._last_pose = outcome.result.T_WC
        return TrackResult(np.array(self._last_pose, dtype=np.float64), FrameStatus(outcome.status),
                           outcome.new_keyframe is not None, index)

    def poses(self) -> list[Pose]:
        """A `Pose` (index, timestamp, (4, 4) T_WC, mark) for every processed frame: the rows of ``trajectory.txt``,
        in order, its ``# <mark>`` comments included (keep ``p.mark == ""`` for the posed rows; skipped frames are
        not processed). At the poses the backend has now: its pending work is finished first."""
        self._settle()
        marks = self.pipeline.frame_marks()
        return [Pose(r.index, r.timestamp, np.asarray(T, dtype=np.float64), str(mark))
                for r, T, mark in zip(self.pipeline.results, self.pipeline.poses(), marks)]

    # -- the map -----------------------------------------------------------------------------------

    @overload
    def point_cloud(self, tensor: Literal[False] = False) -> "o3d.geometry.PointCloud": ...

    @overload
    def point_cloud(self, tensor: Literal[True]) -> "o3d.t.geometry.PointCloud": ...

    def point_cloud(self, tensor: bool = False) -> "o3d.geometry.PointCloud | o3d.t.geometry.PointCloud":
        """The raw union of the map (``pointcloud.ply``'s points), colours in [0, 1]: an
        ``open3d.geometry.PointCloud`` (float64), or with ``tensor=True`` an ``open3d.t.geometry.PointCloud`` on the
        CPU (``positions`` and ``colors`` float32, as Open3D's tensor SLAM makes them)."""
        import open3d as o3d

        from .mapping.export import fusion_noise, map_cloud

        m = self.cfg.map
        points, colours = map_cloud(self._snapshot(), m.conf_threshold, m.voxel_size, m.depth_max,
                                    fusion_noise(self.cfg))
        if tensor:
            cloud_t = o3d.t.geometry.PointCloud(o3d.core.Tensor.from_numpy(np.ascontiguousarray(points, np.float32)))
            cloud_t.point.colors = o3d.core.Tensor.from_numpy(np.ascontiguousarray(colours / 255.0, np.float32))
            return cloud_t
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
        cloud.colors = o3d.utility.Vector3dVector(colours.astype(np.float64) / 255.0)
        return cloud

    @overload
    def mesh(self, tensor: Literal[False] = False) -> "o3d.geometry.TriangleMesh": ...

    @overload
    def mesh(self, tensor: Literal[True]) -> "o3d.t.geometry.TriangleMesh": ...

    def mesh(self, tensor: bool = False) -> "o3d.geometry.TriangleMesh | o3d.t.geometry.TriangleMesh":
        """The TSDF mesh of the map (``mesh.ply``'s, cleaned up the same way), colours in [0, 1]: an
        ``open3d.geometry.TriangleMesh``, or with ``tensor=True`` an ``open3d.t.geometry.TriangleMesh`` on the CPU."""
        from .device import open3d_threads
        from .mapping.export import cleaned_mesh, tsdf_mesh

        t = self.cfg.tsdf
        with open3d_threads(self.cfg.runtime.threads):
            mesh = cleaned_mesh(tsdf_mesh(self._snapshot(), t, t.conf_threshold, self.device), t).cpu()
        return mesh if tensor else mesh.to_legacy()

    def save(self, run_dir: str | Path, overwrite: bool = False) -> Path:
        """Write the files ``pow3rmap run`` writes into ``run_dir`` (refused when it holds a run, unless
        ``overwrite``); returns the folder.

        Raises:
            OutputError: the folder holds a previous run, or an output could not be made or written (an empty
                TSDF, a full disk): what was written whole is kept, and summary.json's ``output_errors`` names the
                rest (docs/design.md §Errors).
        """
        from .outputs import check_output_dir
        from .runner import RunEnding, run_summary, write_outputs

        out = Path(run_dir)
        check_output_dir(out, overwrite)
        self._settle()
        source = _Source(self._resampler.out_shape if self._resampler is not None else (0, 0))
        summary = run_summary(self.cfg, "pow3rmap.Mapper", source, self.device, self.pipeline,
                              RunEnding(wall_s=self._seconds))
        error = write_outputs(out, self.cfg, self.pipeline, summary)
        if error is not None:
            raise error
        return out

    def export_colmap(self, folder: str | Path, points: int | None = None) -> Path:
        """A COLMAP text model of the map's keyframes (``folder/sparse/0``), with their images and depth
        (``pow3rmap export --colmap``; docs/map.md); ``points``: the map points' budget (default 100,000).
        Returns the folder. The mapper keeps only its keyframes' images: `save` the run and export every frame
        from a sequence with the CLI.

        Raises:
            OutputError: the folder exists and holds files, or cannot be written.
        """
        return self._export(folder, "colmap", points)

    def export_nerfstudio(self, folder: str | Path, points: int | None = None) -> Path:
        """nerfstudio's ``transforms.json`` of the map's keyframes, with their images, depth and the map points
        (``pow3rmap export --nerfstudio``; docs/map.md). As `export_colmap` otherwise."""
        return self._export(folder, "nerfstudio", points)

    def _export(self, folder: str | Path, kind: str, points: int | None) -> Path:
        from .mapping.splat import SPLAT_POINTS
        from .mapping.splat_sources import export_snapshot

        snapshot = self._snapshot()
        marks = self.pipeline.frame_marks()
        marked = {r.timestamp for r, mark in zip(self.pipeline.results, marks) if mark}
        target = Path(folder).absolute()
        export_snapshot(snapshot, self.cfg, self.pipeline.keyframe_marks(), marked, {target: (kind,)},
                        SPLAT_POINTS if points is None else points)
        return target

    def close(self) -> None:
        """Finish the backend's work, delete the spill file and give Open3D its threads back; the mapper takes no
        more frames."""
        try:
            self.pipeline.finish()
            self.pipeline.close()
        finally:
            self._runtime.close()

    def __enter__(self) -> "Mapper":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- helpers -----------------------------------------------------------------------------------

    def _settle(self) -> None:
        if self.pipeline.backend is not None:
            self.pipeline.backend.wait()

    def _snapshot(self):
        from .mapping.store import MapSnapshot

        if not self.pipeline.map:
            raise ValueError("the map is empty: track frames first")
        self._settle()
        return MapSnapshot.from_keyframes(self.pipeline.map, self.cfg.to_yaml())

    def _ground_truth(self, pose_gt) -> np.ndarray | None:
        """``pose_gt`` as a (4, 4) float64 pose, or a ValueError: it is missing where the oracle needs it, or is
        not a finite 4x4 matrix."""
        if pose_gt is None:
            if self.cfg.model.name == "oracle":
                raise ValueError("model='oracle' makes its pointmaps from ground-truth poses: give every frame's "
                                 "(4, 4) camera-to-world pose as track(..., pose_gt=T_WC)")
            return None
        T = np.asarray(pose_gt, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all() or not np.allclose(T[3], [0, 0, 0, 1]):
            raise ValueError(f"pose_gt must be a finite (4, 4) camera-to-world matrix, got shape {T.shape}")
        return T.copy()

    def _frame(self, index: int, rgb, depth, K, dist, timestamp: float, pose_gt: np.ndarray | None) -> Frame:
        """The frame at network resolution, after the checks of `track`."""
        from .io.preprocess import Calibration, Resampler

        rgb, depth, K = _checked(rgb, depth, K)
        H, W = depth.shape
        camera = (W, H, K.tobytes(), None if dist is None else np.asarray(dist, dtype=np.float64).tobytes())
        if camera != self._camera:
            calibration = Calibration(K[0, 0], K[1, 1], K[0, 2], K[1, 2], 1000.0,
                                      None if dist is None else tuple(float(d) for d in np.ravel(dist)), W, H)
            self._resampler = Resampler(W, H, calibration, self.cfg.data.long_side, self.cfg.data.multiple)
            self._camera = camera
        r = self._resampler
        return Frame(index, timestamp, r.rgb(rgb), r.depth(depth), r.K_out.copy(), pose_gt, f"frame {index}")


@dataclass(frozen=True)
class _Source:
    """What `run_summary` reads of a source."""

    out_shape: tuple[int, int]
    format: str = "api"


def _config(config, overrides: dict) -> Config:
    """The `Config` of ``config`` (path, dict or Config) with ``overrides`` (the arguments given) applied last, as
    ``section.key=value`` settings (what ``--set`` takes)."""
    settings = {k.replace("__", ".", 1): v for k, v in overrides.items()}
    if isinstance(config, Config):
        config = config.to_dict()
    if isinstance(config, dict):
        settings = {**{f"{section}.{key}": v for section, values in config.items() for key, v in values.items()},
                    **settings}
        config = None
    return load_config(config, [f"{key}={_yaml_scalar(v)}" for key, v in settings.items()])


def _yaml_scalar(value) -> str:
    """``value`` as one line of YAML (what `load_config` parses an override's value with)."""
    import yaml  # type: ignore[import-untyped, unused-ignore]  # no stubs here (types-PyYAML)

    return yaml.safe_dump(value, default_flow_style=True).strip().replace("\n...", "")


def metres(depth, depth_scale: float | None) -> np.ndarray:
    """``depth`` in metres: float depth as it is, integer sensor depth divided by ``depth_scale`` (units per metre);
    a ValueError for integer depth without a scale, a scale given with float depth, or anything else."""
    depth = np.asarray(depth)
    if depth.dtype.kind in "ui":
        if depth_scale is None or not np.isfinite(depth_scale) or depth_scale <= 0:
            raise ValueError(f"{depth.dtype} depth needs depth_scale= (its units per metre: 1000.0 for millimetres, "
                             f"5000.0 for TUM's PNGs), got {depth_scale!r}")
        from .io.datasets.images import integer_depth_metres

        return np.where(depth > 0, integer_depth_metres(depth, depth_scale), np.float32(0.0))
    if depth_scale is not None:
        raise ValueError(f"depth_scale is for integer sensor depth; {depth.dtype} depth is read as metres "
                         "(leave depth_scale out)")
    return depth


def _checked(rgb, depth, K) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The frame's arrays, or a ValueError naming the rule they break."""
    rgb, depth, K = np.asarray(rgb), np.asarray(depth), np.asarray(K, dtype=np.float64)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be an (H, W, 3) uint8 image, got {rgb.shape} {rgb.dtype}")
    if depth.ndim != 2 or depth.dtype not in (np.float32, np.float64):
        raise ValueError(f"depth must be an (H, W) float32 map in metres, or integer sensor units with depth_scale=, "
                         f"got {depth.shape} {depth.dtype}")
    if depth.shape != rgb.shape[:2]:
        raise ValueError(f"depth {depth.shape} and rgb {rgb.shape[:2]} must have the same size (registered)")
    valid = depth[np.isfinite(depth) & (depth > 0)]
    median = float(np.median(valid)) if valid.size else 0.0
    if median > MAX_MEDIAN_DEPTH_M:
        raise ValueError(f"depth must be in metres: its median is {median:.0f} "
                         f"(> {MAX_MEDIAN_DEPTH_M:g} m; millimetres given as metres?)")
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise ValueError(f"K must be a finite 3x3 intrinsic matrix, got shape {K.shape}")
    if K[0, 0] == 0 or K[1, 1] == 0 or abs(np.linalg.det(K)) < 1e-12 or not np.allclose(K[2], [0, 0, 1]):
        raise ValueError("K must be a pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy != 0 "
                         "(it is singular)")
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    return np.ascontiguousarray(rgb), depth, K
