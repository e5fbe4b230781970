"""The sensor front end on stress cases rebuilt from the shared data (`pow3rmap.eval.stress`): no texture at all,
the fastest rotation at lower frame rates, a gap inside it, ICL-NUIM's noise-free frames, TUM fr1/rpy's look at
far depth, TUM fr3/cabinet's textureless loop at 1.5 Hz, the kitchen with only its depth beyond 2 m, and the drift
per keyframe (stride 1 against stride 4).

Bounds are physical, from measurements on a 2-core Xeon (docs/performance.md §Sensor tracking stress cases). The
kitchen's ground truth is KinectFusion's own estimate: depth-only tracking and it disagree by ~3 cm on any part of
the clip (2.9-3.2 cm for the textured kitchen at every stride), and by up to 10 cm per frame during its fastest
rotation, where Open3D's dense SLAM is 3-17 cm off as well. Skipped with a reason when the shared data is absent.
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
FR1 = SHARED_DATA / "tum_fr1_rpy_first120"
CABINET = SHARED_DATA / "tum_fr3_cabinet_58kf"
needs_fr1 = pytest.mark.skipif(not FR1.is_dir(), reason="../shared/data/tum_fr1_rpy_first120 is not present")
needs_cabinet = pytest.mark.skipif(not CABINET.is_dir(), reason="../shared/data/tum_fr3_cabinet_58kf is not present")
CPU = torch.device("cpu")

# Run bounds of the newer cases, from the measurements of 2026-12-25 with depth weighed by its noise, the geometric
# registration weighed by colour and the loop consistency check (2-core EPYC, bench_tracking --stress,
# docs/performance.md §Sensor tracking stress cases), plus a stated margin; when tracking work moves them,
# re-measure and update them here.
# fr1/rpy 120 at stride 1, measured: 3.58 cm SE3 ATE, worst 9.0 cm, 6.1 cm over its 26 far frames, 1 frame lost
# (relocalised; 6.08 / 14.5 / 10.7 cm before the weighting). Margin ~15 %, 1 more lost frame.
FR1_MAX_LOST, FR1_ATE_M, FR1_WORST_M, FR1_FAR_ATE_M = 2, 0.042, 0.105, 0.072
# fr1/rpy 120 at stride 4 measured 3.29 cm (18 keyframes against stride 1's 21): a ratio of 1.09, inside the
# issue's 1.2. The bound is 1.25, 15 % above the measurement, the margin the ATE bounds have.
FR1_MAX_STRIDE_RATIO = 1.25
# cabinet, measured: 21.7 cm SE3 ATE, worst 81 cm, nothing lost, 5 loop edges (before: 21.65 cm, 3 lost, 7 loop edges
# all on the wrong face of the box; Open3D's dense SLAM 7.2-8.4 cm). Margins: 3.3 cm (15 %) on the ATE, 2 loop
# edges; none on the lost frames (the goal is none).
CABINET_MAX_LOST, CABINET_ATE_M, CABINET_MIN_LOOP_EDGES = 0, 0.25, 3
# Kitchen far depth (frames 166-279, depth beyond 2 m only), measured: 1.36 cm SE3 ATE, worst 3.2 cm, nothing lost
# (1.14 / 2.5 cm before the weighting: where every point is far there is no near one to trust more; Open3D:
# 0.89 / 2.5 cm). A 3.8 s window, so below the whole clip's ~2.5 cm; margin ~0.6 cm / 0.8 cm.
KITCHEN_FAR_ATE_M, KITCHEN_FAR_WORST_M = 0.02, 0.04
# Kitchen at strides 1 and 4, measured: 2.45 and 2.52 cm SE3 ATE (24 and 22 keyframes), a ratio of 0.97. The bound
# is the issue's goal, 1.2 (25 % above); the ATEs' are the measurements plus 1 cm.
KITCHEN_MAX_STRIDE_RATIO, KITCHEN_ATE_M = 1.2, 0.035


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
    assert pipeline.stats.lost_frames == 0
    assert pipeline.backend.summary()["loop_edges"] >= 5  # loops come from the poses and are verified by geometry
    assert pipeline.frontend.summary()["tracking"]["geometric_poses"] >= 1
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
    assert pipeline.stats.lost_frames == 0
    assert score.ate_se3 < 0.055 and score.worst < 0.09


@needs_kitchen
def test_an_eight_frame_gap_inside_the_rotation_is_bridged_by_the_feature_pose(kitchen):
    # Frames 459-466 dropped in the middle of the fastest rotation: the frame after the gap is ~9 frames (~6°)
    # from its keyframe. The feature check restarts ICP from the feature pose (measured), no frame is lost, and
    # the SE3 ATE is 6.9 cm with the worst frame 10.1 cm (the ground truth's own swing there; Open3D: 17 cm).
    pipeline, score = _run(stress.gap_case(kitchen, gap=8))
    assert pipeline.stats.lost_frames == 0
    assert pipeline.frontend.summary()["tracking"]["restarted"] >= 1
    assert score.worst < 0.13


@needs_icl
def test_clean_icl_frames_track_to_a_few_millimetres():
    # Noise-free depth, 2.4 cm per frame. Scored against Open3D's reconstruction of the same frames (within
    # 1-2 mm of the ground truth where it exists): measured 4.0 mm ATE, worst 8 mm. 6 mm / 12 mm leave room for
    # the reference's own error.
    pipeline, score = _run(stress.icl_case(ICL, PRESET_DIR / "calib" / "augmented_icl_nuim.yaml"))
    assert pipeline.stats.lost_frames == 0
    assert score.ate_se3 < 0.006 and score.worst < 0.012


def test_the_focus_frames_error_is_their_share_of_the_clip_alignment():
    # 8 poses on a parabola (collinear ones leave the alignment's rotation undetermined); the estimate is off by 1-8 mm (frame k: k mm along z) and frame 5 is not
    # posed. The focus ATE is the RMSE of the posed focus frames' errors under the clip's one SE3 alignment.
    from pow3rmap.frames import Frame
    from pow3rmap.eval.trajectory import ape
    from pow3rmap.io.trajectory import Trajectory

    gt = np.repeat(np.eye(4)[None], 8, axis=0)
    gt[:, 0, 3], gt[:, 1, 3] = 0.1 * np.arange(8), 0.02 * np.arange(8) ** 2
    frames = [Frame(k, float(k), np.zeros((2, 2, 3), np.uint8), np.ones((2, 2), np.float32), np.eye(3), gt[k])
              for k in range(8)]
    case = stress.StressCase("parabola", frames, "", focus=(1, 5, 6))
    est = gt.copy()
    est[:, 2, 3] = 0.001 * np.arange(1, 9) * (-1) ** np.arange(8)
    posed = [0, 1, 2, 3, 4, 6, 7]
    score = stress.score(case, case.stamps[posed], [est[i] for i in posed])
    errors = ape(Trajectory.from_matrices(case.stamps, gt), Trajectory.from_matrices(case.stamps[posed], est[posed]),
                 align="se3", max_diff=1e-6).errors  # in the order of the posed frames
    assert score.focus_posed == 2  # frame 5 is in focus but not posed
    assert score.focus_ate == pytest.approx(np.sqrt((errors[1] ** 2 + errors[5] ** 2) / 2), abs=1e-12)
    assert stress.score(dataclasses.replace(case, focus=tuple(range(8))), case.stamps[posed],
                        [est[i] for i in posed]).focus_ate == pytest.approx(score.ate_se3, abs=1e-12)
    assert stress.score(dataclasses.replace(case, focus=()), case.stamps, list(est)).focus_ate is None


@pytest.fixture(scope="module")
def fr1_pair():
    """TUM fr1/rpy 120 scored on its far frames too, at strides 1 and 4."""
    return stress.stride_cases(stress.far_frames_case(open_sequence(FR1), "fr1/rpy 120"))


@pytest.fixture(scope="module")
def fr1_runs(fr1_pair):
    """Each stride's run (pipeline, score), once for the tests that read it."""
    return {case.stride: _run(case) for case in fr1_pair}


