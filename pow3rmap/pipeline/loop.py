"""The SLAM pipeline's per-frame loop, `Pipeline` (the package docstring, `pow3rmap.pipeline`, walks through
Fig. 2 and its stages)."""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol

import numpy as np
import torch

from ..backend.backend import Backend
from ..config import Config
from ..device import synchronize
from ..errors import ConfigError, DatasetError
from ..frames import Frame, FrameRead
from ..mapping.keyframes import KeyframeMap
from ..mapping.store import MapSnapshot
from ..models import Predictor, make_predictor
from ..retrieval import make_retrieval
from ..timing import StageTimer
from ..tracking.frontends import make_frontend
from ..tracking.protocols import FrontEnd
from ..types import Track
from .icp_frames import HybridFrames
from .lost import LostFrames
from .map_entries import MapEntries
from .map_points import MapPointCounter
from .map_stage import KeyframeMaker, KeyframePoses
from .marks import frame_mark, joined_keyframes
from .motion import motion_prior
from .results import AddedKeyframe, FrameOutcome, Placed, Revisit, StepResult, tracked_result
from .resume import ResumeWindow, load_map
from .revisit import Revisits
from .state import PipelineStats, TrackingState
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


@dataclass(frozen=True)
class Tracked:
    """The front-end stage's outcome for one frame (`Pipeline.step`).

    Attributes:
        reference: the keyframe it was tracked against (the current one).
        track: its track (a hybrid ICP frame's alignment as one: overlap as the score, verified).
        prediction: the front end's prediction for it (None for a hybrid ICP frame: no pass).
        by_icp: a hybrid ICP frame, which never becomes a keyframe nor updates the map.
    """

    reference: int
    track: Track
    prediction: object = None
    by_icp: bool = False


