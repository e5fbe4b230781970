"""The SLAM pipeline: ``step(frame)`` follows the paper's Fig. 2.

    predict  → the front end's prediction for the frame (a two-view pass, or the sensor depth pyramid)
    scale    → the scale site (paper Eq. 1; identity for the sensor front end, whose depth is metric)
    track    → frame → current keyframe (Sim(3) from matched pointmaps, or ICP for the sensor)
    decide   → does the frame become a keyframe? (ω_k, or the ICP overlap)
    map      → add the keyframe, or fuse the pass into the current one
    backend  → on a new keyframe: consecutive and loop edges, the global solve (`pow3rmap.backend`);
               on a lost frame: relocalisation against the keyframe database

One process; the backend may run its solves on one background thread (``backend.mode: thread``).
The pipeline holds no global state. `Pipeline.run` is the loop (the runner, the evaluation panel's runs
and library users all use it): it applies the skip policy (`Pipeline.process`) and calls `step` per
frame; a caller may also feed frames to `step` one at a time.

Every frame's pose is stored relative to a keyframe (`StepResult.reference`, ``T_ref``), so backend
corrections and loop closures move all frames: `Pipeline.poses` recomposes them.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from collections.abc import Iterable, Iterator
from typing import Callable, Protocol

import numpy as np
import torch

from .backend.backend import Backend
from .backend.graph import component_roots
from .config import Config
from .device import synchronize
from .errors import ConfigError, DatasetError, Pow3rmapError
from .frames import Frame, FrameRead
from .geometry.camera import backproject_depth
from .mapping.keyframes import Keyframe, KeyframeMap, MapOnlyKeyframe
from .mapping.store import KEYFRAME, MapSnapshot
from .models import Predictor, make_predictor
from .retrieval import make_retrieval
from .timing import StageTimer
from .types import Pointmap
from .tracking.frontends import make_frontend
from .tracking.hybrid import HybridIcp

log = logging.getLogger(__name__)

# Tracking status of a processed frame.
INIT = "init"  # the first keyframe, at the origin
TRACKED = "tracked"
LOST = "lost"  # tracking failed; the pose is the motion prior's prediction
RELOCALISED = "relocalised"  # lost, then placed against the map by retrieval; a new keyframe
# A frame the skip policy passed over (not in `Pipeline.results`).
SKIPPED = "skipped"  # unreadable, or too little valid depth
NO_GT = "no ground truth"  # the predictor needs a ground-truth pose and the frame has none

# Why a processed frame's pose is not written as a posed row of trajectory.txt (`Pipeline.frame_marks`).
MARK_LOST = "lost"  # status LOST: the pose is the last tracked one
MARK_UNVERIFIED = "unverified"  # `StepResult.verified` is False
MARK_DISCONNECTED = "disconnected"  # its keyframe's part of the factor graph is not joined to keyframe 0
FRAME_MARKS = (MARK_LOST, MARK_UNVERIFIED, MARK_DISCONNECTED)  # in order of precedence

MIN_VALID_DEPTH_PIXELS = 1000  # below this a frame cannot be tracked by ICP: skipped, counted


class ResumeError(Pow3rmapError):
    """A resumed session whose first ``resume.window`` frames did not relocalise against the map."""


class FrameSource(Protocol):
    """What `Pipeline.run` reads: a source with ``reads()`` (`pow3rmap.io.datasets.Sequence`, a recording, a
    camera), or any iterable of `FrameRead` (a `pow3rmap.io.prefetch.Prefetcher`) or of `Frame` (a list)."""

    def reads(self) -> Iterator[FrameRead]: ...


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
        verified: False when the tracker could not verify the pose (e.g. geometry that constrains it only
            partly and no feature support); such a frame is marked ``unverified`` (`Pipeline.frame_marks`).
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
    verified: bool = True  # the tracker verified the pose

    def pose_relative_to(self, keyframe: int) -> np.ndarray | None:
        """The pose relative to ``keyframe`` from tracking alone (no backend correction), or None."""
        if self.reference == keyframe:
            return self.T_ref
        if self.tracked_against == keyframe:
            return self.T_tracked
        return None


@dataclass(frozen=True)
class FrameOutcome:
    """What `Pipeline.run` reports for each frame of its source, processed or passed over.

    Attributes:
        position: the frame's position in the source.
        status: the step's status, or ``skipped`` / ``no ground truth`` for a frame not processed.
        result: the `StepResult` (None when not processed).
        frame: the frame as read (None when not processed).
        new_keyframe: the keyframe this frame started, or None.
    """

    position: int
    status: str
    result: StepResult | None = None
    frame: Frame | None = None
    new_keyframe: Keyframe | None = None


def _mark(result: StepResult, joined: set[int] | None) -> str:
    """`Pipeline.frame_marks`'s word for one result; ``joined``: the keyframes joined to keyframe 0 (None: all)."""
    if result.status == LOST:
        return MARK_LOST
    if not result.verified:
        return MARK_UNVERIFIED
    if joined is not None and result.reference not in joined:
        return MARK_DISCONNECTED
    return ""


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


