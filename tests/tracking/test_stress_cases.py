"""The sensor front end on stress cases rebuilt from the shared data (`pow3rmap.eval.stress`): no texture at all,
the fastest rotation at lower frame rates, a gap inside it, and ICL-NUIM's noise-free frames.

Bounds are physical, from measurements on a 2-core Xeon (docs/sensor_tracking.md). The kitchen's ground truth
is KinectFusion's own estimate: depth-only tracking and it disagree by ~3 cm on any part of the clip (2.9-3.2 cm
for the textured kitchen at every stride), and by up to 10 cm per frame during its fastest rotation, where
Open3D's dense SLAM is 3-17 cm off as well. Skipped with a reason when the shared data is absent.
"""

import dataclasses

import numpy as np
import pytest
import torch

from pow3rmap.config import load_config
from pow3rmap.config.presets import PRESET_DIR
from pow3rmap.device import deterministic_open3d
from pow3rmap.eval import stress
from pow3rmap.io.datasets import open_sequence
from pow3rmap.pipeline import Pipeline
from pow3rmap.geometry.lie import rigid_matrices
from pow3rmap.testing import SHARED_DATA

KITCHEN = SHARED_DATA / "7scenes_redkitchen_first500"
ICL = SHARED_DATA / "icl_nuim_livingroom1_clean_first100"
needs_kitchen = pytest.mark.skipif(not KITCHEN.is_dir(), reason="../shared/data/7scenes_redkitchen_first500 is not present")
needs_icl = pytest.mark.skipif(not ICL.is_dir(), reason="../shared/data/icl_nuim_livingroom1_clean_first100 is not present")
CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def kitchen():
    return open_sequence(KITCHEN)


def _run(case: stress.StressCase, *sets):
    with deterministic_open3d(True):
        pipeline = Pipeline(load_config(None, list(sets)), CPU)
        for frame in case.frames:
            pipeline.step(frame)
        pipeline.finish()
    poses = rigid_matrices(pipeline.poses())
    posed = [i for i, mark in enumerate(pipeline.frame_marks()) if not mark]  # trajectory.txt's posed rows
    score = stress.score(case, case.stamps[posed], [poses[i] for i in posed])
    return pipeline, score


@needs_kitchen
def test_the_stress_cases_are_what_they_say(kitchen):
    grey = stress.grey_case(kitchen, 16)
    assert len(grey.frames) == 32 and all((f.rgb == stress.GREY).all() for f in grey.frames[:3])
    start = stress.fastest_window(kitchen.gt_poses, 40)
    speed = stress.rotation_speed_deg(kitchen.gt_poses)
    # The chosen window rotates more than any other 40 frames, and faster than the clip's mean (0.42°/frame).
    assert speed[start:start + 39].sum() >= max(speed[i:i + 39].sum() for i in range(len(speed) - 38)) - 1e-9
    assert speed[start:start + 39].mean() > 1.5 * speed.mean()
    gap = stress.gap_case(kitchen, gap=8)
    indices = [f.index for f in gap.frames]
    assert len(indices) == 32 and max(np.diff(indices)) == 9  # 8 frames missing at one place


@needs_kitchen
@pytest.mark.slow
@pytest.mark.parametrize("stride, ate_cm", [(1, 4.0), (8, 4.5), (16, 4.5)])
def test_the_kitchen_without_texture_is_tracked_and_closes_loops_from_geometry(kitchen, stride, ate_cm):
    # Flat grey colour: SIFT finds nothing, so the feature check, loop verification and relocalisation must
    # use the geometry. Before geometric registration: 6.7 / 25.9 / 25.3 cm, no loop edge, 12 frames lost at
    # stride 16. Measured now: 3.21 / 3.05 / 3.26 cm with 47 / 36 / 27 loop edges and no lost frame. The bounds
    # are the textured kitchen's ~3 cm floor plus 1-1.5 cm.
    pipeline, score = _run(stress.grey_case(kitchen, stride))
    summary = pipeline.summary()
    assert pipeline.lost_frames == 0
    assert summary["backend"]["loop_edges"] >= 5  # loops come from the poses and are verified by geometry
    assert summary["tracking"]["geometric_poses"] >= 1
    assert score.ate_se3 < ate_cm / 100


