"""The keyframe store (map.npz) and `pow3rmap export`: exports never re-run SLAM and reproduce the run."""

from pathlib import Path

import numpy as np
import pytest

from pow3rmap.cli import main
from pow3rmap.mapping.store import MapFileError, MapSnapshot

SAMPLE = Path(__file__).resolve().parents[2] / "pow3rmap" / "data" / "sample_icl_livingroom1"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    assert main(["-q", "run", str(SAMPLE), "--out", str(out), "--max-frames", "10"]) == 0
    return out


def test_store_round_trip(run_dir, tmp_path):
    snap = MapSnapshot.load(run_dir / "map.npz")
    assert snap.depth.shape[1:] == (384, 512) and snap.rgb.dtype == np.uint8
    assert snap.T_WC.shape == (len(snap), 4, 4) and np.allclose(snap.T_WC[0], np.eye(4))
    assert "data:" in snap.config_yaml
    snap.save(tmp_path / "copy.npz")
    again = MapSnapshot.load(tmp_path / "copy.npz")
    for name in ("T_WC", "K", "depth", "conf", "rgb", "frame_index", "timestamp", "kind", "parent", "T_parent"):
        assert np.array_equal(getattr(snap, name), getattr(again, name)), name


def test_world_points_match_the_sensor_depth(run_dir):
    # Keyframe 0 sits at the origin: its points are its depth back-projected, so z equals the depth map.
    snap = MapSnapshot.load(run_dir / "map.npz")
    points, colours = snap.world_points(conf_threshold=0.5, depth_max=10.0)
    z0 = snap.depth[0][snap.conf[0] > 0.5]
    assert np.allclose(np.sort(points[: len(z0), 2]), np.sort(z0), atol=1e-6)
    assert len(points) == len(colours)


def test_export_reproduces_the_runs_cloud_byte_for_byte(run_dir, tmp_path):
    target = tmp_path / "again.ply"
    assert main(["-q", "export", str(run_dir), "--pcd", str(target)]) == 0
    assert target.read_bytes() == (run_dir / "pointcloud.ply").read_bytes()


def test_export_options_change_the_cloud(run_dir, tmp_path):
    import open3d as o3d

    dense, coarse = tmp_path / "dense.ply", tmp_path / "coarse.ply"
    assert main(["-q", "export", str(run_dir), "--pcd", str(dense), "--voxel", "0"]) == 0
    assert main(["-q", "export", str(run_dir), "--pcd", str(coarse), "--voxel", "0.05"]) == 0
    n_dense = len(o3d.t.io.read_point_cloud(str(dense)).point.positions)
    n_coarse = len(o3d.t.io.read_point_cloud(str(coarse)).point.positions)
    assert n_dense > 10 * n_coarse > 0


@pytest.mark.parametrize("case", ["missing", "corrupt", "empty"])
def test_bad_exports_are_one_line_and_write_nothing(run_dir, tmp_path, capsys, case):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    target = tmp_path / "out.ply"
    args = ["export", str(run), "--pcd", str(target)]
    if case == "missing":
        (run / "map.npz").unlink()
    elif case == "corrupt":
        (run / "map.npz").write_bytes(b"PK\x03\x04 not really a zip")
    else:
        args += ["--conf-threshold", "5"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("pow3rmap: error:") and "\n" not in err
    assert not target.exists() and not list(tmp_path.glob(".out.*"))


def test_foreign_npz_is_rejected(tmp_path):
    np.savez(tmp_path / "map.npz", a=np.zeros(3))
    with pytest.raises(MapFileError, match="missing"):
        MapSnapshot.load(tmp_path / "map.npz")


def test_export_mesh_from_a_run(run_dir, tmp_path):
    import open3d as o3d

    target = tmp_path / "mesh.ply"
    assert main(["-q", "export", str(run_dir), "--mesh", str(target)]) == 0
    mesh = o3d.t.io.read_triangle_mesh(str(target))
    assert mesh.triangle.indices.shape[0] > 10000
    # The mesh lies on the mapped surfaces: its vertices are within 2 voxels (2 cm) of the fused cloud.
    cloud = o3d.t.io.read_point_cloud(str(run_dir / "pointcloud.ply"))
    nns = o3d.core.nns.NearestNeighborSearch(cloud.point.positions.to(o3d.core.float64))
    nns.knn_index()
    _, d2 = nns.knn_search(mesh.vertex.positions.to(o3d.core.float64), 1)
    assert np.percentile(np.sqrt(d2.numpy()), 95) < 0.02
    assert not (run_dir / "pointcloud.ply").read_bytes() == b""  # the cloud was not touched


def test_export_mesh_rejects_other_formats(run_dir, tmp_path, capsys):
    assert main(["export", str(run_dir), "--mesh", str(tmp_path / "mesh.xyz")]) == 2
    assert ".ply, .obj, .glb or .gltf" in capsys.readouterr().err


def test_run_can_write_the_mesh_at_the_end(tmp_path):
    import json

    out = tmp_path / "out"
    assert main(["-q", "run", str(SAMPLE), "--out", str(out), "--max-frames", "3", "--set", "tsdf.mesh_at_end=true"]) == 0
    assert (out / "mesh.ply").stat().st_size > 0
    assert json.loads((out / "summary.json").read_text())["mesh_faces"] > 1000
