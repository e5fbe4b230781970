"""pow3rmap/geometry/pose_agreement.py: sample_points back-projects only the pixels it keeps."""

import numpy as np
import pytest
import torch

from pow3rmap.geometry.camera import backproject_depth
from pow3rmap.geometry.pose_agreement import sample_points


@pytest.mark.parametrize("stride", [1, 3, 16])
def test_sampled_points_are_those_of_the_whole_back_projection_to_the_bit(stride):
    # The tracker's pose check and the revisit and map-only overlap tests read these points: subsampling first
    # must not move any of them, nor the pixels that are dropped (no depth, not finite).
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.3, 5.0, (50, 70)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = 0.0
    depth[4, 5] = np.nan
    K = np.array([[301.7, 0.0, 34.2], [0.0, 298.3, 24.9], [0.0, 0.0, 1.0]])
    whole = backproject_depth(torch.from_numpy(depth.astype(np.float64)), torch.from_numpy(K))
    whole = whole[::stride, ::stride].reshape(-1, 3)
    expected = whole[torch.isfinite(whole[:, 2]) & (whole[:, 2] > 0)].numpy()
    got = sample_points(depth, K, stride)
    assert got.dtype == np.float64 and len(got) > 0 and np.array_equal(got, expected)
