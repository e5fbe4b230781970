"""The raw-union point cloud of a map: every entry's confident pixels in the world, averaged per voxel.

Each entry is reduced to its occupied voxels first (sums of positions and colours, and their weights), and the
per-entry partials are then merged, so the working memory follows the number of occupied voxels, not
the number of pixels (a 500-frame kitchen map holds 17 M confident pixels and ~1 M voxels). Sums are
taken in float64 over points sorted by voxel, by differences of cumulative sums, so the result does not
depend on thread count or device; voxels come out sorted by (ix, iy, iz), so the same map gives the
same cloud, byte for byte.

Sensor depth is averaged by its information: a reading at depth z weighs σ(z_ref)²/σ(z)²
(`pow3rmap.geometry.depth_noise`), so a voxel seen from 1 m and from 3 m takes its position, and colour, mostly
from the near view, whose depth is 7.5 times less noisy. Predicted pointmaps (two-view front ends) have no
such model and count alike.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ..geometry.camera import backproject_depth
from ..geometry.depth_noise import DepthNoise

__all__ = ["voxel_union", "voxel_reduce"]

_BITS = 21  # per axis: ±2^20 voxels (±10 km at 1 cm) packed into one int64 key
_OFFSET = 1 << (_BITS - 1)


def _pack(ijk: Tensor) -> Tensor:
    """(N, 3) int64 voxel indices -> (N,) int64 keys whose order is lexicographic in (i, j, k)."""
    if ijk.numel() and (int(ijk.min()) < -_OFFSET or int(ijk.max()) >= _OFFSET):
        raise ValueError(f"map extends beyond ±{_OFFSET} voxels from the origin; use a larger voxel")
    u = ijk + _OFFSET
    return (u[:, 0] << (2 * _BITS)) | (u[:, 1] << _BITS) | u[:, 2]


def voxel_reduce(keys: Tensor, sums: Tensor, counts: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Merge rows that share a key.

    Args:
        keys: (N,) int64. sums: (N, C) float64. counts: (N,) int64 counts or float64 weights.

    Returns:
        unique keys (M,) ascending, their summed ``sums`` (M, C) and ``counts`` (M,).
    """
    if keys.numel() == 0:
        return keys, sums, counts
    order = torch.argsort(keys, stable=True)
    k, s, c = keys[order], sums[order], counts[order]
    first = torch.ones_like(k, dtype=torch.bool)
    first[1:] = k[1:] != k[:-1]
    starts = torch.nonzero(first).squeeze(1)
    ends = torch.cat([starts[1:], starts.new_tensor([k.numel()])]) - 1
    cs = torch.cat([s.new_zeros(1, s.shape[1]), torch.cumsum(s, dim=0)])
    cc = torch.cat([c.new_zeros(1), torch.cumsum(c, dim=0)])
    return k[starts], cs[ends + 1] - cs[starts], cc[ends + 1] - cc[starts]


def voxel_union(snapshot, conf_threshold: float, depth_max: float, voxel_size: float,
                noise: DepthNoise | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Every entry's pixels with confidence above ``conf_threshold`` and 0 < z ≤ ``depth_max``, at its final
    pose, averaged per ``voxel_size`` cube (position and colour).

    Args:
        snapshot: a `MapSnapshot` (shapes in `pow3rmap.mapping.store`).
        noise: the depth sensor's noise model: each pixel weighs its information (None: every pixel alike).

    Returns:
        points (M, 3) float32 metres, sorted by voxel; colours (M, 3) uint8 (rounded means). Empty arrays
        when no pixel qualifies.
    """
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size!r}")
    merged = _Partials()
    for T, K, z, c, rgb in zip(snapshot.T_WC, snapshot.K, snapshot.depth, snapshot.conf, snapshot.rgb):
        keep = torch.from_numpy((c > conf_threshold) & (z > 0) & (z <= depth_max) & np.isfinite(z))
        if not bool(keep.any()):
            continue
        X = backproject_depth(torch.from_numpy(z), torch.from_numpy(K).float())[keep].double()
        T64 = torch.from_numpy(np.asarray(T, dtype=np.float64))
        P = X @ T64[:3, :3].T + T64[:3, 3]
        ijk = torch.floor(P / voxel_size).long()
        colour = torch.from_numpy(rgb)[keep].double()
        w = X.new_ones(len(P)) if noise is None or noise.uniform else noise.information(X[:, 2])
        merged.add(*voxel_reduce(_pack(ijk), torch.cat([P, colour], dim=1) * w[:, None], w))
    _, s, w = merged.result()
    if w.numel() == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
    mean = s / w[:, None]  # the weighted mean; with every weight 1 (exact in float64), sum / count
    points = mean[:, :3].float().numpy()
    colours = torch.clamp(torch.round(mean[:, 3:]), 0, 255).to(torch.uint8).numpy()
    return points, colours


class _Partials:
    """Per-entry voxel partials, merged as they come: whenever the pending ones hold half as many rows as the
    merged voxels, they are folded in, so memory stays within a small multiple of the map's occupied voxels (all
    partials at once took more than the map itself: docs/performance.md §Long sessions) and a merged row is sorted
    again once per half of the rows it is merged with. The schedule depends only on the rows' counts: the same
    map, the same sums."""

    def __init__(self) -> None:
        self.keys = torch.zeros(0, dtype=torch.int64)
        self.sums = torch.zeros(0, 6, dtype=torch.float64)  # weighted position and colour
        self.counts = torch.zeros(0, dtype=torch.float64)  # the weights' sums
        self._pending: list[tuple[Tensor, Tensor, Tensor]] = []
        self._rows = 0

    def add(self, keys: Tensor, sums: Tensor, counts: Tensor) -> None:
        self._pending.append((keys, sums, counts))
        self._rows += len(keys)
        if 2 * self._rows >= max(len(self.keys), 1):
            self._fold()

    def result(self) -> tuple[Tensor, Tensor, Tensor]:
        """Unique keys (M,) ascending, their weighted sums (M, 6) and weights (M,)."""
        self._fold()
        return self.keys, self.sums, self.counts

    def _fold(self) -> None:
        if not self._pending:
            return
        parts = [(self.keys, self.sums, self.counts), *self._pending]
        self._pending, self._rows = [], 0
        self.keys, self.sums, self.counts = voxel_reduce(*(torch.cat(column) for column in zip(*parts)))
