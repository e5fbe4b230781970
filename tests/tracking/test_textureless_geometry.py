"""Geometry where colour has no support, weighed by the colour where geometry is ambiguous (docs/sensor_tracking.md
§Where colour has no support): the grey-level agreement of two views at a pose, the facing test of loop candidates,
and TUM fr3/cabinet (a plain box on a plain floor, 15 cm and 7° a step), skipped with a reason when absent.
"""

import dataclasses

import numpy as np
import pytest
import torch

from pow3rmap.config import load_config
from pow3rmap.device import deterministic_open3d
from pow3rmap.eval import stress
from pow3rmap.geometry.lie import rigid_matrices
from pow3rmap.geometry.pose_agreement import (photometric_agreement, sample_intensity, sample_normals,
                                              sample_points, view_overlap)
from pow3rmap.io.datasets import open_sequence
from pow3rmap.pipeline import Pipeline
from pow3rmap.testing import REPO, SHARED_DATA

SAMPLE = REPO / "pow3rmap" / "data" / "sample_icl_livingroom1"
CABINET = SHARED_DATA / "tum_fr3_cabinet_58kf"
needs_cabinet = pytest.mark.skipif(not CABINET.is_dir(), reason="../shared/data/tum_fr3_cabinet_58kf is not present")


def _shifted(dx: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = dx
    return T


def test_colour_agrees_best_at_the_true_pose_and_cannot_tell_on_grey():
    frame = open_sequence(SAMPLE)[0]
    points = sample_points(frame.depth, frame.K, 8)
    grey = sample_intensity(frame.rgb, frame.depth, 8)
    assert len(grey) == len(points)

    def agreement(f, T):
        return photometric_agreement(points, sample_intensity(f.rgb, f.depth, 8), f.depth, f.rgb, f.K, T, gate=0.07)

    at_truth, moved = agreement(frame, np.eye(4)), agreement(frame, _shifted(0.05))
    # A frame against itself correlates perfectly; 5 cm sideways (~20 px at 2 m) moves every point off its
    # texture, and the depth gate still lets the planes of the room match: the correlation falls clearly.
    assert at_truth == pytest.approx(1.0, abs=1e-9) and moved < at_truth - 0.1
    flat = stress.flat_grey(frame)
    assert np.isnan(agreement(flat, np.eye(4)))  # no variation: the colour cannot decide between poses


def test_view_overlap_does_not_count_a_surface_seen_from_behind():
    K = np.array([[100.0, 0, 49.5], [0, 100.0, 39.5], [0, 0, 1]])
    depth = np.full((80, 100), 1.0)  # a wall 1 m in front of the view, facing it
    points, normals = sample_points(depth, K, 10), sample_normals(depth, K, 10)
    assert np.allclose(normals, [0, 0, -1])  # towards the camera
    behind = np.eye(4)  # a camera 2 m further, looking back at the wall: it sees the wall's back
    behind[:3, :3] = np.diag([-1.0, 1.0, -1.0])
    behind[2, 3] = 2.0
    poses = np.stack([np.eye(4), behind])
    assert view_overlap(points, poses, K, depth.shape) == pytest.approx([1.0, 1.0])  # inside both frustums
    assert view_overlap(points, poses, K, depth.shape, normals=normals) == pytest.approx([1.0, 0.0])


@needs_cabinet
def test_the_cabinet_is_tracked_from_its_geometry_weighed_by_its_colour():
    seq = open_sequence(CABINET)
    case = stress.StressCase("cabinet", [seq[i] for i in range(len(seq))], "TUM fr3/cabinet, 58 keyframes")
    with deterministic_open3d(True):
        pipeline = Pipeline(load_config(None, []), torch.device("cpu"))
        for frame in case.frames:
            pipeline.step(frame)
        pipeline.finish()
    tracking, backend = pipeline.frontend.summary()["tracking"], pipeline.backend.summary()
    posed = [i for i, mark in enumerate(pipeline.frame_marks()) if not mark]
    poses = rigid_matrices(pipeline.poses())
    score = stress.score(case, case.stamps[posed], [poses[i] for i in posed])
    # The voxel cloud's conditioning refused 25 of 26 geometric poses (smallest eigenvalue 0.2-0.9 % of the largest);
    # the check now asks the ICP pyramid's (1.2-5 %), so nearly every check has a pose (measured 27 of 29).
    assert tracking["geometric_poses"] >= 0.8 * tracking["feature_checks"]
    # Before: 3 frames lost, 21.7 cm SE3 ATE, 7 loop edges all on the wrong face of the box (0.8-3.1 m off). Measured
    # now: none lost, 21.7 cm (10.9 cm with depth_noise.model=uniform: docs/sensor_tracking.md §Where colour has no
    # support), 5 loop edges within 24 cm and 8° of the truth; the 6 candidates that swapped faces turned 90-180°
    # against the tracked path and were refused. 25 cm leaves room for the run-to-run variation of a concurrent
    # backend.
    assert len(posed) == len(case.frames)
    assert score.ate_se3 < 0.25
    assert backend["loop_edges"] >= 1 and backend["loop_inconsistent"] >= 1
