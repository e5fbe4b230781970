"""Revisits reuse the map (`Revisits`, a policy `pow3rmap.pipeline.Pipeline` calls where a keyframe is due;
docs/map.md §Long sessions).

A camera that walks the same rooms again should track against the keyframes already there, not add new ones:
the map then grows with the area covered, not with the minutes recorded, and a revisit corrects the drift
accumulated since (ORB-SLAM3 tracks against its local map and culls redundant keyframes for the same reason).

- *Keyframes.* Where the keyframe rule asks for a new keyframe, the existing keyframes whose views hold most of
  the frame's points at its tracked pose (`view_overlap`, no depth test) are tried first, the best
  ``keyframes.revisit_candidates`` of them: the frame is tracked against each, and the first that keeps
  ``keyframes.revisit_overlap`` of it (ICP overlap, verified) becomes the current keyframe instead. The backend
  gets an edge between the keyframe the frame was tracked against and the one reused, measured by the two
  tracks of the same frame (`Revisit`); it solves only when the current poses do not already explain it.
- *Map-only entries* that an earlier one already sees are not kept either (`map_entries`).

Only the sensor front end reuses keyframes (``reuses_keyframes``): a two-view front end would pay a network pass
per candidate and its keyframes carry fused passes; ``keyframes.revisit: reuse`` with one is a `ConfigError`.
"""

from __future__ import annotations

import numpy as np

from ..config import KeyframeConfig
from ..errors import ConfigError
from ..frames import Frame
from ..geometry.pose_agreement import most_seen, seen_by
from ..mapping.keyframes import KeyframeMap
from ..timing import StageTimer
from ..tracking.protocols import FrontEnd
from ..types import Track
from .map_stage import KeyframePoses
from .results import Revisit
from .state import PipelineStats, TrackingState


def revisits_enabled(rule: KeyframeConfig, frontend: FrontEnd) -> bool:
    """``keyframes.revisit`` (in ``rule``) resolved for this front end (auto: where the front end reuses keyframes)."""
    mode = rule.revisit
    able = bool(getattr(frontend, "reuses_keyframes", False))
    if mode == "reuse" and not able:
        raise ConfigError("keyframes.revisit: reuse needs the sensor front end (two-view front ends do not reuse "
                          "keyframes yet); use auto or never")
    return able and mode != "never"


class Revisits:
    """The pipeline's reuse of its keyframes, where the keyframe rule asks for a new one. ``rule``: ``keyframes``
    (``revisit``, ``revisit_candidates``, ``revisit_overlap``); the others are the loop's own objects. Raises
    `ConfigError` when ``keyframes.revisit: reuse`` is asked of a front end that cannot reuse keyframes."""

    def __init__(self, rule: KeyframeConfig, frontend: FrontEnd, kmap: KeyframeMap, poses: KeyframePoses,
                 state: TrackingState, stats: PipelineStats, timer: StageTimer):
        self.rule = rule
        self.frontend = frontend
        self.map = kmap
        self.poses = poses
        self.state = state
        self.stats = stats
        self.timer = timer
        self.enabled = revisits_enabled(rule, frontend)

    def attempt(self, frame: Frame, prediction, track: Track, reference: int) -> tuple[Revisit, Track] | None:
        """Where keyframe ``reference`` would hand over to a new keyframe: an existing keyframe the frame (tracked
        as ``track`` against ``reference``) is tracked against instead, which becomes the current keyframe
        (``state.current``); the `Revisit` and the frame's track against it, or None."""
        if not self.enabled or len(self.map) < 2:
            return None
        rule = self.rule
        with self.timer("revisit"):
            T_WC = self.poses.pose(reference) @ track.T_kf
            for c in self._overlapping_keyframes(frame, T_WC, exclude=reference)[:rule.revisit_candidates]:
                T_init = np.linalg.inv(self.poses.pose(c)) @ T_WC
                again = self.frontend.track(prediction, self.map.keyframes[c], T_init, T_init)
                if again.ok and again.verified and again.score >= rule.revisit_overlap:
                    self.stats.revisits += 1
                    self.state.current = c
                    self.frontend.reuse_keyframe(self.map.keyframes[c])
                    return Revisit(reference, c, track.T_kf @ np.linalg.inv(again.T_kf)), again
        return None

    def _overlapping_keyframes(self, frame: Frame, T_WC: np.ndarray, exclude: int) -> list[int]:
        """Keyframes other than ``exclude`` whose views hold at least ``keyframes.revisit_overlap`` of the frame's
        points at world pose ``T_WC`` (at the current poses), most overlapping first."""
        ids = [k for k in range(len(self.map)) if k != exclude]
        overlap = seen_by(frame.depth, frame.K, T_WC, np.stack([self.poses.pose(k) for k in ids]))
        return [ids[i] for i in most_seen(overlap, self.rule.revisit_overlap)]
