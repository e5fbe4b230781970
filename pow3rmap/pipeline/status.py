"""A processed frame's tracking status and the marks of poses that are not posed rows, as string Enums.

Each member *is* its word (a ``str``): it compares equal to it, and ``str``, f-strings and ``json.dumps``
give the word, so trajectory.txt, keyframes.txt and summary.json read as they did when these were plain
strings. (``enum.StrEnum`` would do the same, but it needs Python 3.11 and the package supports 3.10.)
"""

from __future__ import annotations

from enum import Enum


class _Word(str, Enum):
    """A str Enum whose members format, print and hash as their value (Enum's default prints ``Class.NAME``)."""

    def __str__(self) -> str:
        return self.value

    def __format__(self, spec: str) -> str:
        return format(self.value, spec)

    def __hash__(self) -> int:
        """Equal to its word, so it hashes like it too (Enum's default hashes the member's name)."""
        return str.__hash__(self)


class FrameStatus(_Word):
    """Tracking status of a frame (`StepResult.status`, `FrameOutcome.status`)."""

    INIT = "init"  # the first keyframe, at the origin
    TRACKED = "tracked"
    LOST = "lost"  # tracking failed; the pose is the motion prior's prediction
    RELOCALISED = "relocalised"  # lost, then placed against the map by retrieval; a new keyframe
    # A frame the skip policy passed over (not in `Pipeline.results`).
    SKIPPED = "skipped"  # unreadable, or too little valid depth
    NO_GT = "no ground truth"  # the predictor needs a ground-truth pose and the frame has none


class FrameMark(_Word):
    """Why a processed frame's pose is not written as a posed row of trajectory.txt (`Pipeline.frame_marks`);
    a posed frame's mark is ``""``."""

    LOST = "lost"  # status LOST: the pose is the last tracked one
    UNVERIFIED = "unverified"  # `StepResult.verified` is False
    DISCONNECTED = "disconnected"  # its keyframe's part of the factor graph is not joined to keyframe 0


# The names the runner (summary.json's counts) and the tests import from `pow3rmap.pipeline`.
INIT, TRACKED, LOST, RELOCALISED = FrameStatus.INIT, FrameStatus.TRACKED, FrameStatus.LOST, FrameStatus.RELOCALISED
SKIPPED, NO_GT = FrameStatus.SKIPPED, FrameStatus.NO_GT
MARK_LOST, MARK_UNVERIFIED, MARK_DISCONNECTED = FrameMark.LOST, FrameMark.UNVERIFIED, FrameMark.DISCONNECTED
FRAME_MARKS = (MARK_LOST, MARK_UNVERIFIED, MARK_DISCONNECTED)  # in order of precedence
