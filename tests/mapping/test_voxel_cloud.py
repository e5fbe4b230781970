"""The raw-union cloud (pow3rmap.mapping.voxel_cloud): per-voxel means of every entry's world points,
checked against a brute-force NumPy reduction of `MapSnapshot.world_points`, and independent of threads."""

import numpy as np
import pytest
import torch

from pow3rmap.mapping.store import KEYFRAME, MapSnapshot
from pow3rmap.mapping.voxel_cloud import voxel_reduce, voxel_union


def _snapshot(n=3, h=48, w=64, seed=0) -> MapSnapshot:
    """Entries of a wavy wall 1.5-2.5 m away, seen from cameras a few centimetres apart."""
    rng = np.random.default_rng(seed)
    K = np.array([[60.0, 0, w / 2 - 0.5], [0, 60.0, h / 2 - 0.5], [0, 0, 1]])
    T = np.stack([np.eye(4)] * n)
    T[:, :3, 3] = rng.normal(0, 0.05, (n, 3))
    v, u = np.mgrid[0:h, 0:w]
    depth = np.stack([2.0 + 0.3 * np.sin(u / 7.0 + k) + 0.2 * np.cos(v / 5.0) for k in range(n)]).astype(np.float32)
    conf = (rng.random((n, h, w)) > 0.1).astype(np.float32)
    rgb = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    return MapSnapshot(T_WC=T, K=np.stack([K] * n), depth=depth, conf=conf, rgb=rgb, frame_index=np.arange(n),
                       timestamp=np.arange(n, dtype=np.float64), kind=np.full(n, KEYFRAME, np.int8),
                       parent=np.full(n, -1), T_parent=np.stack([np.eye(4)] * n))


def test_reduce_sums_rows_that_share_a_key():
    keys = torch.tensor([5, 1, 5, 3, 1, 5])
    sums = torch.arange(12, dtype=torch.float64).reshape(6, 2)
    k, s, c = voxel_reduce(keys, sums, torch.ones(6, dtype=torch.int64))
    assert k.tolist() == [1, 3, 5] and c.tolist() == [2, 1, 3]
    assert s.tolist() == [[2 + 8, 3 + 9], [6, 7], [0 + 4 + 10, 1 + 5 + 11]]


@pytest.mark.parametrize("voxel", [0.01, 0.05])
def test_union_is_the_per_voxel_mean_of_the_world_points(voxel):
    snap = _snapshot()
    points, colours = voxel_union(snap, conf_threshold=0.5, depth_max=10.0, voxel_size=voxel)
    P, C = snap.world_points(conf_threshold=0.5, depth_max=10.0)
    ijk = np.floor(P.astype(np.float64) / voxel).astype(np.int64)
    _, inverse, counts = np.unique(ijk, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    mean_p = np.zeros((len(counts), 3))
    mean_c = np.zeros((len(counts), 3))
    np.add.at(mean_p, inverse, P.astype(np.float64))
    np.add.at(mean_c, inverse, C.astype(np.float64))
    mean_p /= counts[:, None]
    mean_c /= counts[:, None]
    # np.unique sorts voxels lexicographically, as voxel_union promises; world_points works in float32,
    # the union in float64 from the same float32 rays: 1 µm covers the difference at 2.5 m.
    assert len(points) == len(counts)
    assert np.abs(points - mean_p).max() < 1e-6
    assert np.abs(colours.astype(int) - np.rint(mean_c)).max() <= 1  # a mean at x.5 may round either way
    assert len(points) < len(P)


def test_union_does_not_depend_on_the_thread_count():
    snap = _snapshot(n=4, seed=1)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        a = voxel_union(snap, 0.5, 10.0, 0.01)
        torch.set_num_threads(max(2, threads))
        b = voxel_union(snap, 0.5, 10.0, 0.01)
    finally:
        torch.set_num_threads(threads)
    assert a[0].tobytes() == b[0].tobytes() and a[1].tobytes() == b[1].tobytes()


def test_union_of_nothing_is_empty():
    snap = _snapshot()
    points, colours = voxel_union(snap, conf_threshold=2.0, depth_max=10.0, voxel_size=0.01)
    assert points.shape == (0, 3) and colours.shape == (0, 3)
