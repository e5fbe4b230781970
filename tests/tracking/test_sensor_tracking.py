"""Sensor front end tracking on real frames: the feature check against false tracks, losses that are found
without being forced, relocalisation after a jump, the kitchen at a low frame rate, and the parts.

Data from ../shared (skipped with a reason when absent): TUM fr1/rpy (30 frames of fast hand-held rotation,
motion-capture ground truth) and 7-Scenes redkitchen (500 frames with revisits, KinectFusion ground truth).
"""

import dataclasses

import numpy as np
import pytest
import torch

from pow3rmap.config import load_config
from pow3rmap.eval.trajectory import ape
from pow3rmap.geometry.pose_agreement import disagreement_px, sample_points
from pow3rmap.io.datasets import open_sequence
from pow3rmap.io.trajectory import Trajectory
from pow3rmap.pipeline import LOST, RELOCALISED, TRACKED, Pipeline
from pow3rmap.geometry.lie import rigid_matrices
from pow3rmap.testing import SHARED_DATA
from pow3rmap.tracking.local_model import render_depth

TUM = SHARED_DATA / "tum_fr1_rpy_first30"
KITCHEN = SHARED_DATA / "7scenes_redkitchen_first500"
needs_tum = pytest.mark.skipif(not TUM.is_dir(), reason="../shared/data/tum_fr1_rpy_first30 is not present")
needs_kitchen = pytest.mark.skipif(not KITCHEN.is_dir(), reason="../shared/data/7scenes_redkitchen_first500 is not present")
CPU = torch.device("cpu")


def _run(seq, indices, *sets):
    pipeline = Pipeline(load_config(None, list(sets)), CPU)
    results = [pipeline.step(seq[i]) for i in indices]
    pipeline.finish()
    return pipeline, results


def _tracking_errors_m(pipeline, results, seq, indices):
    """Per tracked frame: the translation error (m) of its tracked pose relative to its keyframe, against GT."""
    G = seq.gt_poses
    out = {}
    for i, r in zip(indices, results):
        if r.status == TRACKED and r.tracked_against >= 0:
            kf = pipeline.map.keyframes[r.tracked_against]
            T_gt = np.linalg.inv(G[kf.frame_index]) @ G[i]
            out[i] = float(np.linalg.norm((np.linalg.inv(T_gt) @ r.T_tracked)[:3, 3]))
    return out


# -- false tracks across dropped frames -------------------------------------------------------------------


@needs_tum
def test_an_eight_frame_gap_is_tracked_from_the_feature_pose_not_into_a_wrong_minimum():
    # Frames 12-19 dropped (a USB camera stalling): frame 20 is 8 frames (~27 cm of view motion) from frame 11.
    seq = open_sequence(TUM)
    keep = list(range(0, 12)) + list(range(20, 30))
    pipeline, results = _run(seq, keep)
    errors = _tracking_errors_m(pipeline, results, seq, keep)
    # With the check: frame 20 is tracked, 2.8 cm off its GT pose relative to the keyframe (measured; PnP on
    # blurred Kinect frames restarts ICP in the right basin). 5 cm: the accuracy of ICP on fr1/rpy per frame.
    assert results[keep.index(20)].status == TRACKED
    assert errors[20] < 0.05
    assert pipeline.frontend.summary()["tracking"]["restarted"] >= 1
    # Without it, ICP converges 26 cm off (measured) and calls it tracked: the false track the check removes.
    pipeline_off, results_off = _run(seq, keep, "feature_pose.when=never")
    assert _tracking_errors_m(pipeline_off, results_off, seq, keep)[20] > 0.15


@needs_tum
def test_a_gap_the_features_cannot_verify_is_lost_never_tracked_wrongly():
    # Frames 8-15 dropped: frame 16 is blurred, SIFT finds too few matches with its keyframe ("not enough
    # support") and ICP's 34 % overlap is below feature_pose.unverified_min_overlap; without the check ICP
    # tracks it 25 cm off (measured). Every frame must be lost, relocalised, or tracked within 5 cm (measured
    # worst 2.5 cm).
    seq = open_sequence(TUM)
    keep = list(range(0, 8)) + list(range(16, 30))
    pipeline, results = _run(seq, keep)
    tracking = pipeline.frontend.summary()["tracking"]
    # SIFT has too little support on the blurred frame, so the check's pose comes from the geometry (FPFH
    # RANSAC refined by ICP); ICP from the motion prior disagrees with it by 59 px (measured) and neither ICP
    # restart agrees: the frame is lost, never tracked on ICP's word alone.
    assert tracking["geometric_poses"] >= 1
    assert results[keep.index(16)].status == LOST
    assert "disagree" in results[keep.index(16)].reason
    assert max(_tracking_errors_m(pipeline, results, seq, keep).values()) < 0.05


