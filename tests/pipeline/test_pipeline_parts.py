"""The pipeline's parts one at a time (pow3rmap/pipeline: state, map_stage, lost, revisit, map_entries, resume and
the loop's stage order), each with small fakes of what it is given: no dataset, no network, no solver."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from pow3rmap.config import load_config
from pow3rmap.frames import Frame
from pow3rmap.mapping.keyframes import Keyframe, KeyframeMap
from pow3rmap.pipeline import LOST, RELOCALISED, TRACKED, Pipeline, ResumeError
from pow3rmap.pipeline import loop as loop_module
from pow3rmap.pipeline.lost import LostFrames
from pow3rmap.pipeline.map_entries import MapEntries
from pow3rmap.pipeline.map_points import MapPointCounter
from pow3rmap.pipeline.map_stage import KeyframeMaker, KeyframePoses
from pow3rmap.pipeline.results import AddedKeyframe, Placed, StepResult
from pow3rmap.pipeline.resume import ResumeWindow
from pow3rmap.pipeline.revisit import Revisits
from pow3rmap.pipeline.state import PipelineStats, TrackingState
from pow3rmap.timing import StageTimer
from pow3rmap.types import Pointmap, Track

H, W = 48, 64  # big enough for a few of `seen_by`'s 16-pixel grid points


def make_frame(index: int, depth: float = 1.0) -> Frame:
    K = np.array([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]])
    return Frame(index, index / 30, np.zeros((H, W, 3), np.uint8), np.full((H, W), depth, np.float32), K,
                 name=f"frame {index}")


def make_pointmap(z: float = 1.0) -> Pointmap:
    X = torch.zeros(H, W, 3)
    X[..., 2] = z
    return Pointmap(X=X, C=torch.ones(H, W), rgb=torch.zeros(H, W, 3, dtype=torch.uint8))


def shifted(x: float) -> np.ndarray:
    """(4, 4) a translation of ``x`` metres along the camera's x axis."""
    T = np.eye(4)
    T[0, 3] = x
    return T


def good(T: np.ndarray | None = None, score: float = 0.9) -> Track:
    return Track(np.eye(4) if T is None else T, True, "", score)


BAD = Track(np.eye(4), False, "too few inliers", 0.1)


class FakeFrontEnd:
    """The front end's surface the parts call, each call written to ``log``: tracks come from ``tracks`` in
    order (then `good`), a track below ``keyframe_below`` asks for a keyframe."""

    two_view = False

    def __init__(self, log: list, tracks=(), keyframe_below: float = 0.5, map_only: bool = False,
                 reuses_keyframes: bool = True):
        self.log, self.tracks = log, list(tracks)
        self.keyframe_below, self.map_only, self.reuses_keyframes = keyframe_below, map_only, reuses_keyframes

    def predict(self, frame, keyframe):
        self.log.append("predict")
        return ("prediction", frame.index)

    def scale(self, prediction, frame):
        self.log.append("scale")
        return prediction

    def track(self, prediction, keyframe, T_init, T_prev):
        self.log.append("track")
        return self.tracks.pop(0) if self.tracks else good()

    def is_new_keyframe(self, track):
        self.log.append("decide")
        return track.score < self.keyframe_below

    def update_keyframe(self, keyframe, track):
        self.log.append("update_keyframe")

    def start_keyframe(self, frame, prediction=None, pointmap=None):
        self.log.append("start_keyframe")
        return pointmap if pointmap is not None else make_pointmap()

    def keyframe_features(self):
        return None

    def on_lost(self):
        self.log.append("on_lost")

    def frame_features(self, prediction):
        return None

    def wants_map_only(self, track):
        return self.map_only

    def map_only_pointmap(self, frame, prediction):
        return make_pointmap()

    def reuse_keyframe(self, keyframe):
        self.log.append("reuse_keyframe")

    def release_caches(self):
        pass

    def summary(self):
        return {}


