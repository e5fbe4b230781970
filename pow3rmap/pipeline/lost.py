"""Lost frames (`LostFrames`, a policy `pow3rmap.pipeline.Pipeline` calls when tracking fails): relocalisation
against the keyframe database, re-anchoring after too many in a row, and tracking the last lost frames again after
a relocalisation."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from ..backend.backend import Backend
from ..config import KeyframeConfig
from ..frames import Frame
from ..mapping.keyframes import KeyframeMap
from ..timing import StageTimer
from ..tracking.protocols import FrontEnd
from .map_stage import KeyframeMaker, KeyframePoses
from .results import AddedKeyframe, Placed, StepResult, tracked_result
from .state import LostFrame, PipelineStats, TrackingState
from .status import FrameStatus

log = logging.getLogger(__package__)  # the pipeline's logger: log lines name ``pow3rmap.pipeline``


class LostFrames:
    """What the pipeline does with a frame whose tracking failed. ``rule``: ``keyframes`` (``reinit_after_lost``,
    ``min_overlap``); ``backend``: None runs without relocalisation; the others are the loop's own objects."""

    def __init__(self, rule: KeyframeConfig, frontend: FrontEnd, backend: Backend | None, kmap: KeyframeMap,
                 poses: KeyframePoses, keyframes: KeyframeMaker, state: TrackingState, stats: PipelineStats,
                 timer: StageTimer):
        self.rule = rule
        self.frontend = frontend
        self.backend = backend
        self.map = kmap
        self.poses = poses
        self.keyframes = keyframes
        self.state = state
        self.stats = stats
        self.timer = timer

    def frame(self, frame: Frame, position: int, reason: str, score: float, prediction=None, reinit: bool = True,
              strict: bool | None = None) -> Placed:
        """A lost frame (the ``position``-th result): relocalised (a new keyframe built from its ``prediction``:
        the sensor front end's pyramid and SIFT are reused), re-anchored after too many in a row (a keyframe at a
        guessed pose, which the backend gets without a consecutive edge), or kept at the last tracked pose.
        ``reinit`` False neither re-anchors nor gives relocalisation a pose guess (a resumed session's first
        frames); ``strict``: `Backend.relocalise`'s."""
        self.poses.join()  # relocalisation reads the backend's database and poses
        self.stats.lost_frames += 1
        self.state.consecutive_lost += 1
        self.frontend.on_lost()
        reference = self.state.reference(len(self.map))
        T_ref = self.state.T_kf_prev.copy()
        T_WC = self.poses.pose(reference) @ T_ref  # no better guess: stay at the last tracked pose
        if self.stats.lost_frames == 1 or self.stats.lost_frames % 50 == 0:
            log.warning("frame %d: tracking lost (%s); %d lost so far", frame.index, reason, self.stats.lost_frames)
        if self.backend is not None:
            with self.timer("reloc"):
                reloc = self.backend.relocalise(frame, self.frontend.frame_features(prediction), strict,
                                                T_WC_guess=T_WC if reinit else None)
            if reloc is not None:
                # Continue from the relocalised pose, not the stale pre-loss one (docs/design.md §Known upstream bugs).
                self.stats.relocalisations += 1
                log.info("frame %d: relocalised against keyframe %d", frame.index, reloc.edges[0].i)
                k = self.keyframes.add(frame, reloc.T_WC, prediction, reloc=reloc)
                self.state.consecutive_lost = 0
                return Placed(StepResult(frame.index, frame.timestamp, reloc.T_WC, FrameStatus.RELOCALISED, True,
                                           score, reason, reference=k),
                                AddedKeyframe(k, reloc=reloc), self._retrack(k))
        if reinit and self.state.consecutive_lost >= self.rule.reinit_after_lost:
            # Re-anchor tracking on this frame so that the run continues (drift is accepted).
            log.warning("frame %d: %d frames lost in a row, new keyframe at the last pose",
                        frame.index, self.state.consecutive_lost)
            k = self.keyframes.add(frame, T_WC)
            self.state.consecutive_lost = 0
            self.state.lost_recent.clear()
            return Placed(StepResult(frame.index, frame.timestamp, T_WC, FrameStatus.LOST, True, score, reason,
                                       reference=k), AddedKeyframe(k, tracked=False))
        if prediction is not None and not self.frontend.two_view:
            self.state.lost_recent.append(LostFrame(position, frame, prediction))
        return Placed(StepResult(frame.index, frame.timestamp, T_WC, FrameStatus.LOST, False, score, reason,
                                   reference=reference, T_ref=T_ref))

    def _retrack(self, k: int) -> tuple[tuple[int, StepResult], ...]:
        """The frames lost just before a relocalisation, tracked again against the keyframe k it made (they are
        a few frames from it): a frame that ICP now places with the keyframe criterion's overlap, verified, gets
        a result tracked relative to k instead of its stale pre-loss pose. Two-view predictions are passes
        against the old keyframe, so only the sensor front end's pyramids are tracked again."""
        keyframe = self.map.keyframes[k]
        again = []
        for lost in self.state.lost_recent:
            track = self.frontend.track(lost.prediction, keyframe, np.eye(4), np.eye(4))
            if not (track.ok and track.verified and track.score >= self.rule.min_overlap):
                continue
            T_WC = self.poses.pose(k) @ track.T_kf
            again.append((lost.position, dataclasses.replace(tracked_result(lost.frame, T_WC, track.score, k, track.T_kf),
                                                             reason="tracked again after relocalisation")))
            self.stats.lost_frames -= 1
            self.stats.retracked_frames += 1
        self.state.lost_recent.clear()
        return tuple(again)
