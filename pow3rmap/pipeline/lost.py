"""Lost frames (`LostFrames`, a part of `pow3rmap.pipeline.Pipeline`): relocalisation against the keyframe
database, re-anchoring after too many in a row, and tracking the last lost frames again after a relocalisation."""

from __future__ import annotations

import dataclasses
import logging
from typing import TYPE_CHECKING

import numpy as np

from ..backend.backend import Backend
from ..config import Config
from ..frames import Frame
from ..mapping.keyframes import KeyframeMap
from ..timing import StageTimer
from ..tracking.protocols import FrontEnd
from .results import AddedKeyframe, StepResult, tracked_result
from .status import FrameStatus

log = logging.getLogger(__package__)  # the pipeline's logger: log lines name ``pow3rmap.pipeline``


class LostFrames:
    """The pipeline's handling of frames whose tracking failed (a base class of `Pipeline`, which sets the
    attributes below in its ``__init__`` and defines the two methods declared last)."""

    cfg: Config
    frontend: FrontEnd
    backend: Backend | None
    map: KeyframeMap
    results: list[StepResult]
    timer: StageTimer
    lost_frames: int
    relocalisations: int
    retracked_frames: int
    _consecutive_lost: int
    _lost_recent: list[tuple[int, Frame, object]]  # (result position, frame, prediction) since the last tracked one
    _T_kf_prev: np.ndarray

    if TYPE_CHECKING:  # defined by `Pipeline`; declared here, as `backend.state.BackendState` declares its parts'
        def _add_keyframe(self, frame: Frame, T_WC: np.ndarray, prediction=None, reloc=None) -> int: ...
        def _keyframe_pose(self, k: int) -> np.ndarray: ...
        def _join_backend(self) -> None: ...
        @property
        def _reference(self) -> int: ...  # revisit.Revisits

    def _lost(self, frame: Frame, reason: str, score: float, prediction=None, reinit: bool = True,
              strict: bool | None = None) -> tuple[StepResult, AddedKeyframe | None]:
        """A lost frame: relocalised (a new keyframe built from its ``prediction``: the sensor front end's
        pyramid and SIFT are reused), re-anchored after too many in a row (a keyframe at a guessed pose, which
        the backend gets without a consecutive edge), or kept at the last tracked pose."""
        self._join_backend()  # relocalisation reads the backend's database and poses
        self.lost_frames += 1
        self._consecutive_lost += 1
        self.frontend.on_lost()
        reference = self._reference
        T_ref = self._T_kf_prev.copy()
        T_WC = self._keyframe_pose(reference) @ T_ref  # no better guess: stay at the last tracked pose
        if self.lost_frames == 1 or self.lost_frames % 50 == 0:
            log.warning("frame %d: tracking lost (%s); %d lost so far", frame.index, reason, self.lost_frames)
        if self.backend is not None:
            with self.timer("reloc"):
                reloc = self.backend.relocalise(frame, self.frontend.frame_features(prediction), strict,
                                                T_WC_guess=T_WC if reinit else None)
            if reloc is not None:
                # Continue from the relocalised pose, not the stale pre-loss one (docs/design.md §Known upstream bugs).
                self.relocalisations += 1
                log.info("frame %d: relocalised against keyframe %d", frame.index, reloc.edges[0].i)
                k = self._add_keyframe(frame, reloc.T_WC, prediction, reloc=reloc)
                self._consecutive_lost = 0
                self._retrack_lost(k)
                return (StepResult(frame.index, frame.timestamp, reloc.T_WC, FrameStatus.RELOCALISED, True, score,
                                   reason, reference=k), AddedKeyframe(k, reloc=reloc))
        if reinit and self._consecutive_lost >= self.cfg.keyframes.reinit_after_lost:
            # Re-anchor tracking on this frame so that the run continues (drift is accepted).
            log.warning("frame %d: %d frames lost in a row, new keyframe at the last pose",
                        frame.index, self._consecutive_lost)
            k = self._add_keyframe(frame, T_WC)
            self._consecutive_lost = 0
            self._lost_recent.clear()
            return (StepResult(frame.index, frame.timestamp, T_WC, FrameStatus.LOST, True, score, reason, reference=k),
                    AddedKeyframe(k, tracked=False))
        if prediction is not None and not self.frontend.two_view:
            self._lost_recent.append((len(self.results), frame, prediction))
        return (StepResult(frame.index, frame.timestamp, T_WC, FrameStatus.LOST, False, score, reason, reference=reference,
                           T_ref=T_ref), None)

    def _retrack_lost(self, k: int) -> None:
        """Track the frames lost just before a relocalisation again, against the keyframe k it made (they are
        a few frames from it): a frame that ICP now places with the keyframe criterion's overlap, verified, is
        written as tracked relative to k instead of at its stale pre-loss pose. Two-view predictions are passes
        against the old keyframe, so only the sensor front end's pyramids are tracked again."""
        keyframe = self.map.keyframes[k]
        for position, frame, prediction in self._lost_recent:
            track = self.frontend.track(prediction, keyframe, np.eye(4), np.eye(4))
            if not (track.ok and track.verified and track.score >= self.cfg.keyframes.min_overlap):
                continue
            T_WC = self._keyframe_pose(k) @ track.T_kf
            self.results[position] = dataclasses.replace(
                tracked_result(frame, T_WC, track.score, k, track.T_kf), reason="tracked again after relocalisation")
            self.lost_frames -= 1
            self.retracked_frames += 1
        self._lost_recent.clear()