@needs_fr1
def test_the_fr1_far_frames_are_the_look_past_the_desk(fr1_pair):
    whole, coarse = fr1_pair
    medians = np.array([stress.median_depth(f) for f in whole.frames])
    far = np.array(whole.focus)
    assert len(whole.frames) == 120 and whole.stride == 1
    # What the case says: the focus frames' median valid depth is beyond FAR_M, every other frame's is not.
    assert (medians[far] > stress.FAR_M).all()
    assert (np.delete(medians, far) <= stress.FAR_M).all()
    # One look past the desk, 0.9 s of it, and the rule is not on a knife edge: the clip's medians are bimodal,
    # near ones at most 1.7 m (the desk) and far ones at least 2.05 m, so any bound in between picks these frames.
    assert np.array_equal(far, np.arange(far[0], far[0] + len(far))) and len(far) >= 20
    assert np.delete(medians, far).max() < 1.7 and medians[far].min() > 2.05
    # The stride-4 case keeps every 4th frame, and in focus exactly the far frames among them.
    assert [f.index for f in coarse.frames] == [f.index for f in whole.frames][::4] and coarse.stride == 4
    far_indices = {whole.frames[i].index for i in far}
    assert {coarse.frames[i].index for i in coarse.focus} == {f.index for f in coarse.frames} & far_indices


