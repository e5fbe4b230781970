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
    poses = [p for p in poses if not p.mark]  # the posed rows; marked ones are comments
    assert len(poses) == len(rows) and all(abs(p.timestamp - float(row[0])) < 1e-6 for p, row in zip(poses, rows))
    assert all(np.allclose(p.T_WC[:3, 3], [float(x) for x in row[1:4]], atol=1e-6) for p, row in zip(poses, rows))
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
    ("depth_uint16", "uint16 depth needs depth_scale="),
    ("depth_int_3d", "depth must be an (H, W) float32 map in metres"),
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
    elif case == "depth_int_3d":
        depth = np.stack([depth] * 3, axis=-1)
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


# -- issue 39: the API means what it says ----------------------------------------------------------


@pytest.mark.parametrize("kind", ["dict", "yaml", "Config"])
def test_arguments_not_given_keep_the_configuration(kind, tmp_path):
    from pow3rmap.config import load_config

    settings = {"model": {"name": "oracle"}, "runtime": {"device": "cpu"}}
    config = settings
    if kind == "yaml":
        config = tmp_path / "oracle.yaml"
        config.write_text("model: {name: oracle}\nruntime: {device: cpu}\n")
    elif kind == "Config":
        config = load_config(None, ["model.name=oracle", "runtime.device=cpu"])
    with pow3rmap.Mapper(config=config) as m:
        assert (m.cfg.model.name, m.cfg.runtime.device) == ("oracle", "cpu")
    with pow3rmap.Mapper(config=config, model="sensor") as m:  # an argument given still wins
        assert m.cfg.model.name == "sensor"


def test_a_preset_is_run_as_it_says():
    from pow3rmap.errors import Pow3rmapError

    # datasets/tum says model: {name: pow3r}: the mapper asks for its checkpoint instead of running the sensor model.
    with pytest.raises(Pow3rmapError, match="checkpoint"):
        pow3rmap.Mapper(config="datasets/tum", model__checkpoint=None)


def _sample_frames(n):
    seq = open_sequence(BUNDLED_SAMPLE, max_frames=n)
    cal = seq.calibration
    return seq, [(*seq.raw_images(i), cal.K(), float(seq.stamps[i])) for i in range(n)]


def test_the_oracle_takes_ground_truth_poses_and_refuses_frames_without(frame):
    seq, frames = _sample_frames(4)
    with pow3rmap.Mapper(model="oracle") as m:
        rgb, depth, K, _ = frames[0]
        with pytest.raises(ValueError, match="pose_gt="):
            m.track(rgb, depth, K)
        results = [m.track(rgb, depth, K, timestamp=t, pose_gt=seq.gt_poses[i])
                   for i, (rgb, depth, K, t) in enumerate(frames)]
        poses = m.poses()
    assert [r.status for r in results] == ["init"] + ["tracked"] * 3
    gt = seq.gt_poses
    for p in poses:  # the oracle's poses are the ground truth's, relative to the first frame
        expected = np.linalg.inv(gt[0]) @ gt[p.index]
        assert np.allclose(p.T_WC[:3, 3], expected[:3, 3], atol=2e-3)


def test_status_is_the_frame_status_enum_and_poses_carry_index_and_mark(frame):
    from pow3rmap.pipeline import FrameMark, FrameStatus

    rgb, depth, K = frame
    rng = np.random.default_rng(0)
    with pow3rmap.Mapper(keyframes__reinit_after_lost=100) as m:
        first = m.track(rgb, depth, K, timestamp=0.0)
        skipped = m.track(rgb, np.zeros_like(depth), K, timestamp=1 / 30)
        lost = m.track(rng.integers(0, 256, rgb.shape, dtype=np.uint8),
                       rng.uniform(0.5, 4.0, depth.shape).astype(np.float32), K, timestamp=2 / 30)
        again = m.track(rgb, depth, K, timestamp=3 / 30)
        poses = m.poses()
    for r, status in ((first, FrameStatus.INIT), (skipped, FrameStatus.SKIPPED), (lost, FrameStatus.LOST)):
        assert type(r.status) is FrameStatus and r.status is status and isinstance(r.status, str)
    assert first.status == "init" and f"{lost.status}" == "lost"
    # Every processed frame, by the index TrackResult gave it, with trajectory.txt's mark (the skipped one is absent).
    assert [p.index for p in poses] == [first.index, lost.index, again.index] == [0, 2, 3]
    assert [p.timestamp for p in poses] == [0.0, 2 / 30, 3 / 30]
    assert poses[1].mark == FrameMark.LOST and poses[0].mark == "" and all(p.T_WC.shape == (4, 4) for p in poses)


def test_uint16_depth_with_its_scale_is_the_same_frame_as_metres(frame):
    rgb, depth, K = frame
    millimetres = np.rint(depth * 1000).astype(np.uint16)
    with pow3rmap.Mapper() as a, pow3rmap.Mapper() as b:
        for i in range(2):
            ra = a.track(rgb, millimetres.astype(np.float32) / 1000.0, K, timestamp=i / 30)
            rb = b.track(rgb, millimetres, K, timestamp=i / 30, depth_scale=1000.0)
            assert np.array_equal(ra.pose, rb.pose) and ra.status == rb.status
        with pytest.raises(ValueError, match="needs depth_scale="):
            b.track(rgb, millimetres, K)
        with pytest.raises(ValueError, match="depth_scale is for integer sensor depth"):
            b.track(rgb, depth, K, depth_scale=1000.0)
        with pytest.raises(ValueError, match="depth must be in metres: its median is"):  # the float check stays
            b.track(rgb, depth * 1000.0, K)


def test_tensor_geometry_beside_the_legacy_one(frame):
    import open3d as o3d

    rgb, depth, K = frame
    with pow3rmap.Mapper() as m:
        m.track(rgb, depth, K)
        legacy, tensor = m.point_cloud(), m.point_cloud(tensor=True)
        mesh_legacy, mesh_tensor = m.mesh(), m.mesh(tensor=True)
    assert isinstance(legacy, o3d.geometry.PointCloud) and isinstance(tensor, o3d.t.geometry.PointCloud)
    assert np.array_equal(tensor.point.positions.numpy(), np.asarray(legacy.points, dtype=np.float32))
    assert np.allclose(tensor.point.colors.numpy(), np.asarray(legacy.colors), atol=1e-6)
    assert isinstance(mesh_tensor, o3d.t.geometry.TriangleMesh) and isinstance(mesh_legacy, o3d.geometry.TriangleMesh)
    assert np.array_equal(mesh_tensor.vertex.positions.numpy().astype(np.float64), np.asarray(mesh_legacy.vertices))


def test_closing_gives_torch_its_thread_count_back(frame):
    import torch

    before = torch.get_num_threads()
    want = 1 if before != 1 else 2
    with pow3rmap.Mapper(runtime__threads=want):
        assert torch.get_num_threads() == want
    assert torch.get_num_threads() == before
