"""Registration from geometry alone (FPFH + RANSAC) and the conditioning test of point-to-plane ICP.

The bundled sample (40 frames of clean ICL-NUIM depth, shipped with pow3rmap) is the real data here: its
reference trajectory (Open3D's reconstruction of the same frames) agrees with the clean depth to ~1-2 mm.
"""

import dataclasses

import numpy as np
import pytest

from pow3rmap.config import GeometryPoseConfig
from pow3rmap.eval.stress import flat_grey
from pow3rmap.geometry.pose_agreement import view_overlap
from pow3rmap.io.datasets import open_sequence
from pow3rmap.io.trajectory import read_open3d_log_matrices
from pow3rmap.testing import REPO
from pow3rmap.tracking.geometry_pose import conditioning, describe_geometry, geometric_pose

SAMPLE = REPO / "pow3rmap" / "data" / "sample_icl_livingroom1"
CFG = GeometryPoseConfig()


def _sample():
    seq = open_sequence(SAMPLE)
    _, poses = read_open3d_log_matrices(SAMPLE / "reference_open3d_estimate.log")
    return seq, poses


def _plane_points(normal, offset, n, rng, noise=0.0):
    """n points on the plane normal·x = offset (within 1 m of its foot), with their normals."""
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.cross(normal, [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    uv = rng.uniform(-1, 1, (n, 2))
    p = offset * normal + uv[:, :1] * a + uv[:, 1:] * b + rng.normal(0, noise, (n, 1)) * normal
    return p, np.repeat(normal[None], n, 0)


def test_conditioning_counts_the_directions_a_plane_leaves_free():
    rng = np.random.default_rng(0)
    wall = _plane_points([0, 0, 1], 2.0, 2000, rng, noise=0.005)
    floor = _plane_points([0, 1, 0], 0.5, 2000, rng, noise=0.005)
    side = _plane_points([1, 0, 0], 0.8, 2000, rng, noise=0.005)
    # One plane: two in-plane translations and the rotation about its normal are free (3 weak directions);
    # two planes: the translation along their intersection (1); a corner of three planes: none. 5 mm of
    # noise leaves the free directions at ~1e-4 of the largest eigenvalue (measured), far below weak_ratio.
    one = conditioning(*wall, CFG.weak_ratio)
    two = conditioning(np.vstack([wall[0], floor[0]]), np.vstack([wall[1], floor[1]]), CFG.weak_ratio)
    three = conditioning(np.vstack([wall[0], floor[0], side[0]]), np.vstack([wall[1], floor[1], side[1]]),
                         CFG.weak_ratio)
    assert (one.weak, two.weak, three.weak) == (3, 1, 0)
    assert one.describe().startswith("one plane") and two.describe().startswith("two planes")
    assert not three.degenerate and three.eigenvalues[0] > 10 * CFG.weak_ratio


def test_conditioning_does_not_depend_on_units_or_where_the_points_are():
    rng = np.random.default_rng(1)
    p, n = (np.vstack(a) for a in zip(*(_plane_points(v, 1.0, 500, rng) for v in np.eye(3))))
    base = conditioning(p, n, CFG.weak_ratio).eigenvalues
    moved = conditioning(10.0 * p + [5.0, -3.0, 7.0], n, CFG.weak_ratio).eigenvalues
    np.testing.assert_allclose(moved, base, atol=1e-9)  # centred and scaled: the same numbers


def test_real_depth_of_a_room_is_well_conditioned():
    seq, _ = _sample()
    cond = describe_geometry(seq[0], CFG).conditioning
    # A living room (walls, sofa, table): measured smallest eigenvalue ratio 0.15-0.17 on ICL frames, an order
    # of magnitude above the 0.01 that flags a plane or two.
    assert not cond.degenerate and cond.eigenvalues[0] > 0.05


def test_geometric_pose_registers_two_views_without_any_colour():
    seq, poses = _sample()
    grey = [flat_grey(seq[i]) for i in (0, 20)]
    a, b = (describe_geometry(f, CFG) for f in grey)
    first = geometric_pose(a, b, CFG)
    assert first is not None and first.inliers >= CFG.min_inliers
    T_gt = np.linalg.inv(poses[0]) @ poses[20]  # camera 20 → camera 0, ~0.5 m and ~20° apart
    E = np.linalg.inv(T_gt) @ first.T_ab
    angle = np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)))
    # RANSAC on 5 cm voxels: a few cm and degrees, well inside ICP's basin (which refines it); 8 cm and 4°
    # is about twice the error measured on kitchen pairs 16-32 frames apart (median 3.9 cm).
    assert np.linalg.norm(E[:3, 3]) < 0.08 and angle < 4.0
    again = geometric_pose(a, b, CFG)  # RANSAC is seeded before every call: the same pose again
    np.testing.assert_allclose(again.T_ab, first.T_ab, atol=1e-9)


def test_geometric_pose_refuses_a_plane():
    seq, _ = _sample()
    flat = np.full_like(seq[0].depth, 2.0)
    a = describe_geometry(dataclasses.replace(seq[0], depth=flat), CFG)
    assert a.conditioning.weak == 3
    assert geometric_pose(a, describe_geometry(seq[0], CFG), CFG) is None  # nothing a plane can pin down


def test_view_overlap_is_the_fraction_of_points_inside_the_other_view():
    K = np.array([[100.0, 0, 49.5], [0, 100.0, 39.5], [0, 0, 1]])
    x, y = np.meshgrid(np.linspace(-0.45, 0.45, 10), np.linspace(-0.35, 0.35, 8))
    points = np.stack([x.ravel(), y.ravel(), np.ones(80)], 1)  # fill a 100×80 view at 1 m
    same, turned, behind = np.eye(4), np.eye(4), np.eye(4)
    turned[0, 3] = -0.5  # moved 0.5 m sideways: the half of the points with x > 0 leave the view
    behind[:3, :3] = np.diag([-1.0, 1.0, -1.0])  # looking the other way
    overlap = view_overlap(points, np.stack([same, turned, behind]), K, (80, 100))
    assert overlap == pytest.approx([1.0, 0.5, 0.0])


def test_a_textureless_wall_is_tracked_but_marked_unverified():
    # Grey colour on a plane: SIFT finds nothing, the geometry refuses (3 unconstrained directions), so ICP's
    # pose (which slides freely along the wall) is kept but counted and marked, never written as tracked.
    import torch

    from pow3rmap.config import load_config
    from pow3rmap.pipeline import TRACKED, Pipeline

    seq, _ = _sample()
    rng = np.random.default_rng(0)
    # A wall 2 m away with 3 mm of sensor noise (an exact plane makes Open3D's normal equations singular: lost).
    wall = [dataclasses.replace(seq[i], rgb=np.full_like(seq[i].rgb, 128),
                                depth=(2.0 + rng.normal(0, 0.003, seq[i].depth.shape)).astype(np.float32))
            for i in range(3)]
    pipeline = Pipeline(load_config(None, []), torch.device("cpu"))
    results = [pipeline.step(f) for f in wall]
    pipeline.finish()
    tracking = pipeline.frontend.summary()["tracking"]
    assert [r.status for r in results[1:]] == [TRACKED, TRACKED] and not any(r.verified for r in results[1:])
    assert tracking["degenerate"] == 2 and tracking["degenerate_unverified"] == 2
    assert pipeline.frame_marks()[1:] == ["unverified", "unverified"]