@needs_fr1
def test_fr1_with_its_far_depth_frames_is_tracked(fr1_runs):
    # The far frames are the noisy ones (Kinect noise ~4x the desk's at 2.5-3 m) and where the clip drifts: their
    # error is ~1.8x the clip's. Bounds and their margin: FR1_* above.
    pipeline, score = fr1_runs[1]
    assert pipeline.stats.lost_frames <= FR1_MAX_LOST
    assert score.ate_se3 < FR1_ATE_M and score.worst < FR1_WORST_M
    assert score.focus_posed >= 20 and score.focus_ate < FR1_FAR_ATE_M


@needs_fr1
def test_fr1_drift_per_keyframe_stride_1_against_stride_4(fr1_runs):
    # The goal is stride 1 no worse than 1.2x stride 4: more keyframes should not mean more drift.
    (fine, fine_score), (coarse, coarse_score) = fr1_runs[1], fr1_runs[4]
    assert len(fine.map) > len(coarse.map)  # stride 1 does make more keyframes (more links to drift over)
    assert fine_score.ate_se3 / coarse_score.ate_se3 < FR1_MAX_STRIDE_RATIO


@needs_cabinet
def test_the_cabinet_loop_without_texture_at_1_5_hz():
    # 58 keyframes 15 cm / 7° apart, a plain cabinet, a loop back to the start. Bounds: CABINET_* above (goal:
    # 5 cm, a loop edge, nothing lost).
    case = stress.clip_case(open_sequence(CABINET), "cabinet", "")
    assert len(case.frames) == 58
    pipeline, score = _run(case)
    assert pipeline.stats.lost_frames <= CABINET_MAX_LOST
    assert pipeline.backend.summary()["loop_edges"] >= CABINET_MIN_LOOP_EDGES
    assert score.ate_se3 < CABINET_ATE_M


def test_longest_run_is_the_first_longest_window():
    keep = np.array([1, 1, 0, 1, 1, 1, 0, 1, 1, 1], bool)
    assert stress.longest_run(keep) == (3, 6)  # two runs of 3: the first
    assert stress.longest_run(np.ones(4, bool)) == (0, 4) and stress.longest_run(np.zeros(4, bool)) == (0, 0)


@pytest.fixture(scope="module")
def kitchen_far(kitchen):
    return stress.far_depth_case(kitchen)


@needs_kitchen
def test_the_kitchen_far_depth_case_has_only_depth_beyond_2_m(kitchen, kitchen_far):
    frames = kitchen_far.frames
    first, last = frames[0].index, frames[-1].index
    assert [f.index for f in frames] == list(range(first, last + 1)) and len(frames) >= 60  # 2 s at 30 Hz
    for f in frames:
        valid = f.depth[f.depth > 0]
        assert valid.min() > stress.FAR_M  # nothing at 2 m or nearer is left
        assert valid.size >= stress.FAR_FRACTION * f.depth.size  # and half the image still has depth
        assert np.array_equal(f.rgb, kitchen[f.index].rgb)  # the colour is the sensor's
    # The window is the longest such run: the frames on either side keep less than half their pixels.
    for outside in (first - 1, last + 1):
        if 0 <= outside < len(kitchen):
            assert stress.far_fraction(kitchen[outside]) < stress.FAR_FRACTION


@needs_kitchen
def test_the_kitchen_seen_only_beyond_2_m_is_tracked(kitchen_far):
    # A camera looking across a room: only the Kinect's far, noisier depth (the counter and everything nearer
    # removed), 114 frames. Bounds: KITCHEN_FAR_* above.
    pipeline, score = _run(kitchen_far)
    assert pipeline.stats.lost_frames == 0
    assert score.ate_se3 < KITCHEN_FAR_ATE_M and score.worst < KITCHEN_FAR_WORST_M


