"""The SLAM pipeline: ``step(frame)`` follows the paper's Fig. 2.

    predict  → the front end's prediction for the frame (a two-view pass, or the sensor depth pyramid)
    scale    → the scale site (paper Eq. 1; identity for the sensor front end, whose depth is metric)
    track    → frame → current keyframe (Sim(3) from matched pointmaps, or ICP for the sensor)
    decide   → does the frame become a keyframe? (ω_k, or the ICP overlap)
    map      → add the keyframe, or fuse the pass into the current one
    backend  → on a new keyframe: consecutive and loop edges, the global solve (`pow3rmap.backend`);
               on a lost frame: relocalisation against the keyframe database

One process; the backend may run its solves on one background thread (``backend.mode: thread``).
The pipeline holds no global state and is driven by `run` or by a caller feeding frames one at a time.

Every frame's pose is stored relative to a keyframe (`StepResult.reference`, ``T_ref``), so backend
corrections and loop closures move all frames: `Pipeline.poses` recomposes them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np
import torch

from .backend.backend import Backend
from .config import Config
from .frames import Frame
from .mapping.keyframes import Keyframe, KeyframeMap, MapOnlyKeyframe
from .models import Predictor, make_predictor
from .retrieval import make_retrieval
from .timing import StageTimer
from .tracking.frontends import make_frontend
from .tracking.hybrid import HybridIcp

log = logging.getLogger(__name__)

# Tracking status of a processed frame.
INIT = "init"  # the first keyframe, at the origin
TRACKED = "tracked"
LOST = "lost"  # tracking failed; the pose is the motion prior's prediction
RELOCALISED = "relocalised"  # lost, then placed against the map by retrieval; a new keyframe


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
    """

    index: int
    timestamp: float
    T_WC: np.ndarray
    status: str
    keyframe: bool
    inlier_fraction: float = float("nan")
    reason: str = ""
    reference: int = 0
    T_ref: np.ndarray = field(default_factory=lambda: np.eye(4))
    tracked_against: int = -1
    T_tracked: np.ndarray = field(default_factory=lambda: np.eye(4))
    by_icp: bool = False  # a hybrid-mode ICP frame

    def pose_relative_to(self, keyframe: int) -> np.ndarray | None:
        """The pose relative to ``keyframe`` from tracking alone (no backend correction), or None."""
        if self.reference == keyframe:
            return self.T_ref
        if self.tracked_against == keyframe:
            return self.T_tracked
        return None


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
        self.relocalisations = 0
        self.map_points = 0  # keyframe and map-only pixels above map.conf_threshold (before voxel down-sampling)
        self._T_kf_prev = np.eye(4)  # previous frame relative to the current keyframe
        self._consecutive_lost = 0
        needs_retrieval = cfg.retrieval.enabled and (cfg.backend.enabled or cfg.reloc.enabled)
        self.retrieval = make_retrieval(cfg.retrieval, self.predictor, device) if needs_retrieval else None
        self.backend = (Backend(cfg, self.frontend, self.map, self.retrieval, device)
                        if cfg.backend.enabled else None)
        self.hybrid = HybridIcp(cfg.hybrid, device) if cfg.hybrid.enabled else None
        self.hybrid_counts = {"icp_frames": 0, "icp_fallbacks": 0, "network_frames": 0}

    # -- the paper's Fig. 2, one frame ---------------------------------------------------------

    def step(self, frame: Frame) -> StepResult:
        """Process one frame and return its pose and status."""
        if not self.map:
            self._add_keyframe(frame, np.eye(4))
            return self._record(StepResult(frame.index, frame.timestamp, np.eye(4), INIT, True))
        keyframe = self.map.latest
        reference = len(self.map) - 1
        if self.hybrid is not None:
            if self.hybrid.due(len(self.results)):
                result = self._icp_frame(frame, keyframe, reference)
                if result is not None:
                    return result
            self.hybrid_counts["network_frames"] += 1
        with self.timer("predict"):
            prediction = self.frontend.predict(frame, keyframe)
        with self.timer("scale"):
            prediction = self.frontend.scale(prediction, frame)
        with self.timer("track"):
            track = self._track(prediction, keyframe)
        if not track.ok:
            return self._record(self._lost(frame, keyframe, track.reason, track.score, prediction))
        self._consecutive_lost = 0
        T_WC = self._keyframe_pose(reference) @ track.T_kf
        with self.timer("decide"):
            new_keyframe = self.frontend.is_new_keyframe(track)
        if new_keyframe:
            self._add_keyframe(frame, T_WC, prediction)
            return self._record(StepResult(frame.index, frame.timestamp, T_WC, TRACKED, True, track.score,
                                           reference=len(self.map) - 1, tracked_against=reference,
                                           T_tracked=track.T_kf.copy()))
        with self.timer("map"):
            self.frontend.update_keyframe(keyframe, track)
            self._T_kf_prev = track.T_kf
            self._maybe_add_map_only(frame, prediction, track)
        return self._record(StepResult(frame.index, frame.timestamp, T_WC, TRACKED, False, track.score,
                                       reference=reference, T_ref=track.T_kf.copy(), tracked_against=reference,
                                       T_tracked=track.T_kf.copy()))

    def run(self, frames: Iterable[Frame], on_step: Callable[[StepResult], None] | None = None) -> list[StepResult]:
        """Feed every frame to `step`; ``on_step`` sees each result (progress bars, viewers)."""
        try:
            for frame in frames:
                res = self.step(frame)
                if on_step is not None:
                    on_step(res)
        finally:
            self.finish()
        return self.results

    def finish(self) -> None:
        """Let a background solve finish (poses are final afterwards). Safe to call more than once."""
        if self.backend is not None:
            self.backend.close()

    def poses(self) -> list[np.ndarray]:
        """(4, 4) float64 T_WC of every processed frame, recomposed from the keyframes' current poses."""
        return [self._keyframe_pose(r.reference) @ r.T_ref for r in self.results]

    def summary(self) -> dict:
        """Backend and relocalisation counters for summary.json."""
        out = {"relocalisations": self.relocalisations}
        out.update(self.frontend.summary())
        if self.hybrid is not None:
            out["hybrid"] = dict(self.hybrid_counts)
        if self.backend is not None:
            out["backend"] = self.backend.summary()
        return out

    # -- helpers --------------------------------------------------------------------------------

    def _icp_frame(self, frame: Frame, keyframe: Keyframe, reference: int) -> StepResult | None:
        """A hybrid ICP frame: tracked without the network, or None (fall back to a pass) when refused."""
        with self.timer("icp"):
            r = self.hybrid.track(frame, keyframe, self._initial_T_kf_f(keyframe))
        if not r.ok:
            self.hybrid_counts["icp_fallbacks"] += 1
            log.debug("frame %d: hybrid ICP refused (%s); network pass instead", frame.index, r.reason)
            return None
        self.hybrid_counts["icp_frames"] += 1
        self._consecutive_lost = 0
        self._T_kf_prev = r.T_target_source
        T_WC = self._keyframe_pose(reference) @ r.T_target_source
        return self._record(StepResult(frame.index, frame.timestamp, T_WC, TRACKED, False, r.inlier_fraction,
                                       reference=reference, T_ref=r.T_target_source.copy(),
                                       tracked_against=reference, T_tracked=r.T_target_source.copy(),
                                       by_icp=True))

    def _track(self, prediction, keyframe: Keyframe):
        """Track from the motion prior; the front end may also try the last frame's pose (ICP converges only
        locally) and check the result by other means (the sensor front end's feature pose)."""
        return self.frontend.track(prediction, keyframe, self._initial_T_kf_f(keyframe), self._T_kf_prev)

    def _confident_points(self, pointmap) -> int:
        """Pixels above the map's confidence threshold (one host read per keyframe, for the progress bar)."""
        return int((pointmap.C > self.cfg.map.conf_threshold).sum())

    def _keyframe_pose(self, k: int) -> np.ndarray:
        if self.backend is not None:
            return self.backend.pose(k)  # under the backend's lock: a solve may be writing poses
        return self.map.keyframes[k].T_WC

    def _initial_T_kf_f(self, keyframe: Keyframe) -> np.ndarray:
        """The tracker's starting pose for the new frame, relative to the keyframe.

        ``previous``: the last frame's relative pose. ``constant_velocity``: that pose moved on by the
        last inter-frame motion, which halves the residual motion to recover on fast rotations. The
        motion is taken from the tracker's relative poses alone, never from world poses the backend may
        have corrected in between (a correction is no motion, and feeding it to ICP as one derails it).
        """
        if self.cfg.tracking.init == "previous" or len(self.results) < 2:
            return self._T_kf_prev
        r2, r1 = self.results[-2], self.results[-1]
        if r1.status not in (INIT, TRACKED) or r2.status not in (INIT, TRACKED):
            return self._T_kf_prev  # a lost or relocalised frame: the last motion is not a velocity
        base = r1.tracked_against if r1.tracked_against >= 0 else r1.reference
        A, B = r2.pose_relative_to(base), r1.pose_relative_to(base)
        if A is None or B is None:
            return self._T_kf_prev
        predicted = B @ np.linalg.inv(A) @ B  # relative to ``base``
        current = len(self.map) - 1
        if base == current:
            return predicted
        if r1.reference == current:  # r1 became the current keyframe, tracked against ``base``
            return np.linalg.inv(r1.T_tracked) @ predicted
        return self._T_kf_prev

    def _add_keyframe(self, frame: Frame, T_WC: np.ndarray, prediction=None, reloc=None, tracked: bool = True) -> None:
        """Make ``frame`` the current keyframe (from its tracking pass, a fresh single-view pass, an accepted
        relocalisation, or a guess after a loss: ``tracked`` False) and hand it to the backend."""
        with self.timer("map"):
            pointmap = self.frontend.start_keyframe(frame, prediction, reloc.pointmap if reloc is not None else None)
            k = self.map.add(Keyframe(frame.index, frame.timestamp, T_WC.copy(), frame.K.copy(), pointmap, frame,
                                      self.frontend.keyframe_features()))
            self.map_points += self._confident_points(pointmap)
        self._T_kf_prev = np.eye(4)
        if self.backend is not None:
            with self.timer("backend"):
                self.backend.add_keyframe(k, reloc, tracked)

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
            self.map_points += self._confident_points(pointmap)

    def _lost(self, frame: Frame, keyframe: Keyframe, reason: str, score: float, prediction=None) -> StepResult:
        """A lost frame: relocalised (a new keyframe built from its ``prediction``: the sensor front end's
        pyramid and SIFT are reused), re-anchored after too many in a row, or kept at the last tracked pose."""
        self.lost_frames += 1
        self._consecutive_lost += 1
        self.frontend.on_lost()
        reference = len(self.map) - 1
        T_ref = self._T_kf_prev.copy()
        T_WC = self._keyframe_pose(reference) @ T_ref  # no better guess: stay at the last tracked pose
        if self.lost_frames == 1 or self.lost_frames % 50 == 0:
            log.warning("frame %d: tracking lost (%s); %d lost so far", frame.index, reason, self.lost_frames)
        if self.backend is not None:
            with self.timer("reloc"):
                reloc = self.backend.relocalise(frame, self.frontend.frame_features(prediction))
            if reloc is not None:
                # Continue from the relocalised pose, not the stale pre-loss one (docs/design.md §Known upstream bugs).
                self.relocalisations += 1
                log.info("frame %d: relocalised against keyframe %d", frame.index, reloc.edges[0].i)
                self._add_keyframe(frame, reloc.T_WC, prediction, reloc=reloc)
                self._consecutive_lost = 0
                return StepResult(frame.index, frame.timestamp, reloc.T_WC, RELOCALISED, True, score, reason,
                                  reference=len(self.map) - 1)
        reinit = self._consecutive_lost >= self.cfg.keyframes.reinit_after_lost
        if reinit:
            # Re-anchor tracking on this frame so that the run continues (drift is accepted).
            log.warning("frame %d: %d frames lost in a row, new keyframe at the last pose",
                        frame.index, self._consecutive_lost)
            self._add_keyframe(frame, T_WC, tracked=False)
            self._consecutive_lost = 0
            return StepResult(frame.index, frame.timestamp, T_WC, LOST, True, score, reason,
                              reference=len(self.map) - 1)
        return StepResult(frame.index, frame.timestamp, T_WC, LOST, False, score, reason,
                          reference=reference, T_ref=T_ref)

    def _record(self, res: StepResult) -> StepResult:
        self.results.append(res)
        return res