class FakeBackend:
    """The backend's public surface the pipeline uses, each call written to ``log``: the map's own poses, and
    the relocalisations of ``relocs`` in order (then none)."""

    def __init__(self, log: list, kmap: KeyframeMap, relocs=()):
        self.log, self.map, self.relocs = log, kmap, list(relocs)
        self.graph = SimpleNamespace(edges=[])

    def join(self):
        self.log.append("join")

    def pose(self, k):
        self.log.append("pose")
        return self.map.keyframes[k].T_WC

    def relocalise(self, frame, features, strict, T_WC_guess=None):
        self.log.append("relocalise")
        return self.relocs.pop(0) if self.relocs else None

    def add_keyframe(self, k, reloc=None, tracked=True, parent=None):
        self.log.append("add_keyframe")

    def add_revisit(self, i, j, T_ij):
        self.log.append("add_revisit")

    def close(self):
        pass


def relocalisation(T_WC: np.ndarray, against: int = 0):
    """What `Backend.relocalise` returns, as far as the pipeline reads it."""
    return SimpleNamespace(T_WC=T_WC, edges=[SimpleNamespace(i=against)], pointmap=make_pointmap())


def keyframe(index: int, T_WC: np.ndarray) -> Keyframe:
    frame = make_frame(index)
    return Keyframe(index, frame.timestamp, T_WC.copy(), frame.K, make_pointmap(), frame)


class Parts:
    """One set of the loop's shared objects around a fake front end and an optional fake backend."""

    def __init__(self, *overrides: str, tracks=(), backend: bool = False, relocs=(), map_only: bool = False,
                 reuses_keyframes: bool = True):
        self.cfg = load_config(None, list(overrides))
        self.log: list = []
        self.map = KeyframeMap()
        self.timer = StageTimer()
        self.state, self.stats = TrackingState(), PipelineStats()
        self.points = MapPointCounter(self.cfg.map.conf_threshold)
        self.frontend = FakeFrontEnd(self.log, tracks, map_only=map_only, reuses_keyframes=reuses_keyframes)
        self.backend = FakeBackend(self.log, self.map, relocs) if backend else None
        self.poses = KeyframePoses(self.map, self.backend, self.timer)
        self.maker = KeyframeMaker(self.frontend, self.map, self.points, self.state, self.timer)

    def lost(self) -> LostFrames:
        return LostFrames(self.cfg.keyframes, self.frontend, self.backend, self.map, self.poses,
                          self.maker, self.state, self.stats, self.timer)


# -- state -------------------------------------------------------------------------------------------------

def test_the_current_keyframe_is_the_latest_until_one_is_chosen():
    state = TrackingState()
    assert state.reference(3) == 2  # as after resume_from: the loaded map's last keyframe
    state.current = 0
    assert state.reference(3) == 0
    assert PipelineStats().relocalised_at is None and PipelineStats().lost_frames == 0


# -- map_stage ---------------------------------------------------------------------------------------------

def test_keyframe_poses_are_the_backends_when_there_is_one_else_the_maps():
    alone = Parts()
    alone.map.add(keyframe(0, shifted(1.0)))
    alone.poses.join()  # nothing to wait for
    assert np.array_equal(alone.poses.pose(0), shifted(1.0)) and alone.log == []
    with_backend = Parts(backend=True)
    with_backend.map.add(keyframe(0, shifted(2.0)))
    with_backend.poses.join()
    assert np.array_equal(with_backend.poses.pose(0), shifted(2.0))
    assert with_backend.log == ["join", "pose"] and "join" in with_backend.timer.totals_ms


def test_a_new_keyframe_becomes_current_and_restarts_the_motion_prior():
    parts = Parts()
    parts.state.T_kf_prev = shifted(0.1)
    k = parts.maker.add(make_frame(7), shifted(0.5))
    assert k == 0 and parts.state.current == 0 and np.array_equal(parts.state.T_kf_prev, np.eye(4))
    assert parts.map.keyframes[0].frame_index == 7 and np.array_equal(parts.map.keyframes[0].T_WC, shifted(0.5))
    assert parts.points.total == H * W  # every pixel of the fake pointmap is above map.conf_threshold
    assert parts.log == ["start_keyframe"]