@needs_kitchen
@pytest.mark.slow
def test_kitchen_drift_per_keyframe_stride_1_against_stride_4(kitchen):
    # 500 frames against 125: stride 1 should not drift more for having more keyframes to chain (issue 36).
    fine_case, coarse_case = stress.stride_cases(stress.clip_case(kitchen, "kitchen", ""))
    (fine, fine_score), (coarse, coarse_score) = _run(fine_case), _run(coarse_case)
    assert fine.stats.lost_frames == 0 and coarse.stats.lost_frames == 0
    assert fine_score.ate_se3 < KITCHEN_ATE_M and coarse_score.ate_se3 < KITCHEN_ATE_M
    assert fine_score.ate_se3 / coarse_score.ate_se3 < KITCHEN_MAX_STRIDE_RATIO


def test_bench_tracking_prints_a_stress_case_beside_open3d(capsys):
    # The benchmark's stress path on the bundled sample's first 6 frames in grey (the shared cases take minutes):
    # one row per system and case, with the counts the issue asks for.
    from pow3rmap.testing import BUNDLED_SAMPLE
    from pow3rmap.io.trajectory import read_open3d_log_matrices
    from pow3rmap.tools.bench_tracking import print_stress, run_stress

    seq = open_sequence(BUNDLED_SAMPLE)
    _, poses = read_open3d_log_matrices(BUNDLED_SAMPLE / "reference_open3d_estimate.log")
    frames = [stress.flat_grey(dataclasses.replace(seq[i], pose_gt=poses[i])) for i in range(6)]
    # The grey frames at strides 1 and 2, as a drift pair: the ratio column is filled as well.
    rows = run_stress(stress.stride_cases(stress.StressCase("sample grey", frames, ""), strides=(1, 2)), [], CPU, True)
    assert [r["run"] for r in rows] == ["pow3rmap", "Open3D dense SLAM"] * 2
    assert rows[0]["lost"] == 0 and rows[0]["frames"] == 6 and rows[0]["keyframes"] >= 1
    assert rows[0]["ate_se3"] < 0.01  # 6 clean frames ~2.4 cm apart: millimetres from the reference
    # The drift ratio, as stated: each system's stride-1 SE3 ATE over its own at the pair's coarser stride.
    fine, coarse = rows[:2], rows[2:]
    assert [r["frames"] for r in fine + coarse] == [6, 6, 3, 3]
    for f, c in zip(fine, coarse):
        assert f["run"] == c["run"] and f["coarse_stride"] == 2 and "stride_ratio" not in c
        assert f["stride_ratio"] == pytest.approx(f["ate_se3"] / c["ate_se3"], rel=1e-12)
    print_stress(rows)
    table = capsys.readouterr().out
    assert "| sample grey, stride 1 | pow3rmap | 6 | 0 |" in table and "Open3D dense SLAM" in table
    assert f"| {fine[0]['stride_ratio']:.2f} (stride 2) |" in table


def test_an_open3d_failure_is_a_row_of_the_stress_table(monkeypatch, capsys):
    # Open3D's dense SLAM raises on a singular ICP system (once in three runs of fr1/rpy at stride 4): the bench
    # records it and goes on with the next case.
    from pow3rmap.testing import BUNDLED_SAMPLE
    from pow3rmap.io.trajectory import read_open3d_log_matrices
    from pow3rmap.tools import bench_tracking

    def singular(frames, device):
        raise RuntimeError("[Open3D Error] Singular 6x6 linear system detected, tracking failed.\n")

    monkeypatch.setattr(bench_tracking, "run_open3d_slam", singular)
    seq = open_sequence(BUNDLED_SAMPLE)
    _, poses = read_open3d_log_matrices(BUNDLED_SAMPLE / "reference_open3d_estimate.log")
    frames = [dataclasses.replace(seq[i], pose_gt=poses[i]) for i in range(3)]
    rows = bench_tracking.run_stress([stress.StressCase("sample", frames, "")] * 2, [], CPU, True)
    assert [r["run"] for r in rows] == ["pow3rmap", "Open3D dense SLAM"] * 2
    assert "Singular" in rows[1]["failed"] and np.isnan(rows[1]["ate_se3"])
    bench_tracking.print_stress(rows)
    assert "| sample | Open3D dense SLAM | 3 | failed: [Open3D Error] Singular" in capsys.readouterr().out
