"""The marks of frames and keyframes whose poses are not posed rows (`Pipeline.frame_marks`, `keyframe_marks`)."""

from __future__ import annotations

from ..backend.graph import FactorGraph
from .results import StepResult
from .status import FrameMark, FrameStatus


def frame_mark(result: StepResult, joined: set[int] | None) -> FrameMark | str:
    """`Pipeline.frame_marks`'s word for one result (``""``: posed); ``joined``: the keyframes joined to
    keyframe 0 (None: all)."""
    if result.status == FrameStatus.LOST:
        return FrameMark.LOST
    if not result.verified:
        return FrameMark.UNVERIFIED
    if joined is not None and result.reference not in joined:
        return FrameMark.DISCONNECTED
    return ""


def joined_keyframes(graph: FactorGraph, n: int, resumed: int) -> set[int]:
    """Keyframes 0..n-1 joined to keyframe 0 by a path of the ``graph``'s edges, or to one of the ``resumed``
    keyframes of a resumed map, which hold their first session's poses."""
    roots = graph.parts(range(n))  # the root: the part's lowest keyframe
    return {k for k, root in roots.items() if root < max(1, resumed)}
