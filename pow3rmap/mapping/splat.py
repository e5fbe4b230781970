"""The map for Gaussian-splatting and NeRF trainers: a COLMAP text model and a nerfstudio ``transforms.json``
(``pow3rmap export --colmap DIR`` / ``--nerfstudio DIR``, `Mapper.export_colmap`; docs/map.md, "COLMAP and
nerfstudio").

A folder holds ``images/`` (the undistorted, resized colour the run used, PNG), ``depths/`` (16-bit PNG,
millimetres, 0 = none) and, as asked, ``sparse/0/{cameras,images,points3D}.txt`` and ``transforms.json`` with
``sparse_pc.ply``. Conventions:

- COLMAP: world-to-camera ``R_CW``, ``t_CW`` (quaternion ``qw qx qy qz``), OpenCV camera axes; a pixel's centre at
  ``(u + 0.5, v + 0.5)`` (COLMAP's), where pow3rmap puts it at ``(u, v)``: ``cx = K[0, 2] + 0.5``.
- nerfstudio: camera-to-world ``transform_matrix`` in OpenGL camera axes (x right, y up, z back): the OpenCV
  camera-to-world with its y and z columns negated; its rays leave pixel ``(u + 0.5, v + 0.5)``, so ``cx`` is
  COLMAP's.
- Map points: the raw union (``pointcloud.ply``'s) subsampled to a budget with a fixed seed; a point's track holds
  the exported images that see it: it projects inside the image, in front, within `visible_within` of that
  image's depth. A point no image sees is left out.

Everything is written into a staging folder beside the target, renamed into place when complete.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from ..geometry.lie import rigid_pose_and_scale
from ..outputs import OutputError, existing_parent

SPLAT_POINTS = 100_000  # the map points' budget (points3D.txt, sparse_pc.ply) unless told otherwise
DEPTH_UNIT_M = 0.001  # a depth PNG's unit: millimetres (nerfstudio's depth_unit_scale_factor)
COLMAP_MODEL = Path("sparse") / "0"
KINDS = ("colmap", "nerfstudio")


def visible_within(z: np.ndarray) -> np.ndarray:
    """How far (metres) a projected point's depth may be from the image's depth at its pixel to count as seen:
    3 cm, or 2 % of the depth beyond 1.5 m (a 1 cm voxel's mean and the sensor's noise; an occluded point is
    further)."""
    return np.maximum(0.03, 0.02 * z)


@dataclass(frozen=True)
class View:
    """One exported image.

    Attributes:
        frame_index: the source frame; timestamp: seconds.
        T_WC: (4, 4) float64 rigid camera-to-world pose (OpenCV axes).
        K: (3, 3) float64 intrinsics at (H, W), pixel centres at integers (pow3rmap's convention).
        rgb: (H, W, 3) uint8; depth: (H, W) float32 metres along the optical axis, 0 = none.
    """

    frame_index: int
    timestamp: float
    T_WC: np.ndarray
    K: np.ndarray
    rgb: np.ndarray
    depth: np.ndarray


def view_of(frame_index: int, timestamp: float, T_WC: np.ndarray, K: np.ndarray, rgb: np.ndarray,
            depth: np.ndarray) -> View:
    """A `View` of a (possibly Sim(3)) pose: its rigid part, with the depth the rigid camera sees (× the scale)."""
    rigid, scale = rigid_pose_and_scale(np.asarray(T_WC, dtype=np.float64))
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32) * np.float32(scale)
    return View(int(frame_index), float(timestamp), rigid, np.asarray(K, dtype=np.float64), rgb, depth)


def subsample(points: np.ndarray, colours: np.ndarray, budget: int) -> tuple[np.ndarray, np.ndarray]:
    """At most ``budget`` of the points (a fixed seed, kept in their order), as float64 and uint8."""
    if budget < 1:
        raise ValueError(f"the map points' budget must be at least 1, got {budget}")
    if len(points) > budget:
        keep = np.sort(np.random.default_rng(0).choice(len(points), budget, replace=False))
        points, colours = points[keep], colours[keep]
    return np.asarray(points, dtype=np.float64), np.asarray(colours, dtype=np.uint8)


def observations(points: np.ndarray, view: View) -> tuple[np.ndarray, np.ndarray]:
    """The points ``view`` sees (`visible_within` its depth) and where: (M,) indices into ``points`` and (M, 2)
    float64 COLMAP image coordinates (pixel centres at +0.5)."""
    R, t = view.T_WC[:3, :3], view.T_WC[:3, 3]
    X = (points - t) @ R  # R^T (X - t), row by row
    z = X[:, 2]
    front = z > 1e-6
    K = view.K
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * X[:, 0] / z + K[0, 2]
        v = K[1, 1] * X[:, 1] / z + K[1, 2]
    H, W = view.depth.shape
    iu, iv = np.floor(np.where(front, u, -1.0) + 0.5), np.floor(np.where(front, v, -1.0) + 0.5)
    inside = front & (iu >= 0) & (iu < W) & (iv >= 0) & (iv < H)
    ids = np.flatnonzero(inside)
    d = view.depth[iv[ids].astype(np.int64), iu[ids].astype(np.int64)].astype(np.float64)
    seen = (d > 0) & (np.abs(z[ids] - d) <= visible_within(d))
    ids = ids[seen]
    return ids, np.stack([u[ids] + 0.5, v[ids] + 0.5], axis=1)


def opengl_camera_to_world(T_WC: np.ndarray) -> np.ndarray:
    """nerfstudio's ``transform_matrix``: the OpenCV camera-to-world with its y and z axes negated (OpenGL: x right,
    y up, z back)."""
    T = np.array(T_WC, dtype=np.float64)
    T[:3, 1:3] *= -1.0
    return T


def depth_png(depth: np.ndarray) -> np.ndarray:
    """(H, W) uint16 millimetres of a depth map in metres (0 = none, and beyond 65.535 m)."""
    mm = np.rint(np.where(np.isfinite(depth), depth, 0.0) / DEPTH_UNIT_M)
    return np.where((mm > 0) & (mm <= 65535), mm, 0).astype(np.uint16)


def colmap_intrinsics(K: np.ndarray) -> tuple[float, float, float, float]:
    """fx, fy, cx, cy in COLMAP's (and nerfstudio's) pixel convention: centres at +0.5."""
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]) + 0.5, float(K[1, 2]) + 0.5


@dataclass
class _Image:
    """What a writer keeps of a view once its files are written."""

    name: str
    camera: int
    frame_index: int
    timestamp: float
    T_WC: np.ndarray
    point_ids: np.ndarray
    xy: np.ndarray


@dataclass
class SplatFolder:
    """One export folder being written: its staging folder, the views written so far, the map points.

    Use `open`, `add` each view, then `finish` (renames the staging folder into place) or `discard`.
    """

    target: Path
    kinds: tuple[str, ...]
    points: np.ndarray
    colours: np.ndarray
    staging: Path = field(init=False)
    images: list[_Image] = field(default_factory=list)
    cameras: list[tuple[int, int, tuple[float, ...]]] = field(default_factory=list)

    @classmethod
    def open(cls, target: str | Path, kinds: Iterable[str], points: np.ndarray, colours: np.ndarray) -> "SplatFolder":
        """Check ``target`` (a new or empty folder) and make its staging folder beside it."""
        target = Path(target).absolute()
        check_target(target)
        folder = cls(target, tuple(k for k in KINDS if k in set(kinds)), points, colours)
        folder.staging = target.parent / f".{target.name}.partial-{os.getpid()}"
        shutil.rmtree(folder.staging, ignore_errors=True)
        for sub in ("images", "depths") + ((str(COLMAP_MODEL),) if "colmap" in folder.kinds else ()):
            (folder.staging / sub).mkdir(parents=True)
        return folder

    def add(self, view: View) -> None:
        """Write the view's image and depth and find the map points it sees."""
        import cv2

        name = f"frame_{view.frame_index:06d}.png"
        taken = {image.name for image in self.images}
        n = 1
        while name in taken:  # a resumed map's sessions may share frame indices
            name, n = f"frame_{view.frame_index:06d}_{n}.png", n + 1
        H, W = view.depth.shape
        camera = (W, H, colmap_intrinsics(view.K))
        if camera not in self.cameras:
            self.cameras.append(camera)
        for path, image in ((self.staging / "images" / name, cv2.cvtColor(view.rgb, cv2.COLOR_RGB2BGR)),
                            (self.staging / "depths" / name, depth_png(view.depth))):
            if not cv2.imwrite(str(path), image):
                raise OutputError("cannot write the image (no room?)", self.target / path.relative_to(self.staging))
        ids, xy = observations(self.points, view)
        self.images.append(_Image(name, self.cameras.index(camera) + 1, view.frame_index, view.timestamp, view.T_WC, ids,
                                  xy))

    def finish(self) -> dict:
        """Write the model files, move the folder into place; returns what it holds (counts)."""
        from ..io.ply import write_point_cloud

        if not self.images:
            raise OutputError("no frame to export (every frame is marked, or none was posed)", self.target)
        seen = np.unique(np.concatenate([image.point_ids for image in self.images]))
        if "colmap" in self.kinds:
            write_colmap_model(self.staging / COLMAP_MODEL, self.cameras, self.images, self.points, self.colours)
        if "nerfstudio" in self.kinds:
            write_point_cloud(self.staging / "sparse_pc.ply", self.points[seen].astype(np.float32), self.colours[seen])
            text = json.dumps(nerfstudio_transforms(self.cameras, self.images), indent=2) + "\n"
            (self.staging / "transforms.json").write_text(text, encoding="utf-8")
        if self.target.is_dir():
            self.target.rmdir()  # empty (`check_target`): replaced by the complete folder
        os.replace(self.staging, self.target)
        return {"images": len(self.images), "points": int(len(seen)),
                "observations": int(sum(len(image.point_ids) for image in self.images))}

    def discard(self) -> None:
        shutil.rmtree(self.staging, ignore_errors=True)


