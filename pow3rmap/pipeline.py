"""The SLAM pipeline: ``step(frame)`` follows the paper's Fig. 2.

    predict  → the front end's prediction for the frame (a two-view pass, or the sensor depth pyramid)
    scale    → the scale site (paper Eq. 1; identity for the sensor front end, whose depth is metric)
    track    → frame → current keyframe (Sim(3) from matched pointmaps, or ICP for the sensor)
    decide   → does the frame become a keyframe? (ω_k, or the ICP overlap)
    map      → add the keyframe, or fuse the pass into the current one (the backend joins here later)

One process, one thread of control; the pipeline holds no global state and is driven by `run` or by
a caller feeding frames one at a time.
"""

from __future__ import annotations

import logging
import time
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Callable, Iterable, Iterator

import numpy as np
import torch

from .config import Config
from .frames import Frame
from .mapping.keyframes import Keyframe, KeyframeMap, MapOnlyKeyframe
from .models import Predictor, make_predictor
from .tracking.frontends import make_frontend

log = logging.getLogger(__name__)

# Tracking status of a processed frame.
INIT = "init"  # the first keyframe, at the origin
TRACKED = "tracked"
LOST = "lost"  # tracking failed; the pose is the motion prior's prediction


@dataclass(frozen=True)
class StepResult:
    """What `Pipeline.step` reports for one frame.

    Attributes:
        index: the frame's index in its sequence.
        timestamp: seconds.
        T_WC: (4, 4) float64 camera-to-world pose (world = first keyframe's camera).
        status: ``init``, ``tracked`` or ``lost``.
        keyframe: True when the frame became a keyframe.
        inlier_fraction: tracking overlap with the keyframe (0..1; nan for the first frame).
        reason: why tracking was lost ('' otherwise).
    """

    index: int
    timestamp: float
    T_WC: np.ndarray
    status: str
    keyframe: bool
    inlier_fraction: float = float("nan")
    reason: str = ""


@dataclass
class StageTimer:
    """Accumulates wall-clock milliseconds per named stage."""

    totals_ms: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    counts: dict[str, int] = field(default_factory=lambda: defaultdict(int))

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.totals_ms[stage] += (time.perf_counter() - t0) * 1e3
            self.counts[stage] += 1

    def means_ms(self) -> dict[str, float]:
        return {k: self.totals_ms[k] / self.counts[k] for k in self.totals_ms}


