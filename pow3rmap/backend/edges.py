"""From a two-view pass to a frozen edge direction: projective matching, Eq. 7's Q and its gate.

For the direction i ← j the pass over (i, j) gives keyframe i's self-view X_ii and keyframe j's
pointmap in camera i, X_ji. Projective matching (Sec. III-C) finds for every pixel m of j the pixel n
of i whose ray explains X_ji[m]. The correspondence carries Q_mn = φ(√(C_ii[n]·C_ji[m])) (Eq. 7,
predictors with learned confidences) or Q ≡ 1 (the sensor front end, whose confidence is an
indicator of valid depth, as q ≡ 1 in tracking). It is kept when the match is valid, Q passes the
gate and both keyframes have a point there; the match fraction is the share of j's pixels that pass.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..config import MatchingConfig
from ..types import PairPass
from ..tracking.matching import match_projective
from .confidence_map import ConfidenceMap
from .graph import DirectedEdge

Tensor = torch.Tensor


class MatchWeights:
    """Q of a correspondence and the gate it must pass (Eq. 7)."""

    def __init__(self, confidence_map: ConfidenceMap | None, gate: float):
        self.confidence_map = confidence_map  # None: Q ≡ 1 (sensor depth, no learned confidence)
        self.gate = gate if confidence_map is not None else 0.0

    def __call__(self, C_i_at_match: Tensor, C_j: Tensor) -> Tensor:
        if self.confidence_map is None:
            return torch.ones_like(C_j)
        return self.confidence_map(torch.sqrt(C_i_at_match * C_j))


def grid_pixels(H: int, W: int, stride: int, device) -> Tensor:
    """(M,) int64 flat indices v·W + u of every stride-th row and column, increasing (no host sync)."""
    v = torch.arange(0, H, stride, device=device)
    u = torch.arange(0, W, stride, device=device)
    return (v[:, None] * W + u[None, :]).reshape(-1)


@dataclass(frozen=True)
class MatchedDirection:
    """The direction i ← j matched on the device, before its correspondences are compacted.

    Attributes:
        i, j: keyframe indices.
        keep: (M,) bool the correspondences that pass, over the matched pixels of j.
        n: (M,) int64 the matched pixel of i of each.
        Q: (M,) Q of each.
        grid: (M,) int64 j's pixel of each (the stride grid), or None when M = P (every pixel, in order).
        count: () int64 number kept; fraction: () float32 the match fraction (device scalars).
    """

    i: int
    j: int
    keep: Tensor
    n: Tensor
    Q: Tensor
    grid: Tensor | None
    count: Tensor
    fraction: Tensor


def matched_direction(i: int, j: int, pair: PairPass, canonical_C_i: Tensor, canonical_C_j: Tensor,
                      weights: MatchWeights, matching: MatchingConfig, stride: int = 1) -> MatchedDirection:
    """The direction i ← j matched (projective matching, Q and its gate, both keyframes' points), all on the
    pass's device with no host read; `compact_directions` turns it into a `DirectedEdge`.

    Args:
        i, j: keyframe indices.
        pair: the pass over (i, j).
        canonical_C_i, canonical_C_j: (H, W) the keyframes' canonical confidences (0 = no point).
        weights: Q and its gate.
        matching: projective matching settings.
        stride: keep the correspondences of every stride-th pixel row and column only. With the projection
            shortcut (sensor depth) and stride > 1 only the grid pixels are matched, and the fraction is
            measured on them: an unbiased estimate of the whole image's from stride⁻² of the work.
    """
    H, W = pair.X_ii.shape[:2]
    P = H * W
    grid = pair.pixels  # the pass moved only the caller's grid of j's pixels
    if grid is None and stride > 1:
        grid = grid_pixels(H, W, stride, pair.X_ji.device)

    def kept(x: Tensor) -> Tensor:  # (P, ...) → the stride grid's pixels
        return x if grid is None else x[grid]

    C_ii = pair.C_ii.reshape(P)
    if pair.pixels is not None:  # the pass moved only those pixels of j (the caller's stride grid)
        X_ji, C_ji = pair.X_ji, pair.C_ji
    else:
        X_ji, C_ji = kept(pair.X_ji.reshape(P, 3)), kept(pair.C_ji.reshape(P))
    if pair.K is not None:  # ray-constrained X_ii: project only the pixels that can be kept
        n, valid = project_match(pair.X_ii, X_ji, pair.K, matching.max_distance)
        Q = weights(C_ii[n], C_ji)
        passed = valid & (Q > weights.gate)
        fraction = passed.float().mean()
    else:
        matches = match_projective(pair.X_ii[None].float(), pair.X_ji[None].float(), matching)
        n, valid = matches.idx[0], matches.valid[0]  # for each pixel m of j
        Q = weights(C_ii[n], pair.C_ji.reshape(P))
        passed = valid & (Q > weights.gate)
        fraction = passed.float().mean()
        n, Q, passed = kept(n), kept(Q), kept(passed)
    keep = passed & (kept(canonical_C_j.reshape(P)) > 0) & (canonical_C_i.reshape(P)[n] > 0)
    return MatchedDirection(i, j, keep, n, Q, grid, keep.sum(), fraction)


def compact_directions(directions: list[MatchedDirection], budget: int | None = None
                       ) -> list[tuple[DirectedEdge, float]]:
    """Each matched direction's kept correspondences compacted into a `DirectedEdge` (at most ``budget``,
    evenly spaced over the kept pixels in raster order, so spread over the image; None = all), with its
    match fraction (0..1). One host read for all of them (the counts and fractions together), then a
    compaction of known size each: no per-direction synchronisation."""
    if not directions:
        return []
    scalars = torch.stack([t.double() for d in directions for t in (d.count, d.fraction)]).tolist()
    out = []
    for k, d in enumerate(directions):
        count, fraction = int(scalars[2 * k]), scalars[2 * k + 1]
        idx = torch.nonzero_static(d.keep, size=count)[:, 0]  # increasing, as nonzero
        if budget is not None and count > budget:
            idx = idx[torch.arange(budget, device=idx.device) * count // budget]  # evenly spaced, increasing
        m = idx if d.grid is None else d.grid[idx]
        # Stored narrow (10 bytes per correspondence): pixel indices fit int32, Q needs no more than fp16.
        out.append((DirectedEdge(d.i, d.j, m.to(torch.int32), d.n[idx].to(torch.int32), d.Q[idx].to(torch.float16)),
                    fraction))
    return out


def project_match(X_ii: Tensor, X_ji: Tensor, K: Tensor, max_distance: float) -> tuple[Tensor, Tensor]:
    """Projective matching when X_ii is ray-constrained by construction (back-projected sensor depth):
    the pixel whose ray explains X_ji[m] is then the rounded projection of X_ji[m], so the ray-space
    Levenberg-Marquardt of `match_projective` reduces to one projection (same pixel up to its
    convergence tolerance, at a small fraction of the cost). Same 3D gate at the final pixel.

    X_ii (H, W, 3), X_ji (H, W, 3) or (M, 3) (points of some of j's pixels), K (3, 3) -> n (M,) int64 pixel of
    i for every given point of j, valid (M,) bool.
    """
    H, W = X_ii.shape[:2]
    Xj = X_ji.reshape(-1, 3)
    z = Xj[:, 2]
    K = K.to(Xj)
    u = torch.round(K[0, 0] * Xj[:, 0] / z + K[0, 2])
    v = torch.round(K[1, 1] * Xj[:, 1] / z + K[1, 2])
    inside = (z > 0) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)  # NaN fails every test
    n = (torch.where(inside, v, torch.zeros_like(v)) * W + torch.where(inside, u, torch.zeros_like(u))).long()
    near = torch.linalg.vector_norm(X_ii.reshape(-1, 3)[n] - Xj, dim=-1) < max_distance
    return n, inside & near & (X_ii.reshape(-1, 3)[n, 2] > 0)
