"""TSDF fusion of a stored map into a triangle mesh (Open3D tensor ``VoxelBlockGrid``).

Pipeline: :func:`integrate_tsdf` (every keyframe's depth, at its final pose, into a sparse voxel
grid) -> :func:`extract_mesh` (marching cubes) -> :func:`clean_mesh` (optional, pymeshlab) ->
:func:`write_mesh` (atomic ``.ply`` / ``.obj``).

Units: metres in the world frame of the map. Poses are ``T_WC`` camera-to-world matrices and may be
similarities ``[[s·R, t], [0, 1]]``; Open3D only knows rigid cameras, so each Sim(3) camera is fused
as the rigid camera ``(R, t)`` seeing the depth ``s·z`` (a point X_c of the Sim(3) camera lies at
``s·R·X_c + t``, which is where the rigid camera puts ``s·X_c``; scaling X_c scales its z alike and
keeps it on the same pixel ray).

Devices: the grid, and the depth/colour images, live on the ``device`` argument (CPU or CUDA);
intrinsic and extrinsic tensors are Float64 on the CPU, as Open3D requires.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import open3d as o3d

from ..geometry.lie import open3d_extrinsic, rigid_pose_and_scale
from ..io.checked_write import checked_write
from .store import MapSnapshot

__all__ = ["integrate_tsdf", "extract_mesh", "canonical_order", "clean_mesh", "write_mesh"]

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".ply", ".obj", ".glb", ".gltf")  # glTF: what game engines and web viewers open


def _new_grid(voxel_size: float, block_count: int, device: o3d.core.Device) -> o3d.t.geometry.VoxelBlockGrid:
    f32 = o3d.core.float32
    return o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(f32, f32, f32),
        attr_channels=((1), (1), (3)),
        voxel_size=voxel_size,
        block_resolution=16,
        block_count=block_count,
        device=device,
    )


def integrate_tsdf(
    snapshot: MapSnapshot,
    *,
    voxel_size: float = 0.01,
    trunc_voxels: float = 4.0,
    depth_max: float = 4.0,
    conf_threshold: float = 0.0,
    block_count: int | None = None,
    device: o3d.core.Device = o3d.core.Device("CPU:0"),
) -> o3d.t.geometry.VoxelBlockGrid:
    """Fuse every keyframe of ``snapshot`` (depth + colour, at its final pose) into a TSDF grid.

    Args:
        snapshot: the map; per entry ``T_WC`` (4, 4), ``K`` (3, 3), ``depth`` (H, W) float32 z-depth
            in metres (0 = none), ``conf`` (H, W), ``rgb`` (H, W, 3) uint8.
        voxel_size: metres (world units).
        trunc_voxels: truncation distance of the TSDF, in voxels (trunc = trunc_voxels·voxel_size).
        depth_max: metres; pixels farther than this (in world units, i.e. after the Sim(3) scale is
            applied to the depth) are ignored.
        conf_threshold: pixels with ``conf <= conf_threshold`` are ignored (the default 0 drops the
            pixels without a prediction).
        block_count: capacity of the block hash map. None (the default): exactly the blocks the entries touch,
            found in a first pass over them (Open3D's own `compute_unique_block_coordinates`, whose results
            the integration then reuses, so the pass costs little of the integration), plus one
            entry's batch (Open3D grows the map when a batch would not fit). An int
            PREALLOCATES block_count × 80 KiB (a block is 16³ voxels of 20 bytes), used or not; Open3D's hash
            map grows by itself when full (checked on the CPU with Open3D 0.20: a small capacity grew, at the
            cost of rehashing on every frame that grows it and a peak of three capacities while it copies). Open3D
            errors (e.g. out of device memory) propagate as RuntimeError.
        device: where the grid lives, e.g. ``o3d.core.Device("CUDA:0")``.

    Returns:
        The grid, with attributes ``tsdf`` (1), ``weight`` (1) and ``color`` (3, floats in [0, 1]).
    """
    if voxel_size <= 0 or trunc_voxels <= 0 or depth_max <= 0:
        raise ValueError("voxel_size, trunc_voxels and depth_max must be positive")
    # Open3D's bindings take only Python floats for these (an int is a TypeError).
    return _integrate(snapshot, float(voxel_size), float(trunc_voxels), float(depth_max), conf_threshold, block_count,
                      device)


def _integrate(snapshot, voxel_size, trunc_voxels, depth_max, conf_threshold, block_count, device):
    # Each entry's blocks first (a few kB each; its depth image is made again below, not kept): they size the
    # grid when block_count is None, then the integration reuses them.
    probe = _new_grid(voxel_size, 1, device)
    coords = []
    for i in range(len(snapshot)):
        view = _view(snapshot, i, conf_threshold, device)
        coords.append(None if view is None else probe.compute_unique_block_coordinates(
            *view, 1.0, depth_max, trunc_voxels))
    if block_count is None:
        # Open3D grows (doubles) the hash map when the blocks already there and one entry's batch to insert would
        # not fit, so that batch's room comes on top: the 500-frame kitchen's 1981 blocks get a capacity of 2579.
        touched = [c for c in coords if c is not None]
        block_count = _distinct_blocks(touched) + max((len(c) for c in touched), default=0)
    vbg = _new_grid(voxel_size, max(int(block_count), 1), device)
    for i, blocks in enumerate(coords):
        if blocks is None:
            continue  # nothing to fuse; skipping also keeps Open3D off its empty-input path
        depth_img, intrinsic, extrinsic = _view(snapshot, i, conf_threshold, device)
        # Open3D's float-depth path wants a float32 colour (uint8 colour is only accepted with uint16
        # depth); the stored values come back unchanged from extract_triangle_mesh, so use [0, 1].
        rgb = np.ascontiguousarray(snapshot.rgb[i], dtype=np.float32) / np.float32(255.0)
        color_img = o3d.t.geometry.Image(o3d.core.Tensor(rgb)).to(device)
        # depth_scale 1: our depth is already metres in float32.
        vbg.integrate(blocks, depth_img, color_img, intrinsic, extrinsic, 1.0, depth_max, trunc_voxels)
    return vbg


def _view(snapshot, i: int, conf_threshold: float, device):
    """Entry i's (depth image in metres at its pose's scale, intrinsic, extrinsic) for Open3D, or None when no
    pixel of it is fused."""
    rigid, s = rigid_pose_and_scale(snapshot.T_WC[i])
    z = np.asarray(snapshot.depth[i], dtype=np.float32) * np.float32(s)
    keep = (np.asarray(snapshot.conf[i]) > conf_threshold) & np.isfinite(z) & (z > 0)
    if not keep.any():
        return None
    z = np.where(keep, z, np.float32(0.0)).astype(np.float32)
    depth_img = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(z))).to(device)
    intrinsic = o3d.core.Tensor(np.asarray(snapshot.K[i], dtype=np.float64))
    extrinsic = o3d.core.Tensor(np.ascontiguousarray(open3d_extrinsic(rigid)))
    return depth_img, intrinsic, extrinsic


def _distinct_blocks(coords: list) -> int:
    """How many distinct blocks the (K_i, 3) int32 block coordinates of all entries name (a host read per entry:
    Open3D's concatenate flattens a list of one tensor)."""
    if not coords:
        return 1
    c = np.concatenate([t.cpu().numpy() for t in coords]).astype(np.int64) + (1 << 20)  # ±2^20 blocks
    return int(np.unique((c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]).size)


def extract_mesh(vbg: o3d.t.geometry.VoxelBlockGrid, weight_threshold: float = 1.0) -> o3d.t.geometry.TriangleMesh:
    """Marching cubes on the zero level set of the TSDF.

    Args:
        weight_threshold: Open3D keeps voxels whose weight is strictly above it; each frame adds 1,
            so the default 1.0 keeps surface seen by at least two keyframes (use e.g. 0.5 for one).

    Returns:
        Mesh on the grid's device: vertex ``positions`` (V, 3) float32 metres, ``colors`` (V, 3)
        float32 in [0, 1], ``normals`` (V, 3); ``indices`` (F, 3) int32. Empty if nothing was fused.
    """
    device = vbg.hashmap().device
    if vbg.hashmap().size() == 0:
        # Open3D cannot run marching cubes on an empty grid; give an empty mesh of the same layout.
        mesh = o3d.t.geometry.TriangleMesh(device)
        mesh.vertex.positions = o3d.core.Tensor.zeros((0, 3), o3d.core.float32, device)
        mesh.vertex.colors = o3d.core.Tensor.zeros((0, 3), o3d.core.float32, device)
        mesh.triangle.indices = o3d.core.Tensor.zeros((0, 3), o3d.core.int32, device)
        return mesh
    mesh = vbg.extract_triangle_mesh(weight_threshold, -1)
    if "colors" in mesh.vertex:
        # The TSDF's running colour average rounds saturated channels to 1.0000001 in float32 (236 of 91,666
        # vertices of the bundled map): in [0, 1] here, not clamped by the writer with a warning.
        mesh.vertex.colors = mesh.vertex.colors.clip(0.0, 1.0)
    return canonical_order(mesh)


def canonical_order(mesh: o3d.t.geometry.TriangleMesh) -> o3d.t.geometry.TriangleMesh:
    """The same mesh with vertices sorted by (x, y, z) and faces by their vertex indices.

    Open3D's voxel hash map hands blocks out in an order that depends on its threads, so marching cubes
    numbers the same vertices differently from run to run; the values themselves do not change (each
    voxel is fused by one thread, frame after frame). Sorted, the same map gives the same file. Each
    face is rotated to start at its smallest index, which keeps its orientation.
    """
    if "indices" not in mesh.triangle or mesh.triangle.indices.shape[0] == 0:
        return mesh
    device = mesh.device
    V = mesh.vertex.positions.cpu().numpy()
    order = np.lexsort((V[:, 2], V[:, 1], V[:, 0]))
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    F = rank[mesh.triangle.indices.cpu().numpy().astype(np.int64)]
    F = np.take_along_axis(F, (np.argmin(F, axis=1)[:, None] + np.arange(3)) % 3, axis=1)
    F = F[np.lexsort((F[:, 2], F[:, 1], F[:, 0]))]
    out = o3d.t.geometry.TriangleMesh(o3d.core.Device("CPU:0"))
    for name in ("positions", "colors", "normals"):
        if name in mesh.vertex:
            setattr(out.vertex, name, o3d.core.Tensor(np.ascontiguousarray(getattr(mesh.vertex, name).cpu().numpy()[order])))
    out.triangle.indices = o3d.core.Tensor(np.ascontiguousarray(F.astype(np.int32)))
    return out.to(device)


def clean_mesh(
    mesh: o3d.t.geometry.TriangleMesh,
    *,
    min_component_diameter_fraction: float = 0.05,
    decimate_to_faces: int | None = None,
) -> o3d.t.geometry.TriangleMesh:
    """Remove duplicates and small pieces, optionally decimate, with pymeshlab.

    Steps: duplicate vertices, duplicate and zero-area faces, connected components whose bounding-box
    diagonal is below ``min_component_diameter_fraction`` of the whole mesh's diagonal, unreferenced
    vertices; then, if ``decimate_to_faces`` is given and smaller than the face count, quadric
    edge-collapse decimation to that many faces.

    If pymeshlab is not installed the input mesh is returned unchanged and a warning is logged.

    Returns:
        A new mesh on the input's device with ``positions`` and ``colors`` (if the input had them) per
        vertex and ``indices`` (F, 3) int32 (normals are dropped: they would be stale after
        decimation; ``compute_vertex_normals()`` recomputes them).
    """
    try:
        import pymeshlab
    except ImportError:
        log.warning("pymeshlab is not installed: the mesh is written without clean-up (pip install pymeshlab)")
        return mesh
    if mesh.vertex.positions.shape[0] == 0 or "indices" not in mesh.triangle or mesh.triangle.indices.shape[0] == 0:
        return mesh

    device = mesh.device
    V = mesh.vertex.positions.cpu().numpy().astype(np.float64)
    F = mesh.triangle.indices.cpu().numpy().astype(np.int32)
    has_colour = "colors" in mesh.vertex
    kwargs = {}
    if has_colour:
        rgb = np.clip(mesh.vertex.colors.cpu().numpy().astype(np.float64), 0.0, 1.0)
        kwargs["v_color_matrix"] = np.concatenate([rgb, np.ones((len(rgb), 1))], axis=1)  # RGBA in [0, 1]
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=V, face_matrix=F, **kwargs))
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    if min_component_diameter_fraction > 0:
        ms.meshing_remove_connected_component_by_diameter(
            mincomponentdiag=pymeshlab.PercentageValue(100.0 * min_component_diameter_fraction), removeunref=True)
    ms.meshing_remove_unreferenced_vertices()
    if decimate_to_faces is not None and ms.current_mesh().face_number() > decimate_to_faces:
        ms.meshing_decimation_quadric_edge_collapse(
            targetfacenum=int(decimate_to_faces), preservenormal=True, preservetopology=False, autoclean=True)
    m = ms.current_mesh()
    out = o3d.t.geometry.TriangleMesh(o3d.core.Device("CPU:0"))
    out.vertex.positions = o3d.core.Tensor(np.ascontiguousarray(m.vertex_matrix(), dtype=np.float32))
    out.triangle.indices = o3d.core.Tensor(np.ascontiguousarray(m.face_matrix(), dtype=np.int32))
    if has_colour:
        out.vertex.colors = o3d.core.Tensor(np.ascontiguousarray(m.vertex_color_matrix()[:, :3], dtype=np.float32))
    return out.to(device)


