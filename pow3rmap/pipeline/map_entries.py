"""Map-only entries (`MapEntries`, a policy `pow3rmap.pipeline.Pipeline` calls for a tracked frame; paper
Sec. III-F, docs/map.md §Long sessions): which tracked frames are kept for the map, and where their images are held.

- A frame whose track says it sees what its keyframe does not (the front end's ``wants_map_only``) is kept,
  at most one every ``keyframes.map_only_min_gap`` frames and ``keyframes.map_only_max`` in all, unless more
  than ``keyframes.map_only_seen`` of its points lie in the view of an entry kept before: a revisit of a place
  already densified adds nothing (counted as ``map_only_redundant``).
- It is held as an `EntryImage` (7 bytes a pixel). Once those held in memory pass ``map.spill_after_mb``, new
  ones go to a memory-mapped file (`SpillStore`) in ``map.spill_dir`` (default: beside the run's output
  folder, else the system's temporary folder), counted as ``spilled_entries``; when its disk is full they stay
  in memory, counted as ``spill_refused``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import KeyframeConfig, MapConfig
from ..frames import Frame
from ..geometry.pose_agreement import seen_by
from ..mapping.keyframes import EntryImage, KeyframeMap, MapOnlyKeyframe
from ..mapping.spill import SpillStore
from ..tracking.protocols import FrontEnd
from ..types import Track
from .map_points import MapPointCounter
from .state import PipelineStats

MIB = 2**20


class MapEntries:
    """The pipeline's map-only entries: which tracked frames it keeps, and where their images are held.
    ``rule``: ``keyframes`` (``map_only_*``); ``spill_dir``: where entries spill to (``map.spill_dir`` first,
    then the caller's folder, else the system's temporary folder); the others are the loop's own objects."""

    def __init__(self, rule: KeyframeConfig, map_cfg: MapConfig, frontend: FrontEnd, kmap: KeyframeMap,
                 points: MapPointCounter, stats: PipelineStats, spill_dir: str | Path | None = None):
        self.rule = rule
        self.spill_after_mb = map_cfg.spill_after_mb
        self.frontend = frontend
        self.map = kmap
        self.points = points
        self.stats = stats
        self._held_bytes = 0  # map-only images in memory
        self._spill_dir = map_cfg.spill_dir or spill_dir
        self._spill: SpillStore | None = None

    @property
    def spilled_entries(self) -> int:
        return self._spill.entries if self._spill is not None else 0

    @property
    def spill_refused(self) -> int:
        """Entries held in memory because the spill file's disk was full (`SpillStore.refused`)."""
        return self._spill.refused if self._spill is not None else 0

    def close(self) -> None:
        """Delete the spill file, once nothing reads the map any more (after the outputs)."""
        if self._spill is not None:
            self._spill.close()

    def maybe_add(self, frame: Frame, prediction, track: Track, reference: int, T_WC: np.ndarray) -> None:
        """Keep ``frame`` (tracked as ``track`` against keyframe ``reference``, at world pose ``T_WC``) as a map-only
        entry when it densifies the map; it never touches the estimator."""
        rule = self.rule
        if len(self.map.map_only) >= rule.map_only_max:
            return
        if self.map.map_only and frame.index - self.map.map_only[-1].frame_index < rule.map_only_min_gap:
            return
        if not self.frontend.wants_map_only(track) or self._is_redundant(frame, T_WC):
            return
        pointmap = self.frontend.map_only_pointmap(frame, prediction)
        self.points.add(pointmap)
        self.map.map_only.append(MapOnlyKeyframe(reference, track.T_kf.copy(), frame.index, frame.timestamp,
                                                 frame.K.copy(), self._held(EntryImage.of(pointmap))))

    def _is_redundant(self, frame: Frame, T_WC: np.ndarray) -> bool:
        """Whether an entry kept before sees more than ``keyframes.map_only_seen`` of the frame's points (counted)."""
        seen = self.rule.map_only_seen
        if seen >= 1.0 or not self.map.map_only:
            return False
        poses = np.stack([m.T_WC(self.map) for m in self.map.map_only])
        if not (seen_by(frame.depth, frame.K, T_WC, poses) > seen).any():
            return False
        self.stats.map_only_redundant += 1
        return True

    def _held(self, image: EntryImage) -> EntryImage:
        """``image`` in memory, or in the spill file once the memory's share is used up."""
        limit = self.spill_after_mb
        if limit is None or self._held_bytes + image.nbytes <= limit * MIB:
            self._held_bytes += image.nbytes
            return image
        if self._spill is None:
            self._spill = SpillStore(self._spill_dir)
        return self._spill.spill(image)