# -- lost --------------------------------------------------------------------------------------------------

def test_a_lost_frame_stays_at_the_last_tracked_pose_and_is_kept_for_tracking_again():
    parts = Parts()
    parts.maker.add(make_frame(0), shifted(1.0))
    parts.state.T_kf_prev = shifted(0.2)
    placed = parts.lost().frame(make_frame(1), 1, "too few inliers", 0.1, prediction="pyramid")
    assert placed.result.status == LOST and not placed.result.keyframe and placed.connect is None
    assert np.allclose(placed.result.T_WC, shifted(1.2)) and np.array_equal(placed.result.T_ref, shifted(0.2))
    assert parts.stats.lost_frames == 1 and parts.state.consecutive_lost == 1
    assert [lost.position for lost in parts.state.lost_recent] == [1]
    assert "on_lost" in parts.log


def test_too_many_lost_frames_in_a_row_re_anchor_on_a_keyframe_without_a_consecutive_edge():
    parts = Parts("keyframes.reinit_after_lost=2")
    parts.maker.add(make_frame(0), np.eye(4))
    lost = parts.lost()
    assert lost.frame(make_frame(1), 1, "lost", 0.1, prediction="p").connect is None
    placed = lost.frame(make_frame(2), 2, "lost", 0.1, prediction="p")
    assert placed.result.keyframe and placed.result.reference == 1
    assert placed.connect == AddedKeyframe(1, tracked=False)
    assert parts.state.consecutive_lost == 0 and parts.state.lost_recent == [] and parts.state.current == 1


def test_a_relocalisation_tracks_the_frames_lost_before_it_again_and_hands_back_their_new_results():
    # frame 1 is lost and refused; frame 2 relocalises at x = 3 m; frame 1 tracks again against it.
    parts = Parts(backend=True, relocs=[None, relocalisation(shifted(3.0))], tracks=[good(shifted(-0.1))])
    parts.maker.add(make_frame(0), np.eye(4))
    lost = parts.lost()
    lost.frame(make_frame(1), 1, "lost", 0.1, prediction="p1")
    placed = lost.frame(make_frame(2), 2, "lost", 0.2, prediction="p2")
    assert placed.result.status == RELOCALISED and placed.result.reference == 1
    assert placed.connect is not None and placed.connect.reloc is not None
    ((position, again),) = placed.retracked
    assert position == 1 and again.status == TRACKED and again.reference == 1
    assert np.allclose(again.T_WC, shifted(2.9)) and again.reason == "tracked again after relocalisation"
    assert (parts.stats.lost_frames, parts.stats.relocalisations, parts.stats.retracked_frames) == (1, 1, 1)
    assert parts.state.lost_recent == []
    # The backend's poses are read only after its work is joined, and relocalisation after the front end is told.
    assert parts.log[1:5] == ["join", "on_lost", "pose", "relocalise"]  # after the first keyframe's start


# -- revisit -----------------------------------------------------------------------------------------------

def _two_keyframes(*, tracks=(), reuses_keyframes=True) -> tuple[Parts, Revisits]:
    parts = Parts(tracks=tracks, reuses_keyframes=reuses_keyframes)
    parts.map.add(keyframe(0, np.eye(4)))
    parts.map.add(keyframe(1, shifted(0.05)))
    parts.state.current = 1
    return parts, Revisits(parts.cfg.keyframes, parts.frontend, parts.map, parts.poses, parts.state, parts.stats,
                           parts.timer)


