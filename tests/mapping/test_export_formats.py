"""The formats the next tool opens, each read back by a library other than Open3D (which writes them) and compared
with the run's own PLY files read by plyfile: `pow3rmap export --mesh PATH.glb|.gltf` (pygltflib) and
`--pcd PATH.pcd` for PCL and ROS tools (pypcd4)."""

from pathlib import Path

import numpy as np
import pytest

from pow3rmap.cli import main
from pow3rmap.testing import BUNDLED_SAMPLE


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "out"
    assert main(["-q", "run", str(BUNDLED_SAMPLE), "--out", str(out), "--max-frames", "10"]) == 0
    return out


def _gltf_mesh(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(V, 3) positions, (F, 3) faces and (V, 4) RGBA colours of the file's one primitive, as pygltflib reads them."""
    import pygltflib

    gltf = pygltflib.GLTF2().load(str(path))
    blob = gltf.binary_blob() if path.suffix == ".glb" else gltf.get_data_from_buffer_uri(gltf.buffers[0].uri)
    (primitive,) = gltf.meshes[0].primitives

    def read(index: int) -> np.ndarray:
        accessor = gltf.accessors[index]
        view = gltf.bufferViews[accessor.bufferView]
        dtype = {5126: np.float32, 5125: np.uint32, 5123: np.uint16}[accessor.componentType]
        width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}[accessor.type]
        start = (view.byteOffset or 0) + (accessor.byteOffset or 0)
        return np.frombuffer(blob, dtype, accessor.count * width, start).reshape(accessor.count, width)

    return read(primitive.attributes.POSITION), read(primitive.indices).reshape(-1, 3), read(primitive.attributes.COLOR_0)


@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
def test_a_gltf_mesh_is_the_runs_mesh(run_dir, tmp_path, suffix):
    from plyfile import PlyData

    target = tmp_path / f"mesh{suffix}"
    assert main(["-q", "export", str(run_dir), "--mesh", str(target)]) == 0
    if suffix == ".gltf":
        assert (tmp_path / "mesh.bin").is_file()  # the text glTF's buffer, beside it
    V, F, rgba = _gltf_mesh(target)
    ply = PlyData.read(str(run_dir / "mesh.ply"))
    vertex = ply["vertex"]
    V_ply = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1)
    F_ply = np.stack(ply["face"]["vertex_indices"])
    rgb_ply = np.stack([vertex["red"], vertex["green"], vertex["blue"]], axis=1)
    # The same mesh, vertex for vertex (the same map and settings, a canonical order): positions exactly (float32
    # both), colours to the PLY's 8 bits, opaque.
    assert len(F) > 1000 and np.array_equal(F, F_ply) and np.array_equal(V, V_ply)
    assert np.abs(rgba[:, :3] * 255.0 - rgb_ply).max() <= 0.5 + 1e-3 and np.all(rgba[:, 3] == 1.0)
    assert rgba.min() >= 0.0 and rgba.max() <= 1.0


def test_a_pcd_cloud_is_the_runs_cloud(run_dir, tmp_path):
    from plyfile import PlyData
    from pypcd4 import PointCloud

    target = tmp_path / "cloud.pcd"
    assert main(["-q", "export", str(run_dir), "--pcd", str(target)]) == 0
    pcd = PointCloud.from_path(target)
    assert pcd.fields == ("x", "y", "z", "rgb")
    xyz, packed = pcd.numpy(("x", "y", "z")), pcd.numpy(("rgb",)).astype(np.uint32).ravel()
    rgb = np.stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255], axis=1)  # PCL's 0x00RRGGBB
    vertex = PlyData.read(str(run_dir / "pointcloud.ply"))["vertex"]
    # The same map and settings give the same points in the same order: positions exactly (float32 both),
    # colours exactly (8 bits both).
    assert len(xyz) > 1000
    assert np.array_equal(xyz, np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1))
    assert np.array_equal(rgb, np.stack([vertex["red"], vertex["green"], vertex["blue"]], axis=1))


def test_an_unknown_cloud_format_is_refused_before_anything_is_written(run_dir, tmp_path, capsys):
    mesh, cloud = tmp_path / "mesh.ply", tmp_path / "cloud.xyz"
    assert main(["-q", "export", str(run_dir), "--mesh", str(mesh), "--pcd", str(cloud)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cloud.xyz" in err and "point cloud is written as .ply or .pcd" in err
    assert not mesh.exists() and not cloud.exists()  # the valid mesh name is not written either
