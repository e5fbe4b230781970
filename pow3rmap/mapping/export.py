"""Map products of a map snapshot: the fused point cloud, the TSDF mesh (and its surface cloud), and
``pow3rmap export``, which rebuilds them from a finished run's map.npz without re-running SLAM."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import Config, load_config
from ..geometry.depth_noise import DepthNoise
from ..outputs import OutputError, check_writable, disk_errors


def fusion_noise(cfg) -> DepthNoise | None:
    """The noise model the map's depth is fused by (``cfg``: a `Config`): the sensor's for the sensor front end,
    whose entries are sensor depth; None (every reading alike) for predicted pointmaps."""
    return DepthNoise.from_config(cfg.depth_noise) if cfg.model.name == "sensor" else None


def map_cloud(snapshot, conf_threshold: float, voxel_size: float, depth_max: float,
              noise: DepthNoise | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The raw union of a map snapshot: (M, 3) float32 points and (M, 3) uint8 colours, averaged per ``voxel_size``
    voxel (every point when it is 0), each reading weighed by ``noise`` (`voxel_cloud.voxel_union`)."""
    from .voxel_cloud import voxel_union

    if voxel_size > 0:
        return voxel_union(snapshot, conf_threshold, depth_max, voxel_size, noise)
    return snapshot.world_points(conf_threshold, depth_max)


def tsdf_mesh(snapshot, cfg, conf_threshold: float, device):
    """The TSDF fusion of a map snapshot (``cfg``: the ``tsdf`` section) and its marching-cubes mesh, before
    clean-up: an Open3D tensor TriangleMesh on the grid's device, empty when the TSDF holds no surface."""
    from ..device import open3d_device
    from .tsdf import extract_mesh, integrate_tsdf

    vbg = integrate_tsdf(snapshot, voxel_size=cfg.voxel_size, trunc_voxels=cfg.trunc_voxels,
                         depth_max=cfg.depth_max, conf_threshold=conf_threshold, block_count=cfg.block_count,
                         device=open3d_device(device))
    return extract_mesh(vbg, weight_threshold=cfg.weight_threshold)


def cleaned_mesh(mesh, cfg):
    """``mesh`` cleaned up (and decimated) as the ``tsdf`` section ``cfg`` says, in canonical order."""
    from .tsdf import canonical_order, clean_mesh

    if cfg.clean or cfg.decimate_to_faces:
        return canonical_order(clean_mesh(mesh, decimate_to_faces=cfg.decimate_to_faces))
    return mesh


def check_suffix(path: Path, suffixes: tuple[str, ...], what: str) -> None:
    """An `OutputError` unless ``path`` ends in one of ``suffixes`` (the formats the ``what`` is written in)."""
    if path.suffix.lower() not in suffixes:
        raise OutputError(f"a {what} is written as {', '.join(suffixes[:-1])} or {suffixes[-1]}", path)


def export_point_cloud(snapshot, path: Path, conf_threshold: float, voxel_size: float, depth_max: float,
                       noise: DepthNoise | None = None) -> int:
    """Fused coloured cloud of a map snapshot to a PLY or PCD file (by ``path``'s suffix), readings weighed by
    ``noise``; returns the number of points written."""
    from ..io.ply import POINT_CLOUD_SUFFIXES, write_point_cloud

    check_suffix(path, POINT_CLOUD_SUFFIXES, "point cloud")
    points, colours = map_cloud(snapshot, conf_threshold, voxel_size, depth_max, noise)
    if len(points) == 0:
        raise OutputError(f"no map point has confidence above {conf_threshold}; lower the threshold", path)
    return write_point_cloud(path, points, colours)


def export_mesh(snapshot, path: Path, cfg, conf_threshold: float, device, surface: Path | None = None) -> tuple[int, int]:
    """TSDF fusion of a map snapshot, marching cubes, optional clean-up; returns (faces, surface points).

    ``surface``, if given, also gets the final mesh's vertices and colours as a point cloud (points on the
    fused surface, in the mesh's canonical order)."""
    from ..io.ply import write_point_cloud
    from .tsdf import MESH_SUFFIXES, write_mesh

    check_suffix(path, MESH_SUFFIXES, "mesh")
    mesh = tsdf_mesh(snapshot, cfg, conf_threshold, device)
    faces = int(mesh.triangle.indices.shape[0]) if "indices" in mesh.triangle else 0
    if faces == 0:
        raise OutputError("the TSDF holds no surface (lower tsdf.weight_threshold or the confidence threshold)",
                          path)
    mesh = cleaned_mesh(mesh, cfg)
    write_mesh(path, mesh)
    points = 0
    if surface is not None:
        V = mesh.vertex.positions.cpu().numpy()
        rgb = None
        if "colors" in mesh.vertex:
            rgb = np.clip(np.rint(mesh.vertex.colors.cpu().numpy() * 255.0), 0, 255).astype(np.uint8)
        points = write_point_cloud(surface, V, rgb)
    return int(mesh.triangle.indices.shape[0]), points


@dataclass(frozen=True)
class Export:
    """One product `export_run` wrote: ``kind`` (``mesh`` or ``point cloud``), its element count (faces or
    points), the map entries it was built from, and the file."""

    kind: str
    count: int
    entries: int
    path: Path


def export_run(run_dir: str, pcd: str | None, conf_threshold: float | None, voxel: float | None,
               mesh: str | None = None) -> list[Export]:
    """``pow3rmap export``: rebuild the point cloud (and optionally a TSDF mesh) of a finished run.

    A target whose folder is missing or not writable is refused before anything is built; a file the disk has no
    room for is an `OutputError` naming it and the space left (a mesh written before it stays)."""
    from ..device import resolve_device
    from ..io.ply import POINT_CLOUD_SUFFIXES
    from .store import MapSnapshot
    from .tsdf import MESH_SUFFIXES

    for path, suffixes, what in ((mesh, MESH_SUFFIXES, "mesh"), (pcd, POINT_CLOUD_SUFFIXES, "point cloud")):
        if path is not None:  # both before either is written: a bad second name must not leave the first behind
            check_suffix(Path(path), suffixes, what)
    run = Path(run_dir)
    if not run.is_dir():
        raise OutputError("not a run folder", run)
    mesh_target = check_writable(Path(mesh)) if mesh is not None else None  # before any work, both of them
    cloud_target = None  # --mesh alone writes no cloud, so the run folder may be read-only
    if pcd is not None or mesh is None:
        cloud_target = check_writable(Path(pcd) if pcd is not None else run / "pointcloud.ply")
    snapshot = MapSnapshot.load(run / "map.npz")
    cfg = load_config(run / "config.yaml") if (run / "config.yaml").is_file() else Config()
    written = []
    if mesh_target is not None:
        device = resolve_device(cfg.runtime.device)
        threshold = cfg.tsdf.conf_threshold if conf_threshold is None else conf_threshold
        with disk_errors(mesh_target):  # a full disk: one line naming the file and the space left
            faces, _ = export_mesh(snapshot, mesh_target, cfg.tsdf, threshold, device)
        written.append(Export("mesh", faces, len(snapshot), mesh_target))
    if cloud_target is None:
        return written
    with disk_errors(cloud_target):  # the mesh written before it stays
        n = export_point_cloud(snapshot, cloud_target,
                               cfg.map.conf_threshold if conf_threshold is None else conf_threshold,
                               cfg.map.voxel_size if voxel is None else voxel, cfg.map.depth_max, fusion_noise(cfg))
    written.append(Export("point cloud", n, len(snapshot), cloud_target))
    return written
