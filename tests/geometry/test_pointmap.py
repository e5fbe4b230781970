"""Scale site (paper Eq. 1) and most-confident fusion (paper Eq. 2)."""

import torch

from pow3rmap.geometry.camera import backproject_depth
from pow3rmap.geometry.pointmap import depth_scale_factor, fuse_most_confident

K = torch.tensor([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])


def _depth(seed=0):
    g = torch.Generator().manual_seed(seed)
    return 1.0 + 2.0 * torch.rand(48, 64, generator=g)


def test_exact_factor_on_a_scaled_pointmap():
    Z = _depth()
    X = backproject_depth(Z, K) / 2.5  # the network predicted everything 2.5x too small
    assert torch.isclose(depth_scale_factor(X, Z), torch.tensor(2.5), rtol=1e-6)


def test_outliers_beyond_the_clip_are_pulled_back_not_averaged_in():
    Z = _depth()
    X = backproject_depth(Z, K)
    X[:2, :2] *= 1e-6  # 4 wild pixels whose ratio is 1e6
    s = depth_scale_factor(X, Z)
    # 4 of 3072 ratios are clipped to 10x the median (1.0): log-mean = 4·ln(10)/3072.
    expected = torch.exp(torch.tensor(4 * 2.302585093 / (48 * 64)))
    assert torch.isclose(s, expected, rtol=1e-5)


def test_holes_and_nan_are_ignored():
    Z = _depth()
    X = backproject_depth(Z, K) * 0.5
    Z_holes = Z.clone()
    Z_holes[10:20] = 0.0
    Z_holes[30:32] = torch.nan
    assert torch.isclose(depth_scale_factor(X, Z_holes), torch.tensor(2.0), rtol=1e-6)


def test_fewer_than_50_valid_pixels_stay_unscaled():
    Z = torch.zeros(48, 64)
    Z[0, :49] = 1.0
    X = backproject_depth(_depth(), K) * 0.1
    assert depth_scale_factor(X, Z).item() == 1.0
    Z[0, 49] = 1.0  # the 50th valid pixel switches it on
    assert depth_scale_factor(X, Z).item() != 1.0


def test_fusion_keeps_the_most_confident_prediction_per_pixel():
    X_old, X_new = torch.zeros(2, 3, 3), torch.ones(2, 3, 3)
    C_old = torch.tensor([[1.0, 5.0, 2.0], [3.0, 3.0, 0.0]])
    C_new = torch.tensor([[2.0, 4.0, 2.0], [9.0, 1.0, 1.0]])
    X, C = fuse_most_confident(X_old, C_old, X_new, C_new)
    assert torch.equal(C, torch.maximum(C_old, C_new))
    assert torch.equal(X[..., 0], (C_new > C_old).float())  # ties keep the old prediction
    X_nan = X_new.clone()
    X_nan[1, 0] = torch.nan
    X2, C2 = fuse_most_confident(X_old, C_old, X_nan, C_new)
    assert X2[1, 0].eq(0).all() and C2[1, 0] == 3.0  # a non-finite prediction never replaces a point
