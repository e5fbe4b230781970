"""TSDF mesh export against known answers: depth maps rendered from a known scene with Open3D's ray caster."""

from __future__ import annotations

import logging
import stat
import sys

import numpy as np
import open3d as o3d
import pytest

from pow3rmap.geometry.lie import open3d_extrinsic
from pow3rmap.mapping.store import MapSnapshot
from pow3rmap.geometry.lie import rigid_pose_and_scale
from pow3rmap.mapping.tsdf import clean_mesh, extract_mesh, integrate_tsdf, write_mesh

VOXEL = 0.01
BLOCKS = 2000  # the default 50000 preallocates ~4 GB (16³ voxels × 20 bytes a block); the CPU table grows
H, W = 96, 128
K = np.array([[100.0, 0.0, 63.5], [0.0, 100.0, 47.5], [0.0, 0.0, 1.0]])


def _scene() -> o3d.t.geometry.TriangleMesh:
    """The inside of a 2.0 × 1.6 × 1.2 m room (walls, floor z = 0, ceiling), world z up.

    Seen from inside, a convex room occludes nothing, so every view agrees on which side of the surface
    a voxel lies and the fused zero level set is exact up to interpolation; convex objects would add
    the usual TSDF bulges at occluding edges (up to about the truncation distance), a property of
    projective TSDF fusion rather than of this code.
    """
    room = o3d.geometry.TriangleMesh.create_box(2.0, 1.6, 1.2).translate((-1.0, -0.8, 0.0))
    return o3d.t.geometry.TriangleMesh.from_legacy(room)


