"""The map's side of the loop, which the pipeline's policies share: the keyframes' current poses
(`KeyframePoses`) and making a frame the current keyframe (`KeyframeMaker`)."""

from __future__ import annotations

import numpy as np

from ..backend.backend import Backend
from ..frames import Frame
from ..mapping.keyframes import Keyframe, KeyframeMap
from ..timing import StageTimer
from ..tracking.protocols import FrontEnd
from .map_points import MapPointCounter
from .state import TrackingState


class KeyframePoses:
    """The keyframes' current world poses: the backend's (which its solves move) when there is one, else the
    map's own, and the points at which the loop waits for the backend's work to land."""

    def __init__(self, kmap: KeyframeMap, backend: Backend | None, timer: StageTimer):
        self.map = kmap
        self.backend = backend
        self.timer = timer

    def pose(self, k: int) -> np.ndarray:
        """(4, 4) float64 T_WC of keyframe ``k``."""
        if self.backend is not None:
            return self.backend.pose(k)  # under the backend's lock: a solve may be writing poses
        return self.map.keyframes[k].T_WC

    def join(self) -> None:
        """Deferred mode: wait for the last keyframe's backend work and write its poses (`backend.deferred`); the
        pipeline joins only where it calls this, so the outputs do not depend on the scheduler."""
        if self.backend is not None:
            with self.timer("join"):
                self.backend.join()


class KeyframeMaker:
    """Makes a frame the current keyframe: its pointmap from the front end, into the map, counted, and tracking
    restarted from it (``state.current`` and ``state.T_kf_prev``)."""

    def __init__(self, frontend: FrontEnd, kmap: KeyframeMap, points: MapPointCounter, state: TrackingState,
                 timer: StageTimer):
        self.frontend = frontend
        self.map = kmap
        self.points = points
        self.state = state
        self.timer = timer

    def add(self, frame: Frame, T_WC: np.ndarray, prediction=None, reloc=None) -> int:
        """Make ``frame`` (at (4, 4) world pose ``T_WC``) the current keyframe, from its tracking ``prediction``, a
        fresh single-view pass (None), or an accepted relocalisation ``reloc``; its index, which the caller hands
        to the backend."""
        with self.timer("map"):
            pointmap = self.frontend.start_keyframe(frame, prediction, reloc.pointmap if reloc is not None else None)
            k = self.state.current = self.map.add(Keyframe(frame.index, frame.timestamp, T_WC.copy(), frame.K.copy(),
                                                           pointmap, frame, self.frontend.keyframe_features()))
            self.points.add(pointmap)
        self.state.T_kf_prev = np.eye(4)
        return k