@needs_kitchen
@pytest.mark.parametrize("stride", [2, 4])
def test_the_fastest_rotation_at_a_lower_frame_rate_is_tracked(kitchen, stride):
    # 27° in 40 frames (0.7°/frame at 30 Hz; 1.4° and 2.8° per frame at strides 2 and 4). Measured: 4.1 / 3.9 cm
    # SE3 ATE, worst frame 6.7 / 5.9 cm, nothing lost (Open3D's dense SLAM: 3.3 / 16.6 cm). At stride 4 the
    # track's first frame has no velocity: with the coarsest level's usual 10 iterations ICP stopped 2.9 cm short
    # and the motion model doubled it (5.3 cm, worst 10.9 cm). The bounds: the kitchen's ~3 cm floor and the
    # ground truth's own swing in this window (Open3D's frames are up to 6 cm off at stride 2), plus 2-3 cm.
    pipeline, score = _run(stress.fastest_case(kitchen, stride))
    assert pipeline.lost_frames == 0
    assert score.ate_se3 < 0.055 and score.worst < 0.09


@needs_kitchen
def test_an_eight_frame_gap_inside_the_rotation_is_bridged_by_the_feature_pose(kitchen):
    # Frames 459-466 dropped in the middle of the fastest rotation: the frame after the gap is ~9 frames (~6°)
    # from its keyframe. The feature check restarts ICP from the feature pose (measured), no frame is lost, and
    # the SE3 ATE is 6.9 cm with the worst frame 10.1 cm (the ground truth's own swing there; Open3D: 17 cm).
    pipeline, score = _run(stress.gap_case(kitchen, gap=8))
    assert pipeline.lost_frames == 0
    assert pipeline.summary()["tracking"]["restarted"] >= 1
    assert score.worst < 0.13


@needs_icl
def test_clean_icl_frames_track_to_a_few_millimetres():
    # Noise-free depth, 2.4 cm per frame. Scored against Open3D's reconstruction of the same frames (within
    # 1-2 mm of the ground truth where it exists): measured 4.0 mm ATE, worst 8 mm. 6 mm / 12 mm leave room for
    # the reference's own error.
    pipeline, score = _run(stress.icl_case(ICL, PRESET_DIR / "calib" / "augmented_icl_nuim.yaml"))
    assert pipeline.lost_frames == 0
    assert score.ate_se3 < 0.006 and score.worst < 0.012


def test_bench_tracking_prints_a_stress_case_beside_open3d(capsys):
    # The benchmark's stress path on the bundled sample's first 6 frames in grey (the shared cases take minutes):
    # one row per system, with the counts the issue asks for.
    from pow3rmap.testing import BUNDLED_SAMPLE
    from pow3rmap.io.trajectory import read_open3d_log_matrices
    from pow3rmap.tools.bench_tracking import print_stress, run_stress

    seq = open_sequence(BUNDLED_SAMPLE)
    _, poses = read_open3d_log_matrices(BUNDLED_SAMPLE / "reference_open3d_estimate.log")
    frames = [stress.flat_grey(dataclasses.replace(seq[i], pose_gt=poses[i])) for i in range(6)]
    rows = run_stress([stress.StressCase("sample grey", frames, "")], [], CPU, True)
    assert [r["run"] for r in rows] == ["pow3rmap", "Open3D dense SLAM"]
    assert rows[0]["lost"] == 0 and rows[0]["frames"] == 6
    assert rows[0]["ate_se3"] < 0.01  # 6 clean frames ~2.4 cm apart: millimetres from the reference
    print_stress(rows)
    table = capsys.readouterr().out
    assert "| sample grey | pow3rmap | 6 | 0 |" in table and "Open3D dense SLAM" in table
