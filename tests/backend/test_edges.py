"""Edge directions from passes: the projection shortcut for sensor depth agrees with projective matching."""

import numpy as np
import torch

from pow3rmap.backend.edges import MatchWeights, compact_directions, matched_direction
from pow3rmap.types import PairPass
from pow3rmap.config import MatchingConfig
from pow3rmap.geometry.camera import backproject_depth
from pow3rmap.io.datasets import open_sequence
from pow3rmap.io.trajectory import read_open3d_log_matrices
from pow3rmap.testing import BUNDLED_SAMPLE


def _pair(i: int, j: int, with_K: bool) -> tuple[PairPass, torch.Tensor, torch.Tensor]:
    seq = open_sequence(BUNDLED_SAMPLE)
    _, gt = read_open3d_log_matrices(BUNDLED_SAMPLE / "trajectory.log")
    fi, fj = seq[i], seq[j]
    K = torch.from_numpy(fi.K).float()
    X_i = backproject_depth(torch.from_numpy(fi.depth), K)
    X_j = backproject_depth(torch.from_numpy(fj.depth), K)
    C_i, C_j = (X_i[..., 2] > 0).float(), (X_j[..., 2] > 0).float()
    T = torch.from_numpy(np.linalg.inv(gt[i]) @ gt[j]).float()
    X_ji = torch.where(C_j[..., None] > 0, X_j @ T[:3, :3].T + T[:3, 3], torch.zeros_like(X_j))
    return PairPass(X_i, C_i, X_ji, C_j, K=K if with_K else None), C_i, C_j


def match_direction(i, j, pair, C_i, C_j, weights, matching, stride=1, budget=None):
    """One direction matched and compacted on its own: (DirectedEdge, match fraction)."""
    return compact_directions([matched_direction(i, j, pair, C_i, C_j, weights, matching, stride)], budget)[0]


def test_projection_shortcut_matches_projective_matching_on_sensor_depth():
    # Sensor points lie on their pixel rays, so the pixel whose ray explains X_ji[m] is its rounded
    # projection. Frames 0 and 4 of the bundled sample (GT relative pose): the two must pick the same
    # pixel almost everywhere both match (measured 99.98 %; the LM stops within its 1e-6 tolerance,
    # which can leave a point a rounding boundary away) and keep similar fractions (0.941 vs 0.935).
    weights = MatchWeights(None, 1.5)
    cfg = MatchingConfig()
    fast, C_i, C_j = _pair(0, 4, with_K=True)
    slow, _, _ = _pair(0, 4, with_K=False)
    e_fast, f_fast = match_direction(0, 1, fast, C_i, C_j, weights, cfg)
    e_slow, f_slow = match_direction(0, 1, slow, C_i, C_j, weights, cfg)
    assert f_fast > 0.9 and abs(f_fast - f_slow) < 0.02
    a = dict(zip(e_fast.pix_j.tolist(), e_fast.pix_i.tolist()))
    b = dict(zip(e_slow.pix_j.tolist(), e_slow.pix_i.tolist()))
    common = a.keys() & b.keys()
    assert len(common) > 0.9 * len(b)
    assert np.mean([a[m] == b[m] for m in common]) > 0.999


def test_both_directions_compacted_together_equal_the_one_at_a_time_compaction():
    # The backend matches both directions of an edge on the device and reads their counts and fractions in one
    # host read (`compact_directions`). The edges must be bit for bit what compacting each direction with its
    # own nonzero and float() gives (the earlier code), with and without a budget and on a stride grid.
    weights = MatchWeights(None, 1.5)
    cfg = MatchingConfig()
    forward, C_0, C_4 = _pair(0, 4, with_K=True)
    backward, _, _ = _pair(4, 0, with_K=True)
    for stride, budget in ((1, None), (1, 1000), (4, 300)):
        matched = [matched_direction(0, 4, forward, C_0, C_4, weights, cfg, stride),
                   matched_direction(4, 0, backward, C_4, C_0, weights, cfg, stride)]
        together = compact_directions(matched, budget)
        for d, (edge, fraction) in zip(matched, together):
            idx = torch.nonzero(d.keep)[:, 0]
            if budget is not None and idx.numel() > budget:
                idx = idx[torch.arange(budget) * idx.numel() // budget]
            m = idx if d.grid is None else d.grid[idx]
            assert fraction == float(d.fraction) and 0.5 < fraction <= 1.0
            assert (edge.i, edge.j) == (d.i, d.j) and len(edge) == idx.numel() > 0
            assert torch.equal(edge.pix_j, m.to(torch.int32)) and torch.equal(edge.pix_i, d.n[idx].to(torch.int32))
            assert torch.equal(edge.q, d.Q[idx].to(torch.float16))
            assert budget is None or len(edge) == budget
        assert match_direction(0, 4, forward, C_0, C_4, weights, cfg, stride, budget)[1] == together[0][1]
