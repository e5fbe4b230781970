"""The SLAM pipeline's per-frame loop, `Pipeline` (the package docstring, `pow3rmap.pipeline`, walks through
Fig. 2 and its stages)."""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Callable, Protocol

import numpy as np
import torch

from ..backend.backend import Backend
from ..config import Config
from ..device import synchronize
from ..errors import ConfigError, DatasetError
from ..frames import Frame, FrameRead
from ..mapping.keyframes import Keyframe, KeyframeMap
from ..mapping.store import MapSnapshot
from ..models import Predictor, make_predictor
from ..retrieval import make_retrieval
from ..timing import StageTimer
from ..tracking.frontends import make_frontend
from ..tracking.protocols import FrontEnd
from ..types import Track
from .icp_frames import HybridFrames
from .map_points import MapPointCounter
from .marks import frame_mark, joined_keyframes
from .motion import motion_prior
from .lost import LostFrames
from .map_entries import MapEntries
from .revisit import Revisit, Revisits
from .results import AddedKeyframe, FrameOutcome, StepResult, tracked_result
from .resume import ResumeError, load_map
from .status import FrameMark, FrameStatus

log = logging.getLogger(__package__)  # ``pow3rmap.pipeline``, the name log lines have always shown

MIN_VALID_DEPTH_PIXELS = 1000  # below this a frame cannot be tracked by ICP: skipped, counted


class FrameSource(Protocol):
    """What `Pipeline.run` reads: a source with ``reads()`` (`pow3rmap.io.datasets.Sequence`, a recording, a
    camera), or any iterable of `FrameRead` (a `pow3rmap.io.prefetch.Prefetcher`) or of `Frame` (a list)."""

    def reads(self) -> Iterator[FrameRead]: ...


def check_ground_truth(frames, predictor: Predictor) -> int:
    """How many frames a predictor that needs ground truth (the oracle) must pass over (one warning), or an
    error before anything runs when the GT covers none of them; 0 for other predictors."""
    if not predictor.needs_ground_truth:
        return 0
    gt = getattr(frames, "gt_poses", None)
    missing = len(frames) if gt is None else int(
        np.count_nonzero(~np.isfinite(gt.reshape(len(frames), -1)).all(axis=1)))
    if missing == len(frames):
        what = "has no ground truth" if gt is None else "has a ground-truth pose for none of its frames"
        raise DatasetError(f"--model {predictor.name} needs ground-truth poses, and the sequence {what} "
                           f"({len(frames)} frames)", getattr(frames, "gt_path", None) or getattr(frames, "path", None))
    if missing:
        log.warning("%d of %d frames have no ground-truth pose (outside its span, or in a gap); the %s "
                    "skips them (summary.json: frames_without_gt)", missing, len(frames), predictor.name)
    return missing


