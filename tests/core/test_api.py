"""pow3rmap.Mapper (pow3rmap/api.py): frames fed one at a time give what `pow3rmap run` gives for them."""

from __future__ import annotations

import numpy as np
import pytest

import pow3rmap
from pow3rmap.cli import main
from pow3rmap.io.datasets import open_sequence
from pow3rmap.testing import BUNDLED_SAMPLE, SHARED_DATA

TUM = SHARED_DATA / "tum_fr1_rpy_first30"


def _feed(seq, mapper) -> list:
    """Every frame of ``seq`` at its raw resolution, with its raw calibration, through ``mapper``."""
    cal = seq.calibration
    results = []
    for i in range(len(seq)):
        rgb, depth = seq.raw_images(i)
        results.append(mapper.track(rgb, depth, cal.K(), timestamp=float(seq.stamps[i]), dist=cal.distortion))
    return results


def _ply(path):
    from plyfile import PlyData

    v = PlyData.read(str(path))["vertex"]
    return np.stack([v["x"], v["y"], v["z"]], axis=1), np.stack([v["red"], v["green"], v["blue"]], axis=1)


@pytest.mark.parametrize("path", [pytest.param(BUNDLED_SAMPLE, id="bundled"), pytest.param(
    TUM, id="tum", marks=pytest.mark.skipif(not TUM.is_dir(), reason="../shared/data/tum_fr1_rpy_first30 is not present"))])
def test_the_mapper_gives_the_runs_trajectory_cloud_and_mesh(path, tmp_path):
    assert main(["-q", "run", str(path), "--out", str(tmp_path / "cli")]) == 0
    seq = open_sequence(path)
    # The run takes the sensor's noise model from the sequence's calibration file (the bundled sample's depth is
    # noise-free: uniform); a mapper fed frames is told it, as its caller knows the camera.
    with pow3rmap.Mapper(model="sensor", depth_noise__model=seq.calibration.depth_noise or "auto") as m:
        results = _feed(seq, m)
        poses = m.poses()
        cloud, mesh = m.point_cloud(), m.mesh()
        m.save(tmp_path / "api")
    assert results[0].status == "init" and results[0].keyframe and all(r.pose.shape == (4, 4) for r in results)
    for name in ("trajectory.txt", "keyframes.txt", "pointcloud.ply", "mesh.ply", "surface.ply"):
        assert (tmp_path / "api" / name).read_bytes() == (tmp_path / "cli" / name).read_bytes(), name
    rows = [line.split() for line in (tmp_path / "cli" / "trajectory.txt").read_text().splitlines()
            if line and not line.startswith("#")]
    assert len(poses) == len(rows) and all(abs(t - float(row[0])) < 1e-6 for (t, _), row in zip(poses, rows))
    assert all(np.allclose(T[:3, 3], [float(x) for x in row[1:4]], atol=1e-6) for (_, T), row in zip(poses, rows))
    # The geometry handed back is the files' (float32 positions exactly; colours as the PLYs' 8 bits).
    points, colours = _ply(tmp_path / "cli" / "pointcloud.ply")
    assert np.array_equal(np.asarray(cloud.points, dtype=np.float32), points)
    assert np.array_equal(np.rint(np.asarray(cloud.colors) * 255).astype(np.uint8), colours)
    vertices, vertex_colours = _ply(tmp_path / "cli" / "mesh.ply")
    assert np.array_equal(np.asarray(mesh.vertices, dtype=np.float32), vertices) and len(mesh.triangles) > 1000
    assert np.abs(np.asarray(mesh.vertex_colors) * 255 - vertex_colours).max() <= 0.5 + 1e-3


@pytest.fixture(scope="module")
def frame():
    seq = open_sequence(BUNDLED_SAMPLE, max_frames=1)
    rgb, depth = seq.raw_images(0)
    return rgb, depth, seq.calibration.K()


@pytest.mark.parametrize("case, rule", [
    ("rgb_float", "rgb must be an (H, W, 3) uint8 image"),
    ("rgb_grey", "rgb must be an (H, W, 3) uint8 image"),
    ("depth_uint16", "depth must be an (H, W) float32 map in metres"),
    ("depth_size", "must have the same size"),
    ("millimetres", "depth must be in metres: its median is"),
    ("singular_K", "it is singular"),
    ("K_shape", "K must be a finite 3x3 intrinsic matrix"),
])
def test_bad_frames_are_a_value_error_naming_the_rule(frame, case, rule):
    rgb, depth, K = frame
    if case == "rgb_float":
        rgb = rgb.astype(np.float32)
    elif case == "rgb_grey":
        rgb = rgb[..., 0]
    elif case == "depth_uint16":
        depth = (depth * 1000).astype(np.uint16)
    elif case == "depth_size":
        depth = depth[:-1]
    elif case == "millimetres":
        depth = depth * 1000.0
    elif case == "singular_K":
        K = np.zeros((3, 3))
        K[2, 2] = 1.0
    elif case == "K_shape":
        K = K[:2]
    with pow3rmap.Mapper() as m:
        with pytest.raises(ValueError, match=rule.replace("(", r"\(").replace(")", r"\)")):
            m.track(rgb, depth, K)


def test_a_frame_that_cannot_be_tracked_is_a_status(frame):
    rgb, depth, K = frame
    rng = np.random.default_rng(0)
    with pow3rmap.Mapper(keyframes__reinit_after_lost=100) as m:
        assert m.track(rgb, depth, K, timestamp=0.0).status == "init"
        noise = rng.uniform(0.5, 4.0, depth.shape).astype(np.float32)  # no surface ICP could align
        r = m.track(rng.integers(0, 256, rgb.shape, dtype=np.uint8), noise, K, timestamp=1 / 30)
        assert r.status == "lost" and not r.keyframe
        assert m.track(rgb, np.zeros_like(depth), K, timestamp=2 / 30).status == "skipped"  # no valid depth
