"""The depth noise model and the ICP that weighs residuals by it.

The models are the published ones (`pow3rmap.geometry.depth_noise` cites them); the weighting is judged on real
Kinect frames whose ground truth is motion capture: the TUM fr3 cabinet, where every pair is 15 cm / 7° apart
and far walls share the view with a near cabinet. Skipped with a reason when the shared data is absent.
"""

import numpy as np
import pytest
import torch

from pow3rmap.config import DepthNoiseConfig, load_config
from pow3rmap.errors import ConfigError
from pow3rmap.device import open3d_device
from pow3rmap.geometry.depth_noise import DepthNoise
from pow3rmap.io.datasets import open_sequence
from pow3rmap.testing import SHARED_DATA
from pow3rmap.tracking.icp import ProjectiveIcp

CABINET = SHARED_DATA / "tum_fr3_cabinet_58kf"


def test_kinect_v1_is_nguyen_et_al():
    # Nguyen, Izadi and Lovell (3DIMPVT 2012): σ(z) = 0.0012 + 0.0019 (z - 0.4)² m; the model stores it expanded.
    noise = DepthNoise.from_config(DepthNoiseConfig(model="kinect_v1"))
    for z in (0.5, 1.0, 2.0, 3.0, 4.5):
        assert noise.sigma(z) == pytest.approx(0.0012 + 0.0019 * (z - 0.4) ** 2, abs=1e-9)
    # 1.4 cm at 3 m (the figure), weight 1 at the 1 m reference, 1/7.5 of it at 3 m.
    assert noise.sigma(3.0) == pytest.approx(0.0140, abs=1e-4)
    assert noise.weight(1.0) == pytest.approx(1.0)
    assert noise.weight(3.0) == pytest.approx(noise.sigma(1.0) / noise.sigma(3.0))
    assert 0.12 < noise.weight(3.0) < 0.15


def test_every_shipped_model_is_positive_and_grows_with_depth():
    # Depth noise of these sensors never falls with distance beyond 1 m; a σ ≤ 0 would give one depth infinite weight.
    for model in ("kinect_v1", "time_of_flight", "stereo"):
        noise = DepthNoise.from_config(DepthNoiseConfig(model=model))
        z = np.linspace(0.2, 8.0, 200)
        assert (noise.sigma(z) > 0).all(), model
        assert (np.diff(noise.sigma(z[z >= 1.0])) > 0).all(), model
    assert DepthNoise.from_config(DepthNoiseConfig(model="uniform")).uniform


def test_custom_coefficients_are_checked_before_a_run():
    ok = load_config(overrides=["depth_noise.model=custom", "depth_noise.coefficients=[0.002,0,0.001]"])
    assert DepthNoise.from_config(ok.depth_noise).sigma(2.0) == pytest.approx(0.006)
    with pytest.raises(ConfigError, match="positive"):  # σ(z) = 0.001 - 0.01 z + 0.001 z² < 0 at 1-9 m
        load_config(overrides=["depth_noise.model=custom", "depth_noise.coefficients=[0.001,-0.01,0.001]"])
    with pytest.raises(ConfigError, match="coefficients must be 3 values"):
        load_config(overrides=["depth_noise.coefficients=[0.001,0.002]"])


def _pair_errors_cm(frames, noise):
    icp = ProjectiveIcp(load_config().icp, open3d_device(torch.device("cpu")), noise)
    errors = []
    for a, b in zip(frames[:-1], frames[1:]):
        T_gt = np.linalg.inv(a.pose_gt) @ b.pose_gt
        r = icp.align(icp.pyramid(b.depth, b.K), icp.pyramid(a.depth, a.K), T_gt, stride=1)
        errors.append(100 * np.linalg.norm((np.linalg.inv(T_gt) @ r.T_target_source)[:3, 3]))
    return np.array(errors)


@pytest.mark.skipif(not CABINET.is_dir(), reason="../shared/data/tum_fr3_cabinet_58kf is not present")
def test_weighing_by_the_noise_model_keeps_icp_at_the_motion_capture_pose():
    # ICP started at the ground-truth motion of each of the cabinet's 57 consecutive pairs slides away from it where
    # every point counts alike: the far walls' centimetre noise outweighs the near cabinet (measured: median 4.9 cm).
    # Weighed by 1/σ(z)², it stays within 1.7 cm at the median, 2.5 cm allowed for other CPUs' float rounding.
    seq = open_sequence(CABINET)
    frames = [seq[i] for i in range(len(seq))]
    uniform = _pair_errors_cm(frames, None)
    weighted = _pair_errors_cm(frames, DepthNoise.from_config(DepthNoiseConfig()))
    assert np.median(uniform) > 3.5
    assert np.median(weighted) < 2.5
    assert np.median(weighted) < 0.6 * np.median(uniform)
