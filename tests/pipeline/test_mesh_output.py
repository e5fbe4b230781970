"""`run`'s fused products: mesh.ply and surface.ply by default, --no-mesh, and a mesh that cannot be made or
written costing nothing else (one line, exit 2, every other output in place)."""

import errno
import json
from pathlib import Path

import numpy as np
import pytest

from pow3rmap.cli import main

SAMPLE = Path(__file__).resolve().parents[2] / "pow3rmap" / "data" / "sample_icl_livingroom1"
OTHERS = ("trajectory.txt", "keyframes.txt", "pointcloud.ply", "map.npz", "summary.json", "config.yaml")


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def test_run_writes_the_mesh_and_its_surface_cloud_by_default(tmp_path):
    import open3d as o3d
    import plyfile

    out = tmp_path / "out"
    assert main(["-q", "run", str(SAMPLE), "--out", str(out), "--max-frames", "5"]) == 0
    summary = _summary(out)
    assert summary["mesh_faces"] > 10000 and "mesh_error" not in summary
    assert set(summary["output_s"]) == {"store", "cloud", "mesh"}
    # The surface cloud is the mesh's vertices with their colours, stored as uchar: plyfile (raw properties)
    # and Open3D's legacy reader (what most scripts call) both read the mesh's vertex colours back.
    mesh = plyfile.PlyData.read(str(out / "mesh.ply"))["vertex"]
    surface = plyfile.PlyData.read(str(out / "surface.ply"))["vertex"]
    assert len(surface) == len(mesh) == summary["surface_points"]
    assert all(surface[c].dtype == np.uint8 for c in ("red", "green", "blue"))
    xyz = lambda v: np.stack([v["x"], v["y"], v["z"]], 1)  # noqa: E731
    rgb = lambda v: np.stack([v["red"], v["green"], v["blue"]], 1)  # noqa: E731
    np.testing.assert_array_equal(xyz(surface), xyz(mesh))
    np.testing.assert_array_equal(rgb(surface), rgb(mesh))
    assert rgb(surface).mean() > 40  # a lit living room, not black
    legacy = o3d.io.read_point_cloud(str(out / "surface.ply"))
    np.testing.assert_array_equal(np.rint(np.asarray(legacy.colors) * 255).astype(np.uint8), rgb(surface))
    # The surface lies on the raw cloud. That cloud is one mean point per 1 cm voxel, so a point exactly on the
    # same surface is up to ~0.9 cm from the nearest (half a voxel diagonal): measured median 0.60 cm, p95 1.30 cm.
    cloud = o3d.t.io.read_point_cloud(str(out / "pointcloud.ply")).point.positions.numpy()
    from pow3rmap.eval.geometry import nn_distances

    d = nn_distances(xyz(surface).astype(np.float64), cloud.astype(np.float64))
    assert np.median(d) < 0.008 and np.percentile(d, 95) < 0.016


def test_no_mesh_skips_both_fused_files(tmp_path):
    out = tmp_path / "out"
    assert main(["-q", "run", str(SAMPLE), "--out", str(out), "--max-frames", "3", "--no-mesh"]) == 0
    assert not (out / "mesh.ply").exists() and not (out / "surface.ply").exists()
    assert "mesh_faces" not in _summary(out) and "mesh" not in _summary(out)["output_s"]
    for name in OTHERS:
        assert (out / name).is_file(), name


def test_an_empty_mesh_is_one_line_and_the_rest_is_written(tmp_path, capsys):
    # No voxel is seen by 1000 views: the TSDF has no surface to extract.
    out = tmp_path / "out"
    code = main(["-q", "run", str(SAMPLE), "--out", str(out), "--max-frames", "3",
                 "--set", "tsdf.weight_threshold=1000"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith(f"pow3rmap: error: {out.absolute() / 'mesh.ply'}: the TSDF holds no surface")
    for name in OTHERS:
        assert (out / name).is_file(), name
    assert not (out / "mesh.ply").exists() and not (out / "surface.ply").exists()
    assert "no surface" in _summary(out)["mesh_error"]
    assert not list(tmp_path.glob(".out.partial-*"))


def test_no_room_for_the_mesh_is_one_line_and_the_rest_is_written(tmp_path, capsys, monkeypatch):
    import pow3rmap.mapping.tsdf as tsdf

    def full_disk(path, mesh):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(tsdf, "write_mesh", full_disk)
    out = tmp_path / "out"
    assert main(["-q", "run", str(SAMPLE), "--out", str(out), "--max-frames", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "mesh.ply: cannot write it (No space left on device; " in err[0], err
    assert "free on its disk); not written: mesh.ply, surface.ply; in place: " in err[0]
    assert _summary(out)["output_errors"] == {name: _summary(out)["mesh_error"].split(": ", 1)[1]
                                              for name in ("mesh.ply", "surface.ply")}
    for name in OTHERS:
        assert (out / name).is_file(), name
    assert len(np.loadtxt(out / "trajectory.txt", ndmin=2)) == 3
    assert not (out / "mesh.ply").exists()


@pytest.mark.parametrize("threads", [1, 2])
def test_the_mesh_does_not_depend_on_open3d_threads(tmp_path, threads):
    # runtime.deterministic gives Open3D one thread for tracking; the mesh is built with every thread and put in
    # a canonical order, so a run with one thread for everything writes the same bytes.
    out = tmp_path / "out"
    assert main(["-q", "run", str(SAMPLE), "--out", str(out), "--max-frames", "3",
                 "--set", f"runtime.threads={threads}"]) == 0
    first = (out / "mesh.ply").read_bytes()
    assert main(["-q", "run", str(SAMPLE), "--out", str(out), "--max-frames", "3", "--overwrite"]) == 0
    assert (out / "mesh.ply").read_bytes() == first