class Pipeline(LostFrames, Revisits, MapEntries):
    """Pow3R-SLAM's per-frame loop, for any predictor (`make_frontend` picks the front end by its ``two_view``)."""

    def __init__(self, cfg: Config, device: torch.device, predictor: Predictor | None = None,
                 frontend: FrontEnd | None = None, spill_dir: str | Path | None = None):
        """``predictor``: default, the configured model's; ``frontend``: default, `make_frontend`'s for the
        predictor (a caller may pass one that wraps it; the backend gets the same object); ``spill_dir``: where
        map entries spill to when ``map.spill_dir`` is null (`map_entries`; default the system's temporary
        folder)."""
        self.cfg = cfg
        self.device = device
        self.predictor = predictor if predictor is not None else make_predictor(cfg, device)
        self.frontend = frontend if frontend is not None else make_frontend(cfg, device, self.predictor)
        self.map = KeyframeMap()
        self.results: list[StepResult] = []
        # Under runtime.profile every stage boundary waits for the device, so stage_ms is each stage's own work.
        self.timer = StageTimer(sync=(lambda: synchronize(device)) if cfg.runtime.profile else None)
        self.lost_frames = 0
        self.relocalisations = 0
        self.skipped_frames = 0  # the skip policy's counts (`process`)
        self.frames_without_gt = 0
        self._points = MapPointCounter(cfg.map.conf_threshold)
        self._T_kf_prev = np.eye(4)  # previous frame relative to the current keyframe
        self._consecutive_lost = 0
        # The lost frames since the last tracked one (result position, frame, prediction): tracked again
        # against the keyframe a relocalisation makes (`_retrack_lost`). Bounded: a re-anchoring ends them.
        self._lost_recent: list[tuple[int, Frame, object]] = []
        self.retracked_frames = 0
        self.resumed_keyframes = 0  # keyframes loaded from a finished run's map (`resume_from`)
        self.relocalised_at: int | None = None  # the frame that placed a resumed session against that map
        self._resume_left = 0  # frames that may still try to relocalise against it
        needs_retrieval = cfg.retrieval.enabled and (cfg.backend.enabled or cfg.reloc.enabled)
        self.retrieval = make_retrieval(cfg.retrieval, self.predictor, device) if needs_retrieval else None
        self.backend = (Backend(cfg.backend, self.frontend, self.map, self.retrieval, device, matching=cfg.matching,
                                reloc=cfg.reloc, min_gap=cfg.retrieval.min_gap, anchor=cfg.sites.anchor,
                                sync=self.timer.sync, geometry=cfg.geometry_pose)
                        if cfg.backend.enabled else None)
        self.hybrid = HybridFrames(cfg.hybrid, device) if cfg.hybrid.enabled else None
        self._init_revisits()
        self._init_map_entries(spill_dir)

    def resume_from(self, snapshot: MapSnapshot) -> None:
        """Continue the map of a finished run (``map.npz``) instead of starting a new one.

        Its keyframes (and map-only entries) become this pipeline's first keyframes, in that run's world frame.
        The backend indexes them for retrieval and never moves them (their edges are not stored; the first
        session's solve already placed them). The first frames then relocalise against them: until one does
        (at most ``resume.window`` frames), every frame is lost; then tracking continues from the relocalised
        keyframe, in the same world frame, and loops may close with either session.

        A keyframe's frame is rebuilt from the store: colour, and the canonical pointmap's depth as the
        frame's depth (for the sensor front end that is the sensor depth itself).

        Raises:
            ValueError: the pipeline has already processed frames.
        """
        if self.map or self.results:
            raise ValueError("resume_from needs a fresh pipeline")
        if self.backend is None or self.retrieval is None or not self.cfg.reloc.enabled:
            raise ConfigError("resuming a map relocalises against it: it needs backend.enabled, retrieval.enabled "
                              "and reloc.enabled")
        load_map(snapshot, self.map, self.device, self.backend.add_resumed_keyframe)
        self.resumed_keyframes = len(self.map)
        self._resume_left = self.cfg.resume.window

    # -- the paper's Fig. 2, one frame ---------------------------------------------------------

    def step(self, frame: Frame) -> StepResult:
        """Process one frame and return its pose and status (predict → … → map, then the backend)."""
        result, added = self._front_end_step(frame)
        if added is not None and self.backend is not None:
            with self.timer("backend"):
                if isinstance(added, Revisit):
                    self.backend.add_revisit(added.tracked_against, added.reused, added.T_tracked_reused)
                else:
                    self.backend.add_keyframe(k=added.keyframe, reloc=added.reloc, tracked=added.tracked,
                                              parent=added.parent)
        self.results.append(result)
        return result

    def run(self, frames: FrameSource | Iterable[FrameRead] | Iterable[Frame],
            on_step: Callable[[FrameOutcome], None] | None = None) -> list[StepResult]:
        """The loop: every frame of ``frames`` through the skip policy (`process`) and `step`, then `finish`.

        ``on_step`` sees every frame's `FrameOutcome` (progress bars, viewers). An exception, Ctrl-C
        included, stops the loop after `finish`: what was processed is kept in `results`.
        """
        items = frames.reads() if hasattr(frames, "reads") else frames
        try:
            for position, item in enumerate(items):
                read = item if isinstance(item, FrameRead) else FrameRead(position, item)
                outcome = self.process(read)
                if on_step is not None:
                    on_step(outcome)
        finally:
            self.finish()
        return self.results

    def process(self, read: FrameRead) -> FrameOutcome:
        """`step` the frame of ``read``, unless the skip policy passes over it.

        One broken frame (unreadable image, depth that is invalid or nearly empty) does not end a run: it is
        skipped with a warning and counted (``skipped_frames``). A predictor that needs ground truth (the
        oracle) passes over frames without a GT pose (``frames_without_gt``; `check_ground_truth` warned
        once).
        """
        position, frame = read.position, read.frame
        if frame is None:
            log.warning("skipping frame %d: %s", position, read.error)
            self.skipped_frames += 1
            return FrameOutcome(position, FrameStatus.SKIPPED)
        if self.predictor.needs_ground_truth and frame.pose_gt is None:
            self.frames_without_gt += 1
            return FrameOutcome(position, FrameStatus.NO_GT)
        if np.count_nonzero(frame.depth) < MIN_VALID_DEPTH_PIXELS:
            log.warning("skipping frame %d (%s): fewer than %d pixels with valid depth",
                        frame.index, frame.name, MIN_VALID_DEPTH_PIXELS)
            self.skipped_frames += 1
            return FrameOutcome(position, FrameStatus.SKIPPED)
        keyframes_before = len(self.map)
        result = self.step(frame)
        new = self.map.keyframes[keyframes_before:]
        return FrameOutcome(position, result.status, result, frame, new[-1] if new else None)

    def finish(self) -> None:
        """Let background backend work finish (poses are final afterwards), and drop what the front end caches only
        to go faster (the map products come next). Safe to call more than once."""
        if self.backend is not None:
            self.backend.close()
        self.frontend.release_caches()

    def poses(self) -> list[np.ndarray]:
        """(4, 4) float64 T_WC of every processed frame, recomposed from the keyframes' current poses."""
        return [self._keyframe_pose(r.reference) @ r.T_ref for r in self.results]

    def frame_marks(self) -> list[str]:
        """One entry per `results`: ``""`` for a posed frame, else why its pose is not one, by precedence
        ``lost`` (status LOST) > ``unverified`` (`StepResult.verified` False) > ``disconnected`` (its reference
        keyframe is in a part of the backend's factor graph that no edge joins to keyframe 0; a resumed map's
        keyframes count as joined to it; without a backend nothing is disconnected)."""
        joined = self._joined_keyframes()
        return [frame_mark(r, joined) for r in self.results]

    def keyframe_marks(self) -> list[str]:
        """One entry per keyframe: ``disconnected`` for a keyframe in a part of the factor graph no edge joins to
        keyframe 0 (re-anchored at a guessed pose after a loss), else ``""`` (keyframes.txt's marks)."""
        joined = self._joined_keyframes()
        return ["" if joined is None or k in joined else FrameMark.DISCONNECTED for k in range(len(self.map))]

    def _joined_keyframes(self) -> set[int] | None:
        """Keyframes joined to keyframe 0 by a path of factor-graph edges (or to a resumed map's keyframes,
        which hold their first session's poses); None without a backend (no graph: nothing to judge)."""
        if self.backend is None:
            return None
        return joined_keyframes(self.backend.graph.edges, len(self.map), self.resumed_keyframes)

    @property
    def keyframe_edges(self) -> int:
        """Edges between keyframes (the backend's factor graph owns them; 0 without a backend)."""
        return len(self.backend.graph) if self.backend is not None else 0

    def summary(self) -> dict:
        """Backend and relocalisation counters for summary.json."""
        out: dict[str, object] = {"relocalisations": self.relocalisations, "retracked_frames": self.retracked_frames,
                                  "revisits": self.revisits, "map_only_redundant": self.map_only_redundant,
                                  "map_only_entries": len(self.map.map_only), "spilled_entries": self.spilled_entries,
                                  "spill_refused": self.spill_refused}
        out.update(self.frontend.summary())
        if self.hybrid is not None:
            out["hybrid"] = self.hybrid.summary()
        if self.backend is not None:
            out["backend"] = self.backend.summary()
        return out

    # -- the stages before the backend -----------------------------------------------------------

    def _front_end_step(self, frame: Frame) -> tuple[StepResult, AddedKeyframe | Revisit | None]:
        """predict → scale → track → decide → map for one frame: its result, and what the backend connects: the
        keyframe it added (`Backend.add_keyframe`), the keyframe it reused (`Backend.add_revisit`), or None."""
        if not self.map:
            k = self._add_keyframe(frame, np.eye(4))
            return StepResult(frame.index, frame.timestamp, np.eye(4), FrameStatus.INIT, True), AddedKeyframe(k)
        if self._resume_left > 0:
            return self._resume_step(frame)
        reference = self._reference
        keyframe = self.map.keyframes[reference]
        if self.hybrid is not None:
            if self.hybrid.due(len(self.results)):
                result = self._icp_frame(self.hybrid, frame, reference)
                if result is not None:
                    return result, None
            self.hybrid.network_frame()
        with self.timer("predict"):
            prediction = self.frontend.predict(frame, keyframe)
        with self.timer("scale"):
            prediction = self.frontend.scale(prediction, frame)
        with self.timer("track"):
            track = self._track(prediction, keyframe)
        if not track.ok:
            return self._lost(frame, track.reason, track.score, prediction)
        self._consecutive_lost = 0
        with self.timer("decide"):
            new_keyframe = self.frontend.is_new_keyframe(track)
        revisit = None
        if new_keyframe:
            self._join_backend()  # the new keyframe's world pose composes the solved one of its reference
            revisit = self._try_revisit(frame, prediction, track, reference)
        if revisit is not None:  # the frame was tracked against an existing keyframe, now the current one
            track, reference = revisit[1], revisit[0].reused
            keyframe = self.map.keyframes[reference]
        T_WC = self._keyframe_pose(reference) @ track.T_kf
        self._lost_recent.clear()
        if new_keyframe and revisit is None:
            k = self._add_keyframe(frame, T_WC, prediction)
            return (StepResult(frame.index, frame.timestamp, T_WC, FrameStatus.TRACKED, True, track.score,
                               reference=k, tracked_against=reference, T_tracked=track.T_kf.copy(),
                               verified=track.verified),
                    AddedKeyframe(k, parent=reference))
        with self.timer("map"):
            self.frontend.update_keyframe(keyframe, track)
            self._T_kf_prev = track.T_kf
            self._maybe_add_map_only(frame, prediction, track, reference, T_WC)
        result = tracked_result(frame, T_WC, track.score, reference, track.T_kf, verified=track.verified)
        return result, (revisit[0] if revisit is not None else None)

    # -- helpers --------------------------------------------------------------------------------

    def _icp_frame(self, hybrid: HybridFrames, frame: Frame, reference: int) -> StepResult | None:
        """A hybrid ICP frame: tracked without the network, or None (fall back to a pass) when refused."""
        keyframe = self.map.keyframes[reference]
        with self.timer("icp"):
            r = hybrid.track(frame, keyframe, self._initial_T_kf_f(keyframe))
        if r is None:
            return None
        self._consecutive_lost = 0
        self._T_kf_prev = r.T_target_source
        T_WC = self._keyframe_pose(reference) @ r.T_target_source
        return tracked_result(frame, T_WC, r.inlier_fraction, reference, r.T_target_source, by_icp=True)

    def _resume_step(self, frame: Frame) -> tuple[StepResult, AddedKeyframe | None]:
        """A frame of a resumed session before one relocalised: tried against the map like a lost frame."""
        result, added = self._lost(frame, "not yet placed against the resumed map", float("nan"), reinit=False,
                                   strict=self.cfg.resume.strict)
        if result.status == FrameStatus.RELOCALISED:
            self._resume_left, self.relocalised_at = 0, frame.index
            return result, added
        self._resume_left -= 1
        if self._resume_left == 0:
            if self.cfg.resume.on_fail == "stop":
                raise ResumeError(f"no frame relocalised against the resumed map within resume.window = "
                                  f"{self.cfg.resume.window} frames (the sequence may not see that place; "
                                  "resume.on_fail: new_map starts a new map instead)")
            log.warning("frame %d: no frame relocalised against the resumed map in %d frames; a new map starts "
                        "here, disconnected from it", frame.index, self.cfg.resume.window)
            k = self._add_keyframe(frame, result.T_WC)
            return (StepResult(frame.index, frame.timestamp, result.T_WC, FrameStatus.LOST, True,
                               result.inlier_fraction, result.reason, reference=k), AddedKeyframe(k, tracked=False))
        return result, added

    def _track(self, prediction, keyframe: Keyframe) -> Track:
        """Track from the motion prior; the front end may also try the last frame's pose (ICP converges only
        locally) and check the result by other means (the sensor front end's feature pose)."""
        return self.frontend.track(prediction, keyframe, self._initial_T_kf_f(keyframe), self._T_kf_prev)

    def _join_backend(self) -> None:
        """Deferred mode: wait for the last keyframe's backend work and write its poses (`backend.deferred`); the
        pipeline joins only here, at the points it defines, so the outputs do not depend on the scheduler."""
        if self.backend is not None:
            with self.timer("join"):
                self.backend.join()

    def _keyframe_pose(self, k: int) -> np.ndarray:
        if self.backend is not None:
            return self.backend.pose(k)  # under the backend's lock: a solve may be writing poses
        return self.map.keyframes[k].T_WC

    def _initial_T_kf_f(self, keyframe: Keyframe) -> np.ndarray:
        """The tracker's starting pose for the new frame, relative to the current keyframe (`motion_prior`)."""
        return motion_prior(self.cfg.tracking.init, self.results, self._T_kf_prev, self._reference)

    def _add_keyframe(self, frame: Frame, T_WC: np.ndarray, prediction=None, reloc=None) -> int:
        """Make ``frame`` the current keyframe (from its tracking pass, a fresh single-view pass, or an
        accepted relocalisation); returns its index, which the caller hands to the backend."""
        with self.timer("map"):
            pointmap = self.frontend.start_keyframe(frame, prediction, reloc.pointmap if reloc is not None else None)
            k = self._current = self.map.add(Keyframe(frame.index, frame.timestamp, T_WC.copy(), frame.K.copy(),
                                                      pointmap, frame, self.frontend.keyframe_features()))
            self._points.add(pointmap)
        self._T_kf_prev = np.eye(4)
        return k
