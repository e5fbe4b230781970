"""What the pipeline carries from one frame to the next (`TrackingState`) and what it counts (`PipelineStats`).

Both are plain records: the loop and its policies (`lost`, `revisit`, `map_entries`, `map_stage`) are given the
same two objects and read or write their fields, so no part keeps a copy of where tracking stands.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..frames import Frame


@dataclass(frozen=True)
class LostFrame:
    """A lost frame kept for tracking again after a relocalisation (`lost.LostFrames`).

    Attributes:
        position: its index in `Pipeline.results`.
        frame: the frame.
        prediction: the front end's prediction for it (the sensor front end's pyramid and SIFT).
    """

    position: int
    frame: Frame
    prediction: object


@dataclass
class TrackingState:
    """Where tracking stands between frames.

    Attributes:
        current: the keyframe frames are tracked against (−1: the latest, as after `Pipeline.resume_from`).
        T_kf_prev: (4, 4) float64 the previous frame's pose relative to the current keyframe (the motion prior).
        consecutive_lost: frames lost in a row (re-anchoring after ``keyframes.reinit_after_lost``).
        lost_recent: the lost frames since the last tracked one, tracked again against the keyframe a
            relocalisation makes; bounded: a tracked frame or a re-anchoring ends them.
        resume_left: frames of a resumed session that may still try to relocalise against its map.
    """

    current: int = -1
    T_kf_prev: np.ndarray = field(default_factory=lambda: np.eye(4))
    consecutive_lost: int = 0
    lost_recent: list[LostFrame] = field(default_factory=list)
    resume_left: int = 0

    def reference(self, keyframes: int) -> int:
        """The current keyframe of a map of ``keyframes`` keyframes: the one frames are tracked against."""
        return self.current if self.current >= 0 else keyframes - 1


@dataclass
class PipelineStats:
    """The pipeline's counts for summary.json (the backend keeps its own, `BackendStats`).

    Attributes:
        lost_frames: frames whose tracking failed (less those tracked again after a relocalisation).
        relocalisations: lost frames placed against the map by retrieval.
        retracked_frames: lost frames tracked again against the keyframe a relocalisation made.
        skipped_frames: frames the skip policy passed over (unreadable, too little valid depth).
        frames_without_gt: frames a predictor that needs ground truth passed over.
        revisits: keyframes reused instead of new ones.
        map_only_redundant: map-only candidates an earlier entry already saw.
        resumed_keyframes: keyframes loaded from a finished run's map.
        relocalised_at: the frame that placed a resumed session against that map (None: not yet, or none).
    """

    lost_frames: int = 0
    relocalisations: int = 0
    retracked_frames: int = 0
    skipped_frames: int = 0
    frames_without_gt: int = 0
    revisits: int = 0
    map_only_redundant: int = 0
    resumed_keyframes: int = 0
    relocalised_at: int | None = None