def write_mesh(path: str | Path, mesh: o3d.t.geometry.TriangleMesh) -> None:
    """Write ``mesh`` atomically as binary ``.ply``, ``.obj``, binary glTF ``.glb`` or text glTF ``.gltf`` (chosen
    by the extension; glTF keeps the vertex colours as float RGBA, ``COLOR_0``).

    Open3D's OBJ writer also writes a material file ``<stem>.mtl`` beside the ``.obj`` (and names it
    in the ``.obj``), and its glTF writer the buffer ``<stem>.bin`` beside the ``.gltf``; they are moved next
    to the target too, replacing any file of that name.

    Raises:
        ValueError: any other extension. OSError: Open3D could not write the file whole (`checked_write`: no
            room, quietly); nothing is left of it.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise ValueError(f"{path}: unsupported mesh format {path.suffix!r} (use {', '.join(MESH_SUFFIXES)})")
    # Written under the final name in a temporary folder beside the target (same file system, and the
    # OBJ's reference to its .mtl stays right), then renamed, so a reader never sees half a file.
    tmp_dir = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        tmp = tmp_dir / path.name
        # Binary PLY (small, exact floats); OBJ and glTF have one encoding each, so Open3D's flag is not passed.
        options = {"write_ascii": False, "compressed": False} if suffix == ".ply" else {}
        cpu = mesh.cpu()
        need = mesh_bytes(cpu) if suffix == ".ply" else 0  # the free-space check before writing: PLY only
        checked_write(lambda: o3d.t.io.write_triangle_mesh(str(tmp), cpu, **options), tmp, need, path)
        side_files = [f for f in tmp_dir.iterdir() if f != tmp]
        for f in side_files + [tmp]:  # the mesh last: when it appears, its .mtl or .bin is already there
            os.chmod(f, 0o644)  # a mesh is meant to be shared, whatever the umask of the temp folder
            os.replace(f, path.parent / f.name)
    finally:
        shutil.rmtree(tmp_dir, ignore_errors=True)


def mesh_bytes(mesh: o3d.t.geometry.TriangleMesh) -> int:
    """The bytes of ``mesh`` as a binary PLY, as Open3D writes one: positions and normals as doubles, colours as
    bytes, any other vertex attribute as stored, and each triangle as a one-byte count and three 4-byte indices
    (the header's few hundred bytes aside)."""
    per_element = {"positions": 8, "normals": 8, "colors": 1}
    vertex = sum(mesh.vertex[k].num_elements() * per_element.get(k, mesh.vertex[k].dtype.byte_size())
                 for k in mesh.vertex)
    faces = int(mesh.triangle.indices.shape[0]) if "indices" in mesh.triangle else 0
    return int(vertex + 13 * faces)