class Pipeline:
    """Pow3R-SLAM's per-frame loop, for any predictor (`make_frontend` picks the front end by its ``two_view``)."""

    def __init__(self, cfg: Config, device: torch.device, predictor: Predictor | None = None):
        self.cfg = cfg
        self.device = device
        self.predictor = predictor if predictor is not None else make_predictor(cfg, device)
        self.frontend = make_frontend(cfg, device, self.predictor)
        self.map = KeyframeMap()
        self.results: list[StepResult] = []
        # Under runtime.profile every stage boundary waits for the device, so stage_ms is each stage's own work.
        self.timer = StageTimer(sync=(lambda: synchronize(device)) if cfg.runtime.profile else None)
        self.lost_frames = 0
        self.relocalisations = 0
        self.skipped_frames = 0  # the skip policy's counts (`process`)
        self.frames_without_gt = 0
        self._map_points = 0  # keyframe and map-only pixels above map.conf_threshold (before voxel down-sampling)
        self._uncounted: list = []  # () device counts of the pointmaps added since `map_points` was last read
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
        self.hybrid = HybridIcp(cfg.hybrid, device) if cfg.hybrid.enabled else None
        self.hybrid_counts = {"icp_frames": 0, "icp_fallbacks": 0, "network_frames": 0}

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
        entries = np.flatnonzero(snapshot.kind == KEYFRAME)
        for i in entries:
            frame, pointmap = self._stored_entry(snapshot, i)
            k = self.map.add(Keyframe(int(snapshot.frame_index[i]), float(snapshot.timestamp[i]),
                                      snapshot.T_WC[i].copy(), snapshot.K[i].copy(), pointmap, frame))
            if self.backend is not None:
                self.backend.add_resumed_keyframe(k)
        position = {int(i): k for k, i in enumerate(entries)}  # store entry → keyframe index
        for i in np.flatnonzero(snapshot.kind != KEYFRAME):
            _, pointmap = self._stored_entry(snapshot, i)
            self.map.map_only.append(MapOnlyKeyframe(position[int(snapshot.parent[i])], snapshot.T_parent[i].copy(),
                                                     int(snapshot.frame_index[i]), float(snapshot.timestamp[i]),
                                                     snapshot.K[i].copy(), pointmap))
        self.resumed_keyframes = len(self.map)
        self._resume_left = self.cfg.resume.window

    def _stored_entry(self, snapshot: MapSnapshot, i: int) -> tuple[Frame, Pointmap]:
        z = snapshot.depth[i]
        valid = (snapshot.conf[i] > 0) & np.isfinite(z) & (z > 0)
        depth = np.where(valid, z, 0.0).astype(np.float32)
        frame = Frame(int(snapshot.frame_index[i]), float(snapshot.timestamp[i]), snapshot.rgb[i], depth,
                      snapshot.K[i].copy(), None, f"map entry {i}")
        zt = torch.from_numpy(np.ascontiguousarray(z)).to(self.device)
        X = backproject_depth(zt, torch.from_numpy(snapshot.K[i]).to(self.device, torch.float32))
        C = torch.from_numpy(np.ascontiguousarray(snapshot.conf[i])).to(self.device)
        return frame, Pointmap(X=X, C=C, rgb=torch.from_numpy(np.ascontiguousarray(snapshot.rgb[i])).to(self.device))

    # -- the paper's Fig. 2, one frame ---------------------------------------------------------

    def step(self, frame: Frame) -> StepResult:
        """Process one frame and return its pose and status (predict → … → map, then the backend)."""
        result, added = self._front_end_step(frame)
        if added is not None and self.backend is not None:
            with self.timer("backend"):
                self.backend.add_keyframe(*added)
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
            return FrameOutcome(position, SKIPPED)
        if self.predictor.needs_ground_truth and frame.pose_gt is None:
            self.frames_without_gt += 1
            return FrameOutcome(position, NO_GT)
        if np.count_nonzero(frame.depth) < MIN_VALID_DEPTH_PIXELS:
            log.warning("skipping frame %d (%s): fewer than %d pixels with valid depth",
                        frame.index, frame.name, MIN_VALID_DEPTH_PIXELS)
            self.skipped_frames += 1
            return FrameOutcome(position, SKIPPED)
        keyframes_before = len(self.map)
        result = self.step(frame)
        new = self.map.keyframes[keyframes_before:]
        return FrameOutcome(position, result.status, result, frame, new[-1] if new else None)

    def finish(self) -> None:
        """Let a background solve finish (poses are final afterwards). Safe to call more than once."""
        if self.backend is not None:
            self.backend.close()

    def poses(self) -> list[np.ndarray]:
        """(4, 4) float64 T_WC of every processed frame, recomposed from the keyframes' current poses."""
        return [self._keyframe_pose(r.reference) @ r.T_ref for r in self.results]

    def frame_marks(self) -> list[str]:
        """One entry per `results`: ``""`` for a posed frame, else why its pose is not one, by precedence
        ``lost`` (status LOST) > ``unverified`` (`StepResult.verified` False) > ``disconnected`` (its reference
        keyframe is in a part of the backend's factor graph that no edge joins to keyframe 0; a resumed map's
        keyframes count as joined to it; without a backend nothing is disconnected)."""
        joined = self._joined_keyframes()
        return [_mark(r, joined) for r in self.results]

    def keyframe_marks(self) -> list[str]:
        """One entry per keyframe: ``disconnected`` for a keyframe in a part of the factor graph no edge joins to
        keyframe 0 (re-anchored at a guessed pose after a loss), else ``""`` (keyframes.txt's marks)."""
        joined = self._joined_keyframes()
        return ["" if joined is None or k in joined else MARK_DISCONNECTED for k in range(len(self.map))]

    def _joined_keyframes(self) -> set[int] | None:
        """Keyframes joined to keyframe 0 by a path of factor-graph edges (or to a resumed map's keyframes,
        which hold their first session's poses); None without a backend (no graph: nothing to judge)."""
        if self.backend is None:
            return None
        n = len(self.map)
        edges = [e for e in self.backend.graph.edges if e.i < n and e.j < n]  # an Edge has .i and .j as needed
        roots = component_roots(range(n), edges)  # the root is the lowest keyframe of its part
        return {k for k, root in roots.items() if root < max(1, self.resumed_keyframes)}

    @property
    def keyframe_edges(self) -> int:
        """Edges between keyframes (the backend's factor graph owns them; 0 without a backend)."""
        return len(self.backend.graph) if self.backend is not None else 0

    def summary(self) -> dict:
        """Backend and relocalisation counters for summary.json."""
        out = {"relocalisations": self.relocalisations, "retracked_frames": self.retracked_frames}
        out.update(self.frontend.summary())
        if self.hybrid is not None:
            out["hybrid"] = dict(self.hybrid_counts)
        if self.backend is not None:
            out["backend"] = self.backend.summary()
        return out

    # -- the stages before the backend -----------------------------------------------------------

    def _front_end_step(self, frame: Frame) -> tuple[StepResult, tuple | None]:
        """predict → scale → track → decide → map for one frame: its result, and the arguments of
        `Backend.add_keyframe` when it added a keyframe (else None)."""
        if not self.map:
            k = self._add_keyframe(frame, np.eye(4))
            return StepResult(frame.index, frame.timestamp, np.eye(4), INIT, True), (k, None, True)
        if self._resume_left > 0:
            return self._resume_step(frame)
        keyframe = self.map.latest
        reference = len(self.map) - 1
        if self.hybrid is not None:
            if self.hybrid.due(len(self.results)):
                result = self._icp_frame(frame, reference)
                if result is not None:
                    return result, None
            self.hybrid_counts["network_frames"] += 1
        with self.timer("predict"):
            prediction = self.frontend.predict(frame, keyframe)
        with self.timer("scale"):
            prediction = self.frontend.scale(prediction, frame)
        with self.timer("track"):
            track = self._track(prediction, keyframe)
        if not track.ok:
            return self._lost(frame, track.reason, track.score, prediction)
        self._consecutive_lost = 0
        T_WC = self._keyframe_pose(reference) @ track.T_kf
        with self.timer("decide"):
            new_keyframe = self.frontend.is_new_keyframe(track)
        self._lost_recent.clear()
        if new_keyframe:
            k = self._add_keyframe(frame, T_WC, prediction)
            return (StepResult(frame.index, frame.timestamp, T_WC, TRACKED, True, track.score, reference=k,
                               tracked_against=reference, T_tracked=track.T_kf.copy(), verified=track.verified),
                    (k, None, True))
        with self.timer("map"):
            self.frontend.update_keyframe(keyframe, track)
            self._T_kf_prev = track.T_kf
            self._maybe_add_map_only(frame, prediction, track)
        return self._tracked(frame, T_WC, track.score, reference, track.T_kf, verified=track.verified), None

    # -- helpers --------------------------------------------------------------------------------

    def _icp_frame(self, frame: Frame, reference: int) -> StepResult | None:
        """A hybrid ICP frame: tracked without the network, or None (fall back to a pass) when refused."""
        keyframe = self.map.keyframes[reference]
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
        return self._tracked(frame, T_WC, r.inlier_fraction, reference, r.T_target_source, by_icp=True)

    def _resume_step(self, frame: Frame) -> tuple[StepResult, tuple | None]:
        """A frame of a resumed session before one relocalised: tried against the map like a lost frame."""
        result, added = self._lost(frame, "not yet placed against the resumed map", float("nan"), reinit=False,
                                   strict=self.cfg.resume.strict)
        if result.status == RELOCALISED:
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
            return (StepResult(frame.index, frame.timestamp, result.T_WC, LOST, True, result.inlier_fraction,
                               result.reason, reference=k), (k, None, False))
        return result, added

    @staticmethod
    def _tracked(frame: Frame, T_WC: np.ndarray, score: float, reference: int, T_kf: np.ndarray,
                 by_icp: bool = False, verified: bool = True) -> StepResult:
        """The result of a frame tracked against keyframe ``reference`` that did not become a keyframe."""
        return StepResult(frame.index, frame.timestamp, T_WC, TRACKED, False, score, reference=reference,
                          T_ref=T_kf.copy(), tracked_against=reference, T_tracked=T_kf.copy(), by_icp=by_icp,
                          verified=verified)

    def _track(self, prediction, keyframe: Keyframe):
        """Track from the motion prior; the front end may also try the last frame's pose (ICP converges only
        locally) and check the result by other means (the sensor front end's feature pose)."""
        return self.frontend.track(prediction, keyframe, self._initial_T_kf_f(keyframe), self._T_kf_prev)

    def _count_points(self, pointmap) -> None:
        """Count a new pointmap's pixels above the map's confidence threshold, on the device: `map_points`
        reads the counts when it is asked (the progress bar), not the frame that adds them."""
        self._uncounted.append((pointmap.C > self.cfg.map.conf_threshold).sum())

    @property
    def map_points(self) -> int:
        """Keyframe and map-only pixels above map.conf_threshold so far (before voxel down-sampling); one host
        read when pointmaps were added since the last call, none otherwise."""
        if self._uncounted:
            self._map_points += int(torch.stack(self._uncounted).sum())
            self._uncounted = []
        return self._map_points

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

    def _add_keyframe(self, frame: Frame, T_WC: np.ndarray, prediction=None, reloc=None) -> int:
        """Make ``frame`` the current keyframe (from its tracking pass, a fresh single-view pass, or an
        accepted relocalisation); returns its index, which the caller hands to the backend."""
        with self.timer("map"):
            pointmap = self.frontend.start_keyframe(frame, prediction, reloc.pointmap if reloc is not None else None)
            k = self.map.add(Keyframe(frame.index, frame.timestamp, T_WC.copy(), frame.K.copy(), pointmap, frame,
                                      self.frontend.keyframe_features()))
            self._count_points(pointmap)
        self._T_kf_prev = np.eye(4)
        return k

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
            self._count_points(pointmap)

    def _lost(self, frame: Frame, reason: str, score: float, prediction=None, reinit: bool = True,
              strict: bool | None = None) -> tuple[StepResult, tuple | None]:
        """A lost frame: relocalised (a new keyframe built from its ``prediction``: the sensor front end's
        pyramid and SIFT are reused), re-anchored after too many in a row (a keyframe at a guessed pose, which
        the backend gets without a consecutive edge), or kept at the last tracked pose."""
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
                reloc = self.backend.relocalise(frame, self.frontend.frame_features(prediction), strict,
                                                T_WC_guess=T_WC if reinit else None)
            if reloc is not None:
                # Continue from the relocalised pose, not the stale pre-loss one (docs/design.md §Known upstream bugs).
                self.relocalisations += 1
                log.info("frame %d: relocalised against keyframe %d", frame.index, reloc.edges[0].i)
                k = self._add_keyframe(frame, reloc.T_WC, prediction, reloc=reloc)
                self._consecutive_lost = 0
                self._retrack_lost(k)
                return (StepResult(frame.index, frame.timestamp, reloc.T_WC, RELOCALISED, True, score, reason,
                                   reference=k), (k, reloc, True))
        if reinit and self._consecutive_lost >= self.cfg.keyframes.reinit_after_lost:
            # Re-anchor tracking on this frame so that the run continues (drift is accepted).
            log.warning("frame %d: %d frames lost in a row, new keyframe at the last pose",
                        frame.index, self._consecutive_lost)
            k = self._add_keyframe(frame, T_WC)
            self._consecutive_lost = 0
            self._lost_recent.clear()
            return StepResult(frame.index, frame.timestamp, T_WC, LOST, True, score, reason, reference=k), (k, None, False)
        if prediction is not None and not self.frontend.two_view:
            self._lost_recent.append((len(self.results), frame, prediction))
        return (StepResult(frame.index, frame.timestamp, T_WC, LOST, False, score, reason, reference=reference,
                           T_ref=T_ref), None)

    def _retrack_lost(self, k: int) -> None:
        """Track the frames lost just before a relocalisation again, against the keyframe k it made (they are
        a few frames from it): a frame that ICP now places with the keyframe criterion's overlap, verified, is
        written as tracked relative to k instead of at its stale pre-loss pose. Two-view predictions are passes
        against the old keyframe, so only the sensor front end's pyramids are tracked again."""
        keyframe = self.map.keyframes[k]
        for position, frame, prediction in self._lost_recent:
            track = self.frontend.track(prediction, keyframe, np.eye(4), np.eye(4))
            if not (track.ok and track.verified and track.score >= self.cfg.keyframes.min_overlap):
                continue
            T_WC = self._keyframe_pose(k) @ track.T_kf
            self.results[position] = dataclasses.replace(
                self._tracked(frame, T_WC, track.score, k, track.T_kf), reason="tracked again after relocalisation")
            self.lost_frames -= 1
            self.retracked_frames += 1
        self._lost_recent.clear()