def test_a_due_keyframe_reuses_an_existing_one_that_sees_the_frame():
    parts, revisits = _two_keyframes(tracks=[good(shifted(-0.01))])
    found = revisits.attempt(make_frame(5), "prediction", good(shifted(-0.05)), reference=1)
    assert found is not None
    revisit, track = found
    assert (revisit.tracked_against, revisit.reused) == (1, 0) and np.array_equal(track.T_kf, shifted(-0.01))
    # The reused keyframe's camera in the first one's: T_1f · T_0f⁻¹.
    assert np.allclose(revisit.T_tracked_reused, shifted(-0.04))
    assert parts.state.current == 0 and parts.stats.revisits == 1 and parts.log == ["track", "reuse_keyframe"]


def test_no_revisit_when_the_track_against_the_old_keyframe_is_weak_or_the_front_end_cannot_reuse():
    parts, revisits = _two_keyframes(tracks=[good(score=0.1)])
    assert revisits.attempt(make_frame(5), "prediction", good(), reference=1) is None
    assert parts.state.current == 1 and parts.stats.revisits == 0
    parts, revisits = _two_keyframes(reuses_keyframes=False)
    assert not revisits.enabled and revisits.attempt(make_frame(5), "prediction", good(), reference=1) is None
    assert parts.log == []


# -- map_entries -------------------------------------------------------------------------------------------

def _entries(parts: Parts, tmp_path=None) -> MapEntries:
    return MapEntries(parts.cfg.keyframes, parts.cfg.map, parts.frontend, parts.map, parts.points, parts.stats,
                      tmp_path)


def test_map_only_entries_keep_their_gap_and_skip_what_an_earlier_one_sees():
    parts = Parts("keyframes.map_only_min_gap=5", map_only=True)
    parts.map.add(keyframe(0, np.eye(4)))
    entries = _entries(parts)
    entries.maybe_add(make_frame(1), "p", good(), 0, np.eye(4))
    entries.maybe_add(make_frame(3), "p", good(), 0, shifted(0.5))  # 2 frames after the last: too soon
    assert [m.frame_index for m in parts.map.map_only] == [1] and parts.points.total == H * W
    entries.maybe_add(make_frame(9), "p", good(), 0, np.eye(4))  # where entry 1 already looks
    assert len(parts.map.map_only) == 1 and parts.stats.map_only_redundant == 1
    parts.frontend.map_only = False  # the front end sees nothing new in the frame
    entries.maybe_add(make_frame(20), "p", good(), 0, shifted(5.0))
    assert len(parts.map.map_only) == 1 and entries.spilled_entries == 0


def test_map_only_entries_spill_to_a_file_past_the_memory_share(tmp_path):
    parts = Parts("map.spill_after_mb=0", map_only=True)
    parts.map.add(keyframe(0, np.eye(4)))
    entries = _entries(parts, tmp_path)
    entries.maybe_add(make_frame(1), "p", good(), 0, np.eye(4))
    assert entries.spilled_entries == 1 and parts.map.map_only[0].image.spilled
    entries.close()


# -- resume ------------------------------------------------------------------------------------------------

class FakeLost:
    """`LostFrames.frame` as the resume window calls it: not relocalised, until ``placed_at``."""

    def __init__(self, placed_at: int | None = None):
        self.placed_at = placed_at

    def frame(self, frame, position, reason, score, prediction=None, reinit=True, strict=None):
        assert not reinit  # a resumed session's frames neither re-anchor nor guess
        status = RELOCALISED if frame.index == self.placed_at else LOST
        return Placed(StepResult(frame.index, frame.timestamp, shifted(1.0), status, status == RELOCALISED,
                                 reason=reason))


def _window(on_fail: str, placed_at: int | None) -> tuple[Parts, ResumeWindow]:
    parts = Parts("resume.window=3", f"resume.on_fail={on_fail}")
    parts.map.add(keyframe(0, np.eye(4)))
    parts.state.resume_left = 3
    return parts, ResumeWindow(parts.cfg.resume, FakeLost(placed_at), parts.maker, parts.state,
                               parts.stats)