@needs_tum
def test_a_jump_back_is_lost_and_relocalised_without_forcing_the_loss():
    # Frames 0-29, then frame 2 again (a kidnapped camera, ~40° away from the last keyframe): ICP finds 18 %
    # overlap, the frame is lost by itself, retrieval finds the early keyframes and relocalisation places it.
    seq = open_sequence(TUM)
    keep = list(range(0, 30)) + list(range(2, 10))
    pipeline, results = _run(seq, keep)
    assert results[30].status == RELOCALISED
    assert pipeline.stats.relocalisations >= 1
    poses = pipeline.poses()
    # The revisited frames against their own first-pass poses (same images, same place): measured 0.2-2.3 cm;
    # 4 cm is twice the per-frame accuracy of the sensor front end on fr1/rpy (two poses compared).
    revisit = [float(np.linalg.norm((np.linalg.inv(poses[i]) @ poses[30 + n])[:3, 3])) for n, i in enumerate(keep[30:])]
    assert max(revisit) < 0.04


# -- the kitchen at a low frame rate ------------------------------------------------------------------------


@needs_kitchen
def test_kitchen_every_16th_frame_is_tracked_without_loss_and_closes_loops():
    # 32 frames, 12 cm and 4.5° apart (median; at most 21 cm and 11.5°). Before the feature check: 4 lost,
    # 13.3 cm ATE. Now: 0 lost, all-frame SE3 ATE 3.1 cm (measured); the goal is 4 cm. The camera revisits
    # the counter: loop edges must be accepted (measured 20 of 41 candidates).
    seq = open_sequence(KITCHEN, stride=16)
    indices = list(range(len(seq)))
    pipeline, results = _run(seq, indices)
    assert pipeline.stats.lost_frames == 0
    assert all(r.status in ("init", TRACKED) for r in results)
    assert pipeline.backend.summary()["loop_edges"] >= 1
    stamps = np.array([r.timestamp for r in results])
    est = Trajectory.from_matrices(stamps, np.stack(rigid_matrices(pipeline.poses())))
    gt = Trajectory.from_matrices(stamps, seq.gt_poses)
    assert ape(gt, est, align="se3", max_diff=0.02).rmse < 0.04


# -- the parts ------------------------------------------------------------------------------------------------


def _textureless(frame):
    return dataclasses.replace(frame, rgb=np.full_like(frame.rgb, 128))


def _depth_in_a_patch(frame):
    depth = np.zeros_like(frame.depth)
    depth[200:240, 300:340] = frame.depth[200:240, 300:340]
    return dataclasses.replace(frame, depth=depth)


@needs_tum
@pytest.mark.parametrize("spoil", [_textureless, _depth_in_a_patch], ids=["no-texture", "depth-in-a-patch"])
def test_a_frame_without_feature_support_is_checked_by_its_geometry_or_left_to_icp(spoil):
    # A frame with one grey level (no SIFT): its full depth still has structure, so the check's pose comes from
    # the geometry (FPFH RANSAC + ICP) and agrees with ICP. With depth in a 40×40 patch only, neither SIFT
    # matches can be lifted nor is there geometry to register: "not enough support", ICP decides, it is
    # counted, and nothing raises.
    seq = open_sequence(TUM)
    pipeline = Pipeline(load_config(None, ["feature_pose.when=always"]), CPU)
    pipeline.step(seq[0])
    result = pipeline.step(spoil(seq[1]))
    assert result.status in (TRACKED, LOST)
    tracking = pipeline.frontend.summary()["tracking"]
    assert tracking["feature_checks"] == 1
    if spoil is _textureless:
        assert tracking["geometric_poses"] == 1 and tracking["agreed"] == 1 and result.status == TRACKED
    else:
        assert tracking["not_enough_support"] == 1 and tracking["geometric_poses"] == 0


def test_pose_disagreement_is_the_pixel_shift_of_the_points():
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    depth = np.full((480, 640), 2.0, np.float32)
    points = sample_points(depth, K, 16)
    assert points.shape == (30 * 40, 3) and np.allclose(points[:, 2], 2.0)
    T = np.eye(4)
    assert disagreement_px(points, K, T, T) == 0.0
    moved = np.eye(4)
    moved[0, 3] = 0.02  # 2 cm sideways at 2 m depth: f·0.02/2 = 5 px for every point
    assert disagreement_px(points, K, T, moved) == pytest.approx(5.0, abs=1e-9)
    assert disagreement_px(points[:0], K, T, moved) == 0.0


def test_the_local_model_keeps_the_nearest_point_per_pixel():
    K = torch.tensor([[100.0, 0, 2], [0, 100.0, 2], [0, 0, 1]])
    # Two points on the ray of pixel (2, 2) at 1 m and 3 m, one at pixel (0, 2) at 2 m, one behind the camera.
    points = torch.tensor([[0.0, 0.0, 3.0], [0.0, 0.0, 1.0], [-0.04, 0.0, 2.0], [0.0, 0.0, -1.0]])
    depth = render_depth(points, K, 5, 5)
    assert depth[2, 2] == pytest.approx(1.0)
    assert depth[2, 0] == pytest.approx(2.0)
    assert int((depth > 0).sum()) == 2


