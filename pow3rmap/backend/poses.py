"""The keyframes' world poses as the backend and the pipeline share them: one lock, the resumed keyframes that no
solve moves, and the write-back of a solve.

The poses live in the keyframes themselves (`mapping.keyframes.Keyframe.T_WC`); this store is the one way to read
them while a solve may be writing them (``backend.mode: thread``), and the one place that writes a solve's result.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence

import numpy as np

from ..mapping.keyframes import Keyframe, KeyframeMap


class PoseStore:
    """T_WC (4, 4) float64 of every keyframe of ``keyframes``, read and written under one lock."""

    def __init__(self, keyframes: KeyframeMap):
        self.map = keyframes
        self.lock = threading.Lock()  # written by the solve (maybe on the worker thread), read by the front end
        self.frozen = 0  # keyframes below this index came from a resumed map: no solve moves them

    def pose(self, k: int) -> np.ndarray:
        """Keyframe k's current T_WC, a copy."""
        with self.lock:
            return self.map.keyframes[k].T_WC.copy()

    def current(self, kf: Keyframe) -> np.ndarray:
        """``kf``'s current T_WC, a copy (a map keyframe, or a probe posed by the caller)."""
        with self.lock:
            return kf.T_WC.copy()

    def stack(self, keyframes: Sequence[Keyframe]) -> np.ndarray:
        """(n, 4, 4) the current T_WC of ``keyframes`` (map keyframes, or probes posed by the caller), one read."""
        with self.lock:
            return np.stack([kf.T_WC for kf in keyframes])

    def relative(self, a: Keyframe, b: Keyframe) -> np.ndarray:
        """(4, 4) T_ab = T_WCa⁻¹ · T_WCb at the current poses (b's camera in a's)."""
        with self.lock:
            return np.linalg.inv(a.T_WC) @ b.T_WC

    def freeze_below(self, k: int) -> None:
        """Keyframes below k are held where they are (a resumed map's): solves leave them alone."""
        self.frozen = max(self.frozen, k)

    def write(self, new: np.ndarray, local: dict[int, int], free: set[int], N: int) -> None:
        """A solve's poses ``new`` (n, 4, 4), rows ``local`` (keyframe → row), into the ``free`` keyframes. The
        keyframes added while it ran (index ≥ N) move with the last solved keyframe, the one they were tracked
        from, so their relative poses stay as tracked."""
        with self.lock:
            keyframes = self.map.keyframes
            last = N - 1
            old_last = keyframes[last].T_WC.copy()
            for k, r in local.items():
                if k in free:
                    keyframes[k].T_WC = new[r]
            correction = keyframes[last].T_WC @ np.linalg.inv(old_last)
            for kf in keyframes[N:]:
                kf.T_WC = correction @ kf.T_WC