def check_target(target: Path) -> None:
    """An `OutputError` unless ``target`` is a new or empty folder whose parent can be written."""
    if target.exists() and (not target.is_dir() or any(target.iterdir())):
        raise OutputError("an export goes into a new or empty folder, and this one holds files", target)
    parent = existing_parent(target.parent)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError("the output folder is not writable", parent)


def _quaternion_wxyz(R: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return [float(w), float(x), float(y), float(z)]


def write_colmap_model(folder: Path, cameras: list, images: list[_Image], points: np.ndarray,
                       colours: np.ndarray) -> None:
    """cameras.txt (PINHOLE), images.txt (world-to-camera pose, the 2D points of the map points each sees) and
    points3D.txt (the points some image sees, with their tracks) in COLMAP's text format."""
    lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
             f"# Number of cameras: {len(cameras)}"]
    lines += [f"{i} PINHOLE {w} {h} " + " ".join(repr(p) for p in params) for i, (w, h, params) in
              enumerate(cameras, 1)]
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {len(images)}"]
    for i, image in enumerate(images, 1):
        R, t = image.T_WC[:3, :3], image.T_WC[:3, 3]
        q, t_cw = _quaternion_wxyz(R.T), (-R.T @ t).tolist()
        lines.append(" ".join([str(i), *map(repr, q), *map(repr, t_cw), str(image.camera), image.name]))
        pairs = zip(image.xy.tolist(), image.point_ids.tolist())
        lines.append(" ".join(f"{x!r} {y!r} {p + 1}" for (x, y), p in pairs))  # exact: none rounds out of the image
    (folder / "images.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
    point = np.concatenate([image.point_ids for image in images])
    image_id = np.concatenate([np.full(len(image.point_ids), i, dtype=np.int64) for i, image in enumerate(images, 1)])
    index_2d = np.concatenate([np.arange(len(image.point_ids)) for image in images])
    order = np.argsort(point, kind="stable")
    point, image_id, index_2d = point[order], image_id[order], index_2d[order]
    starts = np.flatnonzero(np.r_[True, point[1:] != point[:-1]]) if len(point) else np.zeros(0, dtype=np.int64)
    ends = np.r_[starts[1:], len(point)]
    lines = ["# 3D point list with one line of data per point:",
             "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
             f"# Number of points: {len(starts)}"]
    for a, b in zip(starts.tolist(), ends.tolist()):
        p = int(point[a])
        X, c = points[p].tolist(), colours[p].tolist()
        track = " ".join(f"{i} {j}" for i, j in zip(image_id[a:b].tolist(), index_2d[a:b].tolist()))
        lines.append(f"{p + 1} {X[0]!r} {X[1]!r} {X[2]!r} {c[0]} {c[1]} {c[2]} 0 {track}")
    (folder / "points3D.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")


def nerfstudio_transforms(cameras: list, images: list[_Image]) -> dict:
    """transforms.json's content: one camera for all frames (per-frame intrinsics where the cameras differ)."""
    def intrinsics(camera) -> dict:
        w, h, (fx, fy, cx, cy) = camera
        return {"fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": w, "h": h}

    frames = []
    for image in images:
        frame = {"file_path": f"images/{image.name}", "depth_file_path": f"depths/{image.name}",
                 "transform_matrix": opengl_camera_to_world(image.T_WC).tolist(),
                 "frame_index": image.frame_index, "timestamp": image.timestamp}
        if len(cameras) > 1:
            frame.update(intrinsics(cameras[image.camera - 1]))
        frames.append(frame)
    shared = intrinsics(cameras[0]) if len(cameras) == 1 else {}
    return {"camera_model": "PINHOLE", **shared, "depth_unit_scale_factor": DEPTH_UNIT_M,
            "ply_file_path": "sparse_pc.ply", "frames": frames}


def write_splat(targets: dict[Path, tuple[str, ...]], views: Iterable[View], points: np.ndarray,
                colours: np.ndarray) -> dict[Path, dict]:
    """Write each target folder (``{folder: kinds}``) from ``views``, read once; every folder is checked first, and
    none is left half-written. Returns each folder's counts (`SplatFolder.finish`)."""
    for target in targets:
        check_target(Path(target).absolute())
    folders: list[SplatFolder] = []
    try:
        for target, kinds in targets.items():
            folders.append(SplatFolder.open(target, kinds, points, colours))
        for view in views:
            for folder in folders:
                folder.add(view)
        return {folder.target: folder.finish() for folder in folders}
    finally:
        for folder in folders:
            folder.discard()