class Pipeline:
    """Pow3R-SLAM's per-frame loop, for any predictor (the front end is chosen by its ``tracking``)."""

    def __init__(self, cfg: Config, device: torch.device, predictor: Predictor | None = None):
        self.cfg = cfg
        self.device = device
        self.predictor = predictor if predictor is not None else make_predictor(cfg, device)
        self.frontend = make_frontend(cfg, device, self.predictor)
        self.map = KeyframeMap()
        self.results: list[StepResult] = []
        self.timer = StageTimer()
        self.lost_frames = 0
        self._T_kf_prev = np.eye(4)  # previous frame relative to the current keyframe
        self._consecutive_lost = 0

    # -- the paper's Fig. 2, one frame ---------------------------------------------------------

    def step(self, frame: Frame) -> StepResult:
        """Process one frame and return its pose and status."""
        if not self.map:
            with self.timer("map"):
                self._add_keyframe(frame, np.eye(4))
            return self._record(StepResult(frame.index, frame.timestamp, np.eye(4), INIT, True))
        keyframe = self.map.latest
        with self.timer("predict"):
            prediction = self.frontend.predict(frame, keyframe)
        with self.timer("scale"):
            prediction = self.frontend.scale(prediction, frame)
        with self.timer("track"):
            track = self.frontend.track(prediction, keyframe, self._initial_T_kf_f(keyframe))
        if not track.ok:
            return self._record(self._lost(frame, keyframe, track.reason, track.score))
        self._consecutive_lost = 0
        T_WC = keyframe.T_WC @ track.T_kf
        with self.timer("decide"):
            new_keyframe = self.frontend.is_new_keyframe(track)
        with self.timer("map"):
            if new_keyframe:
                self._add_keyframe(frame, T_WC, prediction)
            else:
                self.frontend.update_keyframe(keyframe, track)
                self._T_kf_prev = track.T_kf
                self._maybe_add_map_only(frame, prediction, track)
        return self._record(StepResult(frame.index, frame.timestamp, T_WC, TRACKED, new_keyframe, track.score))

    def run(self, frames: Iterable[Frame], on_step: Callable[[StepResult], None] | None = None) -> list[StepResult]:
        """Feed every frame to `step`; ``on_step`` sees each result (progress bars, viewers)."""
        for frame in frames:
            res = self.step(frame)
            if on_step is not None:
                on_step(res)
        return self.results

    # -- helpers --------------------------------------------------------------------------------

    def _initial_T_kf_f(self, keyframe: Keyframe) -> np.ndarray:
        """The tracker's starting pose for the new frame, relative to the keyframe.

        ``previous``: the last frame's relative pose. ``constant_velocity``: that pose moved on by the
        last inter-frame motion, which halves the residual motion to recover on fast rotations.
        """
        if self.cfg.tracking.init == "previous" or len(self.results) < 2:
            return self._T_kf_prev
        T_prev2, T_prev = self.results[-2].T_WC, self.results[-1].T_WC
        predicted = T_prev @ np.linalg.inv(T_prev2) @ T_prev  # T_WC(f-1) · motion(f-2 → f-1)
        return np.linalg.inv(keyframe.T_WC) @ predicted

    def _add_keyframe(self, frame: Frame, T_WC: np.ndarray, prediction=None) -> None:
        """Make ``frame`` the current keyframe (from its tracking pass, or a fresh single-view pass)."""
        pointmap = self.frontend.start_keyframe(frame, prediction)
        self.map.add(Keyframe(frame.index, frame.timestamp, T_WC.copy(), frame.K.copy(), pointmap, frame))
        self._T_kf_prev = np.eye(4)

    def _maybe_add_map_only(self, frame: Frame, prediction, track) -> None:
        """Keep a map-only keyframe (paper III-F): it densifies the map and never touches the estimator."""
        kf = self.cfg.keyframes
        if len(self.map.map_only) >= kf.map_only_max:
            return
        if self.map.map_only and frame.index - self.map.map_only[-1].frame_index < kf.map_only_min_gap:
            return
        pointmap = self.frontend.map_only_pointmap(frame, prediction, track)
        if pointmap is not None:
            self.map.map_only.append(MapOnlyKeyframe(len(self.map) - 1, track.T_kf.copy(), frame.index,
                                                     frame.timestamp, frame.K.copy(), pointmap))

    def _lost(self, frame: Frame, keyframe: Keyframe, reason: str, score: float) -> StepResult:
        self.lost_frames += 1
        self._consecutive_lost += 1
        self.frontend.on_lost()
        T_WC = keyframe.T_WC @ self._T_kf_prev  # no better guess: stay at the last tracked pose
        if self.lost_frames == 1 or self.lost_frames % 50 == 0:
            log.warning("frame %d: tracking lost (%s); %d lost so far", frame.index, reason, self.lost_frames)
        reinit = self._consecutive_lost >= self.cfg.keyframes.reinit_after_lost
        if reinit:
            # Re-anchor tracking on this frame so that the run continues (drift is accepted).
            log.warning("frame %d: %d frames lost in a row, new keyframe at the last pose",
                        frame.index, self._consecutive_lost)
            with self.timer("map"):
                self._add_keyframe(frame, T_WC)
            self._consecutive_lost = 0
        return StepResult(frame.index, frame.timestamp, T_WC, LOST, reinit, score, reason)

    def _record(self, res: StepResult) -> StepResult:
        self.results.append(res)
        return res
