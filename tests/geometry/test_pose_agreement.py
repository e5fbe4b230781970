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


def test_one_ranking_of_the_views_that_see_a_view():
    # The ranking that loop candidates from the poses, revisits and map-only culling share: the view's own pose sees
    # every one of its points, the same pose turned away none, and the kept views come most overlapping first, ties
    # in their order, within the threshold and the limit.
    from pow3rmap.geometry.pose_agreement import most_seen, seen_by
    from pow3rmap.io.datasets import open_sequence
    from pow3rmap.testing import BUNDLED_SAMPLE

    frame = open_sequence(BUNDLED_SAMPLE, max_frames=1)[0]
    turned = np.diag([-1.0, 1.0, -1.0, 1.0])  # 180° about the camera's y axis: everything is behind it
    overlap = seen_by(frame.depth, frame.K, np.eye(4), np.stack([np.eye(4), turned]))
    assert overlap[0] == pytest.approx(1.0) and overlap[1] == 0.0
    assert most_seen(np.array([0.2, 0.9, 0.5, 0.9]), 0.3) == [1, 3, 2]
    assert most_seen(np.array([0.2, 0.9, 0.5, 0.9]), 0.3, limit=2) == [1, 3]
    assert most_seen(np.zeros(3), 0.3) == []