def test_a_resumed_session_continues_from_the_frame_that_relocalised():
    parts, window = _window("stop", placed_at=2)
    assert window.frame(make_frame(1), 0).result.status == LOST and parts.state.resume_left == 2
    assert window.frame(make_frame(2), 1).result.status == RELOCALISED
    assert parts.state.resume_left == 0 and parts.stats.relocalised_at == 2


def test_a_resume_window_without_a_relocalisation_stops_or_starts_a_new_map():
    parts, window = _window("stop", placed_at=None)
    window.frame(make_frame(1), 0)
    window.frame(make_frame(2), 1)
    with pytest.raises(ResumeError, match="resume.window = 3"):
        window.frame(make_frame(3), 2)
    parts, window = _window("new_map", placed_at=None)
    for i in (1, 2):
        window.frame(make_frame(i), i - 1)
    placed = window.frame(make_frame(3), 2)
    assert placed.result.keyframe and placed.connect == AddedKeyframe(1, tracked=False)
    assert np.array_equal(parts.map.keyframes[1].T_WC, shifted(1.0)) and parts.stats.relocalised_at is None


# -- the loop ----------------------------------------------------------------------------------------------

def _calls_per_frame(log: list) -> list[list[str]]:
    """The log split at each frame's first call (``predict`` for a tracked frame; the first keyframe's own)."""
    frames: list[list[str]] = [[]]
    for call in log:
        if call == "predict":
            frames.append([])
        frames[-1].append(call)
    return frames


def test_the_loop_runs_front_end_then_decision_then_backend(monkeypatch):
    log: list = []
    # Frame 1 tracks, frame 2 asks for a keyframe, frame 3 is lost, frame 4 is lost and relocalises, and frame 3
    # then tracks again against frame 4's keyframe.
    frontend = FakeFrontEnd(log, tracks=[good(shifted(0.01)), good(shifted(0.02), score=0.3), BAD, BAD, good()])
    backends = []

    def fake_backend(cfg, frontend, kmap, *args, **kwargs):
        backends.append(FakeBackend(log, kmap, relocs=[None, relocalisation(shifted(0.5))]))
        return backends[-1]

    monkeypatch.setattr(loop_module, "Backend", fake_backend)
    cfg = load_config(None, ["model.name=sensor", "backend.enabled=true", "retrieval.enabled=false"])
    predictor = SimpleNamespace(needs_ground_truth=False, name="fake")
    pipeline = Pipeline(cfg, torch.device("cpu"), predictor=predictor, frontend=frontend)
    results = [pipeline.step(make_frame(i)) for i in range(5)]
    assert [r.status for r in results] == ["init", TRACKED, TRACKED, LOST, RELOCALISED]
    assert [r.keyframe for r in results] == [True, False, True, False, True]
    first, tracked, new_keyframe, lost, relocalised = _calls_per_frame(log)
    assert first == ["start_keyframe", "add_keyframe"]
    assert tracked == ["predict", "scale", "track", "decide", "pose", "update_keyframe"]
    # The backend is asked for nothing before the front end has tracked the frame and the rule decided.
    assert new_keyframe == ["predict", "scale", "track", "decide", "join", "pose", "start_keyframe", "add_keyframe"]
    assert lost == ["predict", "scale", "track", "join", "on_lost", "pose", "relocalise"]
    assert relocalised[:7] == ["predict", "scale", "track", "join", "on_lost", "pose", "relocalise"]
    assert relocalised[7:] == ["start_keyframe", "track", "pose", "add_keyframe"]  # frame 3 tracked again
    assert pipeline.results[3].status == TRACKED and pipeline.results[3].reference == 2
    assert (pipeline.stats.lost_frames, pipeline.stats.relocalisations, pipeline.stats.retracked_frames) == (1, 1, 1)
    assert not isinstance(pipeline, (LostFrames, Revisits, MapEntries))  # parts it calls, not base classes