# -- the frames around a loss -------------------------------------------------------------------------------


@needs_tum
def test_frames_lost_just_before_a_relocalisation_are_tracked_again_against_it(monkeypatch):
    # Frames 0-29, then frames 4 and 3 again (a jump back ~40°). Relocalisation is refused once, so the copy of
    # frame 4 stays lost; the copy of frame 3 relocalises. Frame 4 is one frame from it: tracked again against
    # the new keyframe, it is written as tracked, at the pose of its first pass (same image, same place).
    seq = open_sequence(TUM)
    pipeline = Pipeline(load_config(None, []), CPU)
    real, calls = pipeline.backend.relocalise, []

    def refuse_once(*args, **kwargs):
        calls.append(1)
        return None if len(calls) == 1 else real(*args, **kwargs)

    monkeypatch.setattr(pipeline.backend, "relocalise", refuse_once)
    results = [pipeline.step(seq[i]) for i in list(range(30)) + [4, 3]]
    pipeline.finish()
    assert results[31].status == RELOCALISED
    again = pipeline.results[30]
    assert again.status == TRACKED and again.reason == "tracked again after relocalisation"
    # lost_frames counts the relocalised frame (a loss that relocalisation ended), no longer frame 4's copy.
    assert pipeline.stats.retracked_frames == 1 and pipeline.stats.lost_frames == 1
    assert pipeline.frame_marks()[30] == ""  # written as a posed row
    poses = pipeline.poses()
    # Measured 0.2-2.3 cm for relocalised revisits of this clip; 4 cm: twice the front end's per-frame accuracy.
    assert float(np.linalg.norm((np.linalg.inv(poses[4]) @ poses[30])[:3, 3])) < 0.04


@needs_kitchen
def test_a_relocalised_frame_is_also_joined_to_the_keyframes_made_before_the_loss(monkeypatch):
    # Kitchen frames 0-59 (slow motion, a few keyframes); frame 60 is made lost, and retrieval is made to offer
    # only keyframe 0. The relocalised keyframe is then also matched with the keyframes made just before the
    # loss (reloc.recover_keyframes), which see the same place: those edges let the solve correct their drift.
    seq = open_sequence(KITCHEN)
    pipeline = Pipeline(load_config(None, []), CPU)
    for i in range(60):
        pipeline.step(seq[i])
    before = len(pipeline.map)
    assert before >= 2
    real_track = pipeline.frontend.track

    def lost_once(prediction, keyframe, T_init, T_prev):
        t = real_track(prediction, keyframe, T_init, T_prev)
        return dataclasses.replace(t, ok=False, reason="forced")

    monkeypatch.setattr(pipeline.frontend, "track", lost_once)
    monkeypatch.setattr(pipeline.retrieval, "query", lambda features, k=None, min_score=None, exclude=(): [(0, 1.0)])
    result = pipeline.step(seq[60])
    pipeline.finish()
    assert result.status == RELOCALISED
    summary = pipeline.backend.summary()
    assert summary["recovery_edges"] >= 1
    assert pipeline.backend.graph.has_edge(before - 1, before)  # the keyframe tracking was lost against


def test_a_rejected_frame_names_the_disagreement_of_the_pose_icp_converged_to():
    # ICP lost 1 cm from the feature pose, its restart converged 12 cm away: the frame is lost, and the message must
    # give the converged pose's disagreement (it gave the lost one's, e.g. "16 px (> 20)").
    from pow3rmap.config import FeaturePoseConfig
    from pow3rmap.testing import BUNDLED_SAMPLE
    from pow3rmap.tracking.icp import IcpResult
    from pow3rmap.tracking.sensor_tracking import AGREEMENT_STRIDE, SensorFrame, SensorTracker

    frame = open_sequence(BUNDLED_SAMPLE, max_frames=1)[0]
    near, far = np.eye(4), np.eye(4)
    near[0, 3], far[0, 3] = 0.01, 0.12

    class Restarts:  # ICP's restart from the feature pose converges to `far`
        def align(self, source, target, T_init):
            return IcpResult(far, 0.9, 1e-3, ok=True)

    tracker = SensorTracker(Restarts(), FeaturePoseConfig(), min_overlap=0.75)
    view = SensorFrame(frame, pyramid=None)
    lost = IcpResult(near, 0.2, 1e-3, ok=False, reason="cost rose")
    result = tracker._checked(view, view, lost, np.eye(4))
    points = sample_points(frame.depth, frame.K, AGREEMENT_STRIDE)
    expected = disagreement_px(points, frame.K, far, np.eye(4))
    assert expected > FeaturePoseConfig().agree_px > disagreement_px(points, frame.K, near, np.eye(4))
    assert not result.ok and tracker.counts.rejected == 1
    assert f"disagree by {expected:.0f} px" in result.reason
