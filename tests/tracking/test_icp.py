"""Point-to-plane ICP on projective association: known motions on real frames, failures as statuses."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from pow3rmap.config import Config, IcpConfig, load_config
from pow3rmap.device import open3d_device
from pow3rmap.frames import Frame
from pow3rmap.io.datasets import open_sequence
from pow3rmap.pipeline import LOST, Pipeline
from pow3rmap.tracking.icp import ProjectiveIcp

SAMPLE = Path(__file__).resolve().parents[2] / "pow3rmap" / "data" / "sample_icl_livingroom1"


@pytest.fixture(scope="module")
def frames():
    seq = open_sequence(SAMPLE, max_frames=5)
    return [seq[i] for i in range(5)]


def _icp(cfg=IcpConfig()):
    return ProjectiveIcp(cfg, open3d_device(torch.device("cpu")))


def _rotation_deg(R):
    return np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


def test_recovers_the_ground_truth_motion(frames):
    # Frames 0 and 4 of clean synthetic depth are 9 cm apart; their GT agrees with the depth to < 1 mm
    # (dataset README), so ICP must land within 1 mm and 0.05 deg of it from an identity start.
    icp = _icp()
    a, b = frames[0], frames[4]
    res = icp.align(icp.pyramid(b.depth, b.K), icp.pyramid(a.depth, a.K), np.eye(4))
    T_gt = np.linalg.inv(a.pose_gt) @ b.pose_gt
    err = np.linalg.inv(T_gt) @ res.T_target_source
    assert res.ok and res.inlier_fraction > 0.9
    assert np.linalg.norm(T_gt[:3, 3]) > 0.05  # the test is not trivial
    assert np.linalg.norm(err[:3, 3]) < 1e-3
    assert _rotation_deg(err[:3, :3]) < 0.05


def test_every_pixel_and_every_iteration_land_where_the_defaults_do(frames):
    # icp.source_stride 2 (every 2nd source pixel on the finer levels) and icp.converged (a level ends once a step
    # moves the pose by < 0.3 mm) trade no accuracy on this 9 cm motion: both stay within the 1 mm / 0.05 deg of
    # the GT that the full alignment reaches, and within 0.5 mm of it.
    a, b = frames[0], frames[4]
    T_gt = np.linalg.inv(a.pose_gt) @ b.pose_gt
    poses = {}
    for name, cfg in {"defaults": IcpConfig(), "every pixel": IcpConfig(source_stride=1),
                      "every iteration": IcpConfig(converged=0.0),
                      "full": IcpConfig(source_stride=1, converged=0.0)}.items():
        icp = _icp(cfg)
        res = icp.align(icp.pyramid(b.depth, b.K), icp.pyramid(a.depth, a.K), np.eye(4))
        err = np.linalg.inv(T_gt) @ res.T_target_source
        assert res.ok and res.inlier_fraction > 0.9, name
        assert np.linalg.norm(err[:3, 3]) < 1e-3 and _rotation_deg(err[:3, :3]) < 0.05, name
        poses[name] = res.T_target_source
    for name, T in poses.items():
        assert np.linalg.norm(T[:3, 3] - poses["full"][:3, 3]) < 5e-4, name


def test_a_tracked_frame_builds_neither_its_normals_nor_its_finest_vertices(frames):
    # Point-to-plane ICP reads the target's normals; with source_stride 2 the source's finest level is never read.
    icp = _icp()
    a, b = frames[0], frames[4]
    source, target = icp.pyramid(b.depth, b.K), icp.pyramid(a.depth, a.K)
    icp.align(source, target, np.eye(4))
    assert source._normals == [None] * source.levels and source._vertices[0] is None
    assert all(n is not None for n in target._normals)


def test_inlier_fraction_is_relative_to_valid_pixels(frames):
    icp = _icp()
    a = frames[0]
    res = icp.align(icp.pyramid(a.depth, a.K), icp.pyramid(a.depth, a.K), np.eye(4))
    # A frame against itself: every valid pixel with a valid normal is an inlier (normals are missing
    # only on a one-pixel border and next to holes, well under 5 % of this frame).
    assert res.ok and 0.95 < res.inlier_fraction <= 1.0
    assert res.rmse < 1e-4


def test_unrelated_geometry_is_reported_lost_not_raised(frames):
    icp = _icp()
    a = frames[0]
    wall = np.full_like(a.depth, 0.5)  # a flat wall 0.5 m away shares no surface with the living room
    res = icp.align(icp.pyramid(wall, a.K), icp.pyramid(a.depth, a.K), np.eye(4))
    assert not res.ok and res.reason


def test_pipeline_counts_lost_frames_and_keeps_going(frames):
    cfg = load_config(overrides=["keyframes.reinit_after_lost=2"])
    pipeline = Pipeline(cfg, torch.device("cpu"))
    pipeline.step(frames[0])
    wall = Frame(index=1, timestamp=1 / 30, rgb=frames[1].rgb, depth=np.full_like(frames[1].depth, 0.5), K=frames[1].K)
    first, second = pipeline.step(wall), pipeline.step(dataclasses.replace(wall, index=2))
    assert first.status == LOST and not first.keyframe
    assert second.status == LOST and second.keyframe  # re-anchored after 2 lost frames in a row
    assert pipeline.stats.lost_frames == 2
    assert np.all(np.isfinite(first.T_WC))
    # Now the keyframe is the wall itself: a single plane against a single plane is degenerate (the
    # normal equations are singular), which must come back as a status, not an exception.
    third = pipeline.step(dataclasses.replace(wall, index=3))
    assert third.status == LOST and "singular" in third.reason
    assert pipeline.stats.lost_frames == 3


def test_default_config_is_the_documented_one():
    assert Config().icp.iterations == (10, 6, 4) and len(Config().icp.iterations) == 3