class Pipeline:
    """Pow3R-SLAM's per-frame loop, for any predictor (`make_frontend` picks the front end by its ``two_view``).

    Its parts are objects given what they use: the tracking state (`state`) and the counts (`stats`) they share,
    the keyframes' poses (`keyframe_poses`) and new keyframes (`keyframe_maker`), and the policies `step` calls:
    lost frames (`lost`), revisits (`revisit`), map-only entries (`map_entries`) and a resumed map's first frames
    (`resume`).
    """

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
        self.state = TrackingState()
        self.stats = PipelineStats()
        self._points = MapPointCounter(cfg.map.conf_threshold)
        needs_retrieval = cfg.retrieval.enabled and (cfg.backend.enabled or cfg.reloc.enabled)
        self.retrieval = make_retrieval(cfg.retrieval, self.predictor, device) if needs_retrieval else None
        self.backend = (Backend(cfg.backend, self.frontend, self.map, self.retrieval, device, matching=cfg.matching,
                                reloc=cfg.reloc, min_gap=cfg.retrieval.min_gap, anchor=cfg.sites.anchor,
                                sync=self.timer.sync, geometry=cfg.geometry_pose)
                        if cfg.backend.enabled else None)
        self.hybrid = HybridFrames(cfg.hybrid, device) if cfg.hybrid.enabled else None
        self.keyframe_poses = KeyframePoses(self.map, self.backend, self.timer)
        self.keyframe_maker = KeyframeMaker(self.frontend, self.map, self._points, self.state, self.timer)
        self.lost = LostFrames(cfg.keyframes, self.frontend, self.backend, self.map, self.keyframe_poses,
                               self.keyframe_maker, self.state, self.stats, self.timer)
        self.revisit = Revisits(cfg.keyframes, self.frontend, self.map, self.keyframe_poses, self.state, self.stats,
                                self.timer)
        self.map_entries = MapEntries(cfg.keyframes, cfg.map, self.frontend, self.map, self._points, self.stats,
                                      spill_dir)
        self.resume = ResumeWindow(cfg.resume, self.lost, self.keyframe_maker, self.state, self.stats)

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
        self.stats.resumed_keyframes = len(self.map)
        self.state.resume_left = self.cfg.resume.window

    # -- the paper's Fig. 2, one frame ---------------------------------------------------------

    def step(self, frame: Frame) -> StepResult:
        """Process one frame and return its pose and status: the front end tracks it against the current
        keyframe, the keyframe rule decides, the map takes it, then the backend connects what changed. A lost
        frame goes to the backend's relocalisation instead of the decision."""
        position = len(self.results)
        if not self.map:
            placed = self._first_keyframe(frame)
        elif self.state.resume_left > 0:
            placed = self.resume.frame(frame, position)  # a resumed map: placed against it before anything else
        else:
            tracked = self._front_end(frame)  # predict → scale → track: the front end alone
            if not tracked.track.ok:  # relocalised by the backend, re-anchored, or left at the last pose
                placed = self.lost.frame(frame, position, tracked.track.reason, tracked.track.score,
                                         tracked.prediction)
            else:
                placed = self._map_stage(frame, tracked, self._decide(tracked))  # decide → map
        for earlier, result in placed.retracked:  # lost frames a relocalisation's keyframe tracked again
            self.results[earlier] = result
        self._backend_stage(placed.connect)
        self.results.append(placed.result)
        return placed.result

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
        skipped with a warning and counted (``stats.skipped_frames``). A predictor that needs ground truth (the
        oracle) passes over frames without a GT pose (``stats.frames_without_gt``; `check_ground_truth` warned
        once).
        """
        position, frame = read.position, read.frame
        if frame is None:
            log.warning("skipping frame %d: %s", position, read.error)
            self.stats.skipped_frames += 1
            return FrameOutcome(position, FrameStatus.SKIPPED)
        if self.predictor.needs_ground_truth and frame.pose_gt is None:
            self.stats.frames_without_gt += 1
            return FrameOutcome(position, FrameStatus.NO_GT)
        if np.count_nonzero(frame.depth) < MIN_VALID_DEPTH_PIXELS:
            log.warning("skipping frame %d (%s): fewer than %d pixels with valid depth",
                        frame.index, frame.name, MIN_VALID_DEPTH_PIXELS)
            self.stats.skipped_frames += 1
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

    def close(self) -> None:
        """Delete the map entries' spill file, once nothing reads the map any more (after the outputs)."""
        self.map_entries.close()

    def poses(self) -> list[np.ndarray]:
        """(4, 4) float64 T_WC of every processed frame, recomposed from the keyframes' current poses."""
        return [self.keyframe_poses.pose(r.reference) @ r.T_ref for r in self.results]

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
        return joined_keyframes(self.backend.graph, len(self.map), self.stats.resumed_keyframes)

    @property
    def keyframe_edges(self) -> int:
        """Edges between keyframes (the backend's factor graph owns them; 0 without a backend)."""
        return len(self.backend.graph) if self.backend is not None else 0

    @property
    def map_points(self) -> int:
        """Keyframe and map-only pixels above map.conf_threshold so far (before voxel down-sampling); one host
        read when pointmaps were added since the last call, none otherwise."""
        return self._points.total

    # -- the stages ------------------------------------------------------------------------------

    def _first_keyframe(self, frame: Frame) -> Placed:
        """The first frame: the first keyframe, at the origin of the world frame."""
        k = self.keyframe_maker.add(frame, np.eye(4))
        return Placed(StepResult(frame.index, frame.timestamp, np.eye(4), FrameStatus.INIT, True), AddedKeyframe(k))

    def _front_end(self, frame: Frame) -> Tracked:
        """predict → scale → track against the current keyframe, from the motion prior; the front end may also try
        the last frame's pose (ICP converges only locally) and check the result by other means (the sensor front
        end's feature pose). A hybrid-mode ICP frame is tracked without the network unless ICP refuses it. No
        world pose is read here: the backend is not asked anything before the frame is tracked."""
        reference = self.state.reference(len(self.map))
        keyframe = self.map.keyframes[reference]
        if self.hybrid is not None:
            if self.hybrid.due(len(self.results)):
                with self.timer("icp"):
                    r = self.hybrid.track(frame, keyframe, self._motion_prior())
                if r is not None:
                    return Tracked(reference, Track(r.T_target_source, True, "", r.inlier_fraction), by_icp=True)
            self.hybrid.network_frame()
        with self.timer("predict"):
            prediction = self.frontend.predict(frame, keyframe)
        with self.timer("scale"):
            prediction = self.frontend.scale(prediction, frame)
        with self.timer("track"):
            track = self.frontend.track(prediction, keyframe, self._motion_prior(), self.state.T_kf_prev)
        return Tracked(reference, track, prediction)

    def _decide(self, tracked: Tracked) -> bool:
        """decide: whether the tracked frame becomes a keyframe (a hybrid ICP frame never does)."""
        if tracked.by_icp:
            return False
        with self.timer("decide"):
            return self.frontend.is_new_keyframe(tracked.track)

    def _map_stage(self, frame: Frame, tracked: Tracked, new_keyframe: bool) -> Placed:
        """map: a frame the rule makes a keyframe makes an existing one current again where it can (a revisit),
        else becomes one; any other frame is fused into its keyframe and may be kept as a map-only entry. World
        poses compose the keyframes' current ones: before a keyframe, the backend's last work is joined first."""
        self.state.consecutive_lost = 0
        track, reference = tracked.track, tracked.reference
        if tracked.by_icp:
            self.state.T_kf_prev = track.T_kf
            T_WC = self.keyframe_poses.pose(reference) @ track.T_kf
            return Placed(tracked_result(frame, T_WC, track.score, reference, track.T_kf, by_icp=True))
        revisit = None
        if new_keyframe:
            self.keyframe_poses.join()  # the new keyframe's world pose composes the solved one of its reference
            found = self.revisit.attempt(frame, tracked.prediction, track, reference)
            if found is not None:  # tracked against an existing keyframe, now the current one
                revisit, track = found
                reference = revisit.reused
        T_WC = self.keyframe_poses.pose(reference) @ track.T_kf
        self.state.lost_recent.clear()
        if new_keyframe and revisit is None:
            k = self.keyframe_maker.add(frame, T_WC, tracked.prediction)
            return Placed(StepResult(frame.index, frame.timestamp, T_WC, FrameStatus.TRACKED, True, track.score,
                                     reference=k, tracked_against=reference, T_tracked=track.T_kf.copy(),
                                     verified=track.verified),
                          AddedKeyframe(k, parent=reference))
        with self.timer("map"):
            self.frontend.update_keyframe(self.map.keyframes[reference], track)
            self.state.T_kf_prev = track.T_kf
            self.map_entries.maybe_add(frame, tracked.prediction, track, reference, T_WC)
        return Placed(tracked_result(frame, T_WC, track.score, reference, track.T_kf, verified=track.verified),
                      revisit)

    def _backend_stage(self, connect: AddedKeyframe | Revisit | None) -> None:
        """backend: connect the keyframe a frame made, or the one it made current again (edges, the solve)."""
        if connect is None or self.backend is None:
            return
        with self.timer("backend"):
            if isinstance(connect, Revisit):
                self.backend.add_revisit(connect.tracked_against, connect.reused, connect.T_tracked_reused)
            else:
                self.backend.add_keyframe(k=connect.keyframe, reloc=connect.reloc, tracked=connect.tracked,
                                          parent=connect.parent)

    def _motion_prior(self) -> np.ndarray:
        """The tracker's starting pose for the new frame, relative to the current keyframe (`motion_prior`)."""
        return motion_prior(self.cfg.tracking.init, self.results, self.state.T_kf_prev,
                            self.state.reference(len(self.map)))
