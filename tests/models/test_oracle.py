"""The oracle predictor: exact two-view pointmaps from sensor depth and GT, with seeded perturbations."""

from pathlib import Path

import pytest
import torch

from pow3rmap.config import OracleConfig
from pow3rmap.errors import DatasetError
from pow3rmap.frames import Frame
from pow3rmap.geometry.camera import project
from pow3rmap.io.datasets import open_sequence
from pow3rmap.models.oracle import OraclePredictor

SAMPLE = Path(__file__).resolve().parents[2] / "pow3rmap" / "data" / "sample_icl_livingroom1"
CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def frames():
    seq = open_sequence(SAMPLE, max_frames=5)
    return [seq[i] for i in range(5)]


def test_pair_is_geometrically_exact(frames):
    # X_kf is the keyframe's depth moved into the frame with GT: projected into the frame it must land on
    # the frame's own depth. Clean synthetic depth and GT agree to < 1 mm (dataset README).
    f, k = frames[4], frames[0]
    pred = OraclePredictor(OracleConfig(), CPU).predict_pair(f, k)
    uv, z = project(pred.X_ji, torch.from_numpy(f.K).float())
    u, v = uv[..., 0].round().long(), uv[..., 1].round().long()
    inside = (pred.C_ji > 0) & (u >= 0) & (u < 512) & (v >= 0) & (v < 384) & (z > 0)
    depth_f = torch.from_numpy(f.depth)[v[inside], u[inside]]
    seen = depth_f > 0
    dz = (z[inside][seen] - depth_f[seen]).abs()
    assert inside.float().mean() > 0.8
    assert dz.median() < 2e-3  # nearest-pixel lookup on a slanted scene adds about a millimetre
    assert torch.equal(pred.C_ii > 0, torch.from_numpy(f.depth > 0))


def test_global_scale_and_seeded_perturbations(frames):
    f, k = frames[1], frames[0]
    exact = OraclePredictor(OracleConfig(), CPU).predict_pair(f, k)
    scaled = OraclePredictor(OracleConfig(global_scale=0.5), CPU).predict_pair(f, k)
    assert torch.allclose(scaled.X_ii, exact.X_ii * 0.5) and torch.allclose(scaled.X_ji, exact.X_ji * 0.5)
    cfg = OracleConfig(scale_error=0.05, point_noise=0.01, outlier_fraction=0.1, hole_fraction=0.2, seed=3)
    a = OraclePredictor(cfg, CPU).predict_pair(f, k)
    b = OraclePredictor(cfg, CPU).predict_pair(f, k)
    assert torch.equal(a.X_ii, b.X_ii) and torch.equal(a.C_ji, b.C_ji)  # same seed, same pass
    holes = (a.C_ii == 0).float().mean() - (exact.C_ii == 0).float().mean()
    assert 0.17 < holes < 0.23  # 20 % holes on top of the sensor's own
    c = OraclePredictor(OracleConfig(**{**cfg.__dict__, "seed": 4}), CPU).predict_pair(f, k)
    assert not torch.equal(a.X_ii, c.X_ii)


def test_frames_without_gt_are_a_clear_error(frames):
    f = frames[0]
    no_gt = Frame(index=7, timestamp=0.2, rgb=f.rgb, depth=f.depth, K=f.K, pose_gt=None, name="x.jpg")
    with pytest.raises(DatasetError, match="no ground-truth pose"):
        OraclePredictor(OracleConfig(), CPU).predict_pair(no_gt, f)
