"""The map's point count for the progress bar, read from the device only when asked."""

from __future__ import annotations

import torch

from ..types import Pointmap


class MapPointCounter:
    """Keyframe and map-only pixels above ``map.conf_threshold`` (before voxel down-sampling).

    `add` queues a new pointmap's count on the device; `total` reads the queued counts when it is asked
    (the progress bar), not the frame that adds them.
    """

    def __init__(self, conf_threshold: float):
        self.conf_threshold = conf_threshold
        self._total = 0
        self._uncounted: list[torch.Tensor] = []  # () device counts of the pointmaps added since `total` was read

    def add(self, pointmap: Pointmap) -> None:
        self._uncounted.append((pointmap.C > self.conf_threshold).sum())

    @property
    def total(self) -> int:
        """One host read when pointmaps were added since the last call, none otherwise."""
        if self._uncounted:
            self._total += int(torch.stack(self._uncounted).sum())
            self._uncounted = []
        return self._total
