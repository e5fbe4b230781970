"""What the pipeline reports per frame (`StepResult`, `FrameOutcome`), what its stages hand the backend
(`AddedKeyframe`, `Revisit`) and what a stage decided for one frame (`Placed`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..frames import Frame
from ..mapping.keyframes import Keyframe
from .status import FrameStatus

if TYPE_CHECKING:  # annotations only: the pipeline's modules need no backend to import
    from ..backend.backend import Relocalisation


@dataclass(frozen=True)
class StepResult:
    """What `Pipeline.step` reports for one frame.

    Attributes:
        index: the frame's index in its sequence.
        timestamp: seconds.
        T_WC: (4, 4) float64 camera-to-world pose when the frame was processed (world = first keyframe's
            camera); later backend corrections are in `Pipeline.poses`.
        status: ``init``, ``tracked``, ``lost`` or ``relocalised``.
        keyframe: True when the frame became a keyframe.
        inlier_fraction: tracking overlap with the keyframe (0..1; nan for the first frame).
        reason: why tracking was lost ('' otherwise).
        reference: index of the keyframe the pose is relative to.
        T_ref: (4, 4) float64 Sim(3) pose relative to that keyframe (T_WC = T_WC[reference] · T_ref).
        tracked_against: the keyframe the frame was tracked against (−1: not tracked).
        T_tracked: (4, 4) the tracker's pose relative to it (differs from T_ref for new keyframes).
        by_icp: True for a hybrid-mode frame tracked by ICP instead of a network pass.
        verified: False when the tracker could not verify the pose (e.g. geometry that constrains it only
            partly and no feature support); such a frame is marked ``unverified`` (`Pipeline.frame_marks`).
    """

    index: int
    timestamp: float
    T_WC: np.ndarray
    status: FrameStatus
    keyframe: bool
    inlier_fraction: float = float("nan")
    reason: str = ""
    reference: int = 0
    T_ref: np.ndarray = field(default_factory=lambda: np.eye(4))
    tracked_against: int = -1
    T_tracked: np.ndarray = field(default_factory=lambda: np.eye(4))
    by_icp: bool = False  # a hybrid-mode ICP frame
    verified: bool = True  # the tracker verified the pose

    def pose_relative_to(self, keyframe: int) -> np.ndarray | None:
        """The pose relative to ``keyframe`` from tracking alone (no backend correction), or None."""
        if self.reference == keyframe:
            return self.T_ref
        if self.tracked_against == keyframe:
            return self.T_tracked
        return None


def tracked_result(frame: Frame, T_WC: np.ndarray, score: float, reference: int, T_kf: np.ndarray,
                   by_icp: bool = False, verified: bool = True) -> StepResult:
    """The result of a frame tracked against keyframe ``reference`` (``T_kf``: (4, 4) its pose relative to it)
    that did not become a keyframe."""
    return StepResult(frame.index, frame.timestamp, T_WC, FrameStatus.TRACKED, False, score, reference=reference,
                      T_ref=T_kf.copy(), tracked_against=reference, T_tracked=T_kf.copy(), by_icp=by_icp,
                      verified=verified)


@dataclass(frozen=True)
class FrameOutcome:
    """What `Pipeline.run` reports for each frame of its source, processed or passed over.

    Attributes:
        position: the frame's position in the source.
        status: the step's status, or ``skipped`` / ``no ground truth`` for a frame not processed.
        result: the `StepResult` (None when not processed).
        frame: the frame as read (None when not processed).
        new_keyframe: the keyframe this frame started, or None.
    """

    position: int
    status: FrameStatus
    result: StepResult | None = None
    frame: Frame | None = None
    new_keyframe: Keyframe | None = None


@dataclass(frozen=True)
class AddedKeyframe:
    """A keyframe the front-end stages added to the map, for `Backend.add_keyframe` to connect.

    Attributes:
        keyframe: its index in the map.
        reloc: the accepted relocalisation it was built from (its edges join it to the map), or None.
        tracked: False for a keyframe started at a guessed pose after tracking was lost (it gets no
            consecutive edge).
        parent: the keyframe it was tracked against, which its consecutive edge joins (None: the one before it;
            after a revisit it is the reused keyframe).
    """

    keyframe: int
    reloc: Relocalisation | None = None
    tracked: bool = True
    parent: int | None = None


@dataclass(frozen=True)
class Revisit:
    """A frame that made keyframe ``reused`` current again instead of making a new keyframe.

    Attributes:
        tracked_against: the keyframe it was tracked against first (the current one until then).
        reused: the existing keyframe it was then tracked against.
        T_tracked_reused: (4, 4) float64 the reused keyframe's camera in the first one's, from the frame's two
            tracks (T_tracked_frame · T_reused_frame⁻¹): the backend's measured relative pose for their edge.
    """

    tracked_against: int
    reused: int
    T_tracked_reused: np.ndarray


@dataclass(frozen=True)
class Placed:
    """What a stage of `Pipeline.step` decided for one frame.

    Attributes:
        result: the frame's result (appended to `Pipeline.results`).
        connect: what the backend connects: the keyframe the frame made (`Backend.add_keyframe`), the keyframe
            it made current again (`Backend.add_revisit`), or None.
        retracked: (position in `Pipeline.results`, new result) for earlier lost frames tracked again after a
            relocalisation; they replace the old results.
    """

    result: StepResult
    connect: AddedKeyframe | Revisit | None = None
    retracked: tuple[tuple[int, StepResult], ...] = ()