def _look_at(eye, target) -> np.ndarray:
    """T_WC of an OpenCV camera (x right, y down, z forward) at ``eye`` looking at ``target``."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    f = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, f], axis=1)
    T[:3, 3] = eye
    return T


def _render(scene_mesh, T_WC):
    """Z-depth (H, W) float32 (0 where the ray misses) and the world hit points (M, 3) of one view."""
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(scene_mesh)
    rays = rc.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(open3d_extrinsic(T_WC)), W, H)
    t_hit = rc.cast_rays(rays)["t_hit"].numpy()
    r = rays.numpy()
    hit = np.isfinite(t_hit)
    X_w = r[..., :3] + np.where(hit, t_hit, 0.0)[..., None] * r[..., 3:]
    # t_hit is a distance along the ray (in units of the ray direction); the camera z of the hit point
    # is the depth the map stores.
    X_c = (X_w - T_WC[:3, 3]) @ T_WC[:3, :3]
    depth = np.where(hit, X_c[..., 2], 0.0).astype(np.float32)
    return depth, X_w[hit].astype(np.float64)


def _snapshot(T_WC, depth, conf=None, rgb=None) -> MapSnapshot:
    n = len(T_WC)
    if rgb is None:
        rgb = np.zeros((n, H, W, 3), np.uint8)
        rgb[..., 0] = 200  # red everywhere: checks that the colour survives
    return MapSnapshot(
        T_WC=np.asarray(T_WC, np.float64), K=np.repeat(K[None], n, axis=0), depth=np.asarray(depth, np.float32),
        conf=np.ones((n, H, W), np.float32) if conf is None else np.asarray(conf, np.float32), rgb=rgb,
        frame_index=np.arange(n), timestamp=np.arange(n, dtype=np.float64), kind=np.zeros(n, np.int8),
        parent=np.full(n, -1, np.int64), T_parent=np.repeat(np.eye(4)[None], n, axis=0))


@pytest.fixture(scope="module")
def views():
    """Four overlapping views of the +x end of the room (its wall, corners, floor and ceiling)."""
    scene = _scene()
    eyes_targets = [((-0.5, -0.4, 0.7), (1.0, 0.3, 0.4)), ((-0.5, 0.4, 0.5), (1.0, -0.3, 0.6)),
                    ((-0.3, 0.0, 0.9), (1.0, 0.5, 0.3)), ((-0.6, 0.1, 0.4), (1.0, -0.5, 0.7))]
    poses = [_look_at(e, t) for e, t in eyes_targets]
    depths, hits = zip(*(_render(scene, T) for T in poses))
    return scene, np.stack(poses), np.stack(depths), hits


def _distance_to(scene_mesh, points: np.ndarray) -> np.ndarray:
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(scene_mesh)
    return rc.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def _nearest(points_from: np.ndarray, points_to: np.ndarray) -> np.ndarray:
    """Distance from each of ``points_from`` to its nearest neighbour among ``points_to`` (Open3D KD-tree)."""
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(points_to.astype(np.float32)))
    nns.knn_index()
    _, d2 = nns.knn_search(o3d.core.Tensor(points_from.astype(np.float32)), 1)
    return np.sqrt(d2.numpy()[:, 0])


def _vertices(snapshot, weight_threshold=1.0, **kwargs) -> np.ndarray:
    """Mesh vertex positions (V, 3) of a snapshot fused at VOXEL."""
    vbg = integrate_tsdf(snapshot, voxel_size=VOXEL, block_count=BLOCKS, **kwargs)
    return extract_mesh(vbg, weight_threshold).vertex.positions.numpy()


def test_a_grid_sized_from_the_map_holds_its_blocks_without_growing(views):
    # block_count None: the blocks the views touch are counted first, and the grid gets them plus one view's batch;
    # the fused grid is the one a large preallocated grid gives, and its hash map never had to grow (doubling).
    _, poses, depths, _ = views
    snap = _snapshot(poses, depths)
    sized = integrate_tsdf(snap, voxel_size=VOXEL)
    large = integrate_tsdf(snap, voxel_size=VOXEL, block_count=BLOCKS)
    blocks = sized.hashmap().size()
    assert blocks == large.hashmap().size() > 10
    assert blocks <= sized.hashmap().capacity() < 2 * blocks  # not grown: a doubling would leave >= 2 × blocks
    a, b = extract_mesh(sized, 0.5), extract_mesh(large, 0.5)
    order = lambda m: np.lexsort(m.vertex.positions.numpy().T)  # noqa: E731 (the hash maps' orders differ)
    assert np.array_equal(a.vertex.positions.numpy()[order(a)], b.vertex.positions.numpy()[order(b)])


def test_mesh_is_accurate_and_complete(views):
    scene, poses, depths, hits = views
    vbg = integrate_tsdf(_snapshot(poses, depths), voxel_size=VOXEL, block_count=BLOCKS)
    mesh = extract_mesh(vbg, weight_threshold=0.5)
    V = mesh.vertex.positions.numpy()
    assert len(V) > 1000 and mesh.triangle.indices.shape[0] > 1000
    # Accuracy: every vertex within one voxel of the true surface.
    assert _distance_to(scene, V).max() <= VOXEL
    # Completeness: the surface the cameras saw is meshed.
    gt = np.concatenate(hits)[::7]
    assert np.mean(_nearest(gt, V) <= 1.5 * VOXEL) >= 0.95
    # Colour kept (red channel 200/255, others 0).
    C = mesh.vertex.colors.numpy()
    assert np.allclose(np.median(C, axis=0), [200 / 255, 0, 0], atol=0.02)
    # The default threshold (seen by >= 2 keyframes) keeps a subset of it, as accurate.
    strict = extract_mesh(vbg).vertex.positions.numpy()
    assert 0 < len(strict) <= len(V) and _distance_to(scene, strict).max() <= VOXEL


def test_saturated_colours_stay_in_range(views):
    # White (255) fused from four views: Open3D's float32 running average gives some vertices 1.0000001, which its
    # PLY writer clamps with a warning; extract_mesh hands every writer colours in [0, 1].
    _, poses, depths, _ = views
    white = np.full((len(poses), H, W, 3), 255, np.uint8)
    colours = extract_mesh(integrate_tsdf(_snapshot(poses, depths, rgb=white), voxel_size=VOXEL), 0.5).vertex.colors
    C = colours.numpy()
    assert len(C) > 1000 and C.max() <= 1.0 and C.min() >= 1.0 - 1e-6


def test_sim3_pose_with_scaled_depth_matches_the_rigid_camera(views):
    scene, poses, depths, _ = views
    rigid = _vertices(_snapshot(poses, depths))
    sim_poses, sim_depths = poses.copy(), depths.copy()
    sim_poses[:, :3, :3] *= 2.0  # s = 2: a point X_c lands at 2·R·X_c + t ...
    sim_depths *= 0.5  # ... so half the depth gives the same world points
    assert np.isclose(rigid_pose_and_scale(sim_poses[0])[1], 2.0)
    sim = _vertices(_snapshot(sim_poses, sim_depths))
    assert abs(len(sim) - len(rigid)) <= 0.01 * len(rigid)
    assert _nearest(sim, rigid).max() <= VOXEL and _nearest(rigid, sim).max() <= VOXEL
    # Using the Sim(3) matrix as if it were rigid would be wrong: that mesh is off the surface.
    assert _distance_to(scene, sim).max() <= VOXEL


def test_conf_threshold_removes_pixels(views):
    _, poses, depths, hits = views
    conf = np.ones_like(depths)
    for i, T in enumerate(poses):
        # Low confidence wherever the pixel sees world y < 0.
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3d.core.Tensor(K), o3d.core.Tensor(open3d_extrinsic(T)), W, H).numpy()
        y_world = rays[..., 1] + depths[i] / (rays[..., 3:] @ T[:3, 2]) * rays[..., 4]
        conf[i][(depths[i] > 0) & (y_world < 0)] = 0.2
    snap = _snapshot(poses, depths, conf=conf)
    everything = _vertices(snap, weight_threshold=0.5, conf_threshold=0.0)
    confident = _vertices(snap, weight_threshold=0.5, conf_threshold=0.5)
    assert everything[:, 1].min() < -0.5
    assert confident[:, 1].min() > -4 * VOXEL  # only the truncation band reaches past y = 0
    assert len(confident) < 0.7 * len(everything)


def test_clean_mesh_drops_a_small_far_away_component():
    pytest.importorskip("pymeshlab")
    big = o3d.geometry.TriangleMesh.create_sphere(radius=0.5, resolution=30)
    small = o3d.geometry.TriangleMesh.create_box(0.02, 0.02, 0.02).translate((5.0, 5.0, 5.0))
    both = big + small
    both.vertex_colors = o3d.utility.Vector3dVector(np.tile([0.1, 0.5, 0.9], (len(both.vertices), 1)))
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(both)
    cleaned = clean_mesh(mesh)
    V = cleaned.vertex.positions.numpy()
    assert len(V) == len(big.vertices) and np.abs(V).max() <= 0.5 + 1e-6
    assert cleaned.triangle.indices.shape[0] == len(big.triangles)
    assert np.allclose(cleaned.vertex.colors.numpy(), [0.1, 0.5, 0.9], atol=1 / 255)  # pymeshlab keeps 8 bits
    decimated = clean_mesh(mesh, decimate_to_faces=200)
    assert 0 < decimated.triangle.indices.shape[0] <= 200


def test_clean_mesh_without_pymeshlab_returns_the_input(monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "pymeshlab", None)  # makes `import pymeshlab` raise ImportError
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(o3d.geometry.TriangleMesh.create_box())
    with caplog.at_level(logging.WARNING, logger="pow3rmap.mapping.tsdf"):
        assert clean_mesh(mesh) is mesh
    assert "pymeshlab" in caplog.text


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_write_mesh_round_trips(tmp_path, suffix):
    legacy = o3d.geometry.TriangleMesh.create_sphere(radius=0.3, resolution=10)
    legacy.vertex_colors = o3d.utility.Vector3dVector(np.tile([1.0, 0.0, 0.0], (len(legacy.vertices), 1)))
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(legacy)
    path = tmp_path / f"mesh{suffix}"
    write_mesh(path, mesh)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
    # No temporary file left behind; Open3D's OBJ writer adds a material file beside the mesh.
    expected = {path.name} | ({"mesh.mtl"} if suffix == ".obj" else set())
    assert {p.name for p in tmp_path.iterdir()} == expected
    again = o3d.t.io.read_triangle_mesh(str(path))
    assert again.vertex.positions.shape[0] == mesh.vertex.positions.shape[0]
    assert again.triangle.indices.shape[0] == mesh.triangle.indices.shape[0]


def test_write_mesh_rejects_other_formats(tmp_path):
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(o3d.geometry.TriangleMesh.create_box())
    with pytest.raises(ValueError, match=".xyz"):
        write_mesh(tmp_path / "mesh.xyz", mesh)
    assert not list(tmp_path.iterdir())


def test_empty_map_gives_an_empty_mesh():
    snap = _snapshot(np.eye(4)[None], np.zeros((1, H, W), np.float32))
    mesh = extract_mesh(integrate_tsdf(snap, voxel_size=VOXEL, block_count=BLOCKS))
    assert mesh.vertex.positions.shape[0] == 0
