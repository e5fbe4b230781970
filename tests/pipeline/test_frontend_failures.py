"""Bad predictions reach the two-view front end as statuses, never as exceptions.

A wrapper around the oracle corrupts chosen passes the way a network can fail: NaN/inf pointmaps,
no confident pixel at all (an empty match set), a scene that is a single plane.
"""

import numpy as np
import pytest
import torch

from pow3rmap.config import load_config
from pow3rmap.frames import Frame
from pow3rmap.io.datasets import open_sequence
from pow3rmap.models.oracle import OraclePredictor
from pow3rmap.pipeline import LOST, TRACKED, Pipeline
from pow3rmap.testing import BUNDLED_SAMPLE
from pow3rmap.types import PairPrediction

CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def frames():
    seq = open_sequence(BUNDLED_SAMPLE, max_frames=5)  # GT exists for these five frames
    return [seq[i] for i in range(5)]


class Corrupting(OraclePredictor):
    """The oracle, with the passes of some frames replaced by ``corrupt(prediction)``."""

    def __init__(self, bad_frames, corrupt):
        super().__init__(load_config().oracle, CPU)
        self.bad_frames, self.corrupt = set(bad_frames), corrupt

    def predict_pair(self, frame, keyframe):
        pred = super().predict_pair(frame, keyframe)
        return self.corrupt(pred) if frame.index in self.bad_frames else pred


def _run(frames, predictor):
    pipeline = Pipeline(load_config(overrides=["keyframes.reinit_after_lost=10"]), CPU, predictor)
    return pipeline, [pipeline.step(f) for f in frames]


def _rotation_deg(R):
    return np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_pointmaps_lose_the_frame_and_the_run_goes_on(frames, value):
    def poison(p):
        return PairPrediction(torch.full_like(p.X_ii, value), p.C_ii, torch.full_like(p.X_ji, value), p.C_ji,
                              p.X_jj, p.C_jj)

    pipeline, results = _run(frames, Corrupting({2}, poison))
    assert results[2].status == LOST and results[2].reason
    assert np.all(np.isfinite(results[2].T_WC))
    assert results[3].status == TRACKED and results[4].status == TRACKED
    assert pipeline.stats.lost_frames == 1
    # The frames after the bad one are still right: within 1 mm of GT (exact oracle, clean depth).
    err = np.linalg.inv(frames[4].pose_gt) @ frames[0].pose_gt @ results[4].T_WC
    assert np.linalg.norm(err[:3, 3]) < 1e-3


def test_an_empty_match_set_is_a_lost_frame(frames):
    def no_confidence(p):
        return PairPrediction(p.X_ii, torch.zeros_like(p.C_ii), p.X_ji, torch.zeros_like(p.C_ji), p.X_jj, p.C_jj)

    pipeline, results = _run(frames, Corrupting({1, 2}, no_confidence))
    assert [r.status for r in results[1:3]] == [LOST, LOST]
    assert "too few" in results[1].reason
    assert results[3].status == TRACKED


def test_a_single_plane_is_tracked_close_to_gt(frames):
    # A fronto-parallel wall at 1.5 m seen by every frame (with the GT motion): reprojection plus
    # log-depth residuals still constrain the pose, so tracking must hold on every frame and stay close
    # to GT (1 cm, 0.5°: the exact oracle leaves only the plane's weak in-plane constraint).
    wall = [Frame(f.index, f.timestamp, f.rgb, np.full_like(f.depth, 1.5), f.K, f.pose_gt, f.name) for f in frames]
    pipeline, results = _run(wall, OraclePredictor(load_config().oracle, CPU))
    assert [r.status for r in results[1:]] == [TRACKED] * (len(wall) - 1)
    assert pipeline.stats.lost_frames == 0
    for i in range(1, len(wall)):
        err = np.linalg.inv(wall[i].pose_gt) @ wall[0].pose_gt @ results[i].T_WC
        assert np.linalg.norm(err[:3, 3]) < 0.01 and _rotation_deg(err[:3, :3]) < 0.5
