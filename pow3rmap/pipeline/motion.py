"""The motion prior: where tracking starts the new frame, relative to the current keyframe."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .results import StepResult
from .status import FrameStatus

_STEADY = (FrameStatus.INIT, FrameStatus.TRACKED)


def motion_prior(init: str, results: Sequence[StepResult], T_kf_prev: np.ndarray, current: int) -> np.ndarray:
    """(4, 4) the tracker's starting pose for the new frame, relative to keyframe ``current``.

    ``init`` (``tracking.init``) ``previous``: ``T_kf_prev``, the last frame's relative pose.
    ``constant_velocity``: that pose moved on by the last inter-frame motion of ``results``, which halves
    the residual motion to recover on fast rotations. The motion is taken from the tracker's relative poses
    alone, never from world poses the backend may have corrected in between (a correction is no motion, and
    feeding it to ICP as one derails it).
    """
    if init == "previous" or len(results) < 2:
        return T_kf_prev
    r2, r1 = results[-2], results[-1]
    if r1.status not in _STEADY or r2.status not in _STEADY:
        return T_kf_prev  # a lost or relocalised frame: the last motion is not a velocity
    base = r1.tracked_against if r1.tracked_against >= 0 else r1.reference
    A, B = r2.pose_relative_to(base), r1.pose_relative_to(base)
    if A is None or B is None:
        return T_kf_prev
    predicted = B @ np.linalg.inv(A) @ B  # relative to ``base``
    if base == current:
        return predicted
    if r1.reference == current:  # r1 became the current keyframe, tracked against ``base``
        return np.linalg.inv(r1.T_tracked) @ predicted
    return T_kf_prev
