"""A long session made of a short one: a sequence played forward, then backward, again and again.

A user who maps a flat walks the same rooms for minutes; `PingPong` makes that case from any sequence without
copying a frame: ``round_trips`` times forward, then backward, so position p of ``2 × round_trips × len(seq)``
reads frame i of ``seq`` (forward on even passes, backward on odd ones), renumbered so the run sees one sequence
whose indices and time stamps only increase (frame ``index`` = p, ``timestamp`` = p × the sequence's median frame
interval). Its ground truth is the sequence's,
repeated the same way, so the ATE of a long session is measured against it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import numpy as np

from ...errors import DepthError, ImageReadError
from ...frames import Frame, FrameRead


class PingPong:
    """``round_trips`` plays of ``sequence`` forward and then backward (a `Sequence`, or anything with
    ``__len__``, ``__getitem__`` and ``stamps``): ``passes`` = 2 × round_trips plays in all."""

    live = False  # frames from disk, at the tracker's pace

    def __init__(self, sequence, round_trips: int):
        if round_trips < 1:
            raise ValueError(f"round_trips must be >= 1, got {round_trips}")
        if len(sequence) < 2:
            raise ValueError("a ping-pong needs a sequence of at least 2 frames")
        self.sequence = sequence
        self.passes = 2 * round_trips
        self.path = getattr(sequence, "path", None)
        stamps = np.asarray(getattr(sequence, "stamps", np.arange(len(sequence)) / 30.0), dtype=np.float64)
        steps = np.diff(stamps)
        self.frame_interval = float(np.median(steps[steps > 0])) if (steps > 0).any() else 1.0 / 30.0

    def __len__(self) -> int:
        return self.passes * len(self.sequence)

    def source_position(self, position: int) -> int:
        """The position in the sequence that ``position`` of the ping-pong plays."""
        n = len(self.sequence)
        if not 0 <= position < len(self):
            raise IndexError(f"frame {position} out of range for a ping-pong of {len(self)} frames")
        play, i = divmod(position, n)
        return i if play % 2 == 0 else n - 1 - i

    def __getitem__(self, position: int) -> Frame:
        frame = self.sequence[self.source_position(position)]
        return dataclasses.replace(frame, index=position, timestamp=position * self.frame_interval,
                                   name=f"{frame.name} (pass {position // len(self.sequence) + 1})")

    def reads(self) -> Iterator[FrameRead]:
        """Every position in order; a frame that cannot be read is an item with its error (as `Sequence.reads`)."""
        for position in range(len(self)):
            try:
                yield FrameRead(position, self[position])
            except (ImageReadError, DepthError) as exc:
                yield FrameRead(position, None, exc)

    @property
    def gt_poses(self) -> np.ndarray | None:
        """(N, 4, 4) float64 the sequence's ground truth in play order, or None."""
        gt = getattr(self.sequence, "gt_poses", None)
        if gt is None:
            return None
        return gt[[self.source_position(p) for p in range(len(self))]]

    def close(self) -> None:
        close = getattr(self.sequence, "close", None)
        if close is not None:
            close()
