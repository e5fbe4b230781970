"""The two front ends behind the pipeline's predict → scale → track → decide → map stages.

`IcpFrontEnd` serves the ``sensor`` predictor: its "prediction" is the frame's depth pyramid and it
tracks by point-to-plane ICP. `PointmapFrontEnd` serves two-view predictors (``oracle``, ``pow3r``):
a pass F(I^f, I^k), the scale site, projective matching and the Sim(3) solve, fusion by Eq. 2.
Both expose the same small interface, so the pipeline does not know which it drives.
"""

from __future__ import annotations

from collections import deque
from typing import Literal

import numpy as np
import torch

from ..config import (Config, FeaturePoseConfig, GeometryPoseConfig, IcpConfig, KeyframeConfig, MatchingConfig,
                      SitesConfig, TrackingConfig)
from ..device import open3d_device
from ..geometry.depth_noise import DepthNoise
from ..geometry.umeyama import umeyama
from ..errors import TrajectoryError
from ..frames import Frame
from ..types import PairPass, Pointmap, Track
from ..geometry.pointmap import depth_scale_factor, fuse_most_confident
from ..geometry.pose_agreement import disagreement_px, photometric_agreement, sample_intensity, sample_points
from ..mapping.keyframes import Keyframe
from ..models.base import PairPredictor, Predictor, is_pair_predictor
from ..retrieval.features import LocalFeatures
from ..retrieval.relative_pose import relative_pose
from .geometry_pose import GeometryFeatures, describe_geometry, geometric_pose
from .icp import DepthPyramid, ProjectiveIcp
from .pointmap_tracker import PointmapTracker
from .protocols import FrontEnd
from .sensor_tracking import AGREEMENT_STRIDE, SensorFrame, SensorTracker


# Points used to align two views of one keyframe for a relative pose (plenty for 6 DoF, cheap on a CPU).
RELATIVE_POSE_POINTS = 20000
# Keyframe depth pyramids kept for loop verification (~6 MB each at 512×384): the same recent keyframes are
# candidates for several new keyframes in a row.
PYRAMID_CACHE = 8


class IcpFrontEnd:
    """Sensor depth tracked by coarse-to-fine point-to-plane ICP against the keyframe's depth."""

    # Capabilities (see `pow3rmap.tracking.protocols`).
    two_view = False
    learned_confidence = False  # C is a valid-depth indicator: the backend weights matches by q ≡ 1
    metric_depth = True  # sensor depth: the backend holds every keyframe's scale at 1 (backend.scale auto)
    needs_initial_pose = True  # keyframe pairs are matched from a relative pose (no two-view pass)
    solve_policy: Literal["every_keyframe", "on_loop"] = "on_loop"  # consecutive edges already hold the ICP estimates: a solve would only re-fit them
    pixel_stride = 4  # CPU users would otherwise wait seconds per loop closure; 12k correspondences remain
    correspondences = 1024  # per edge direction (7 DoF each)
    reuses_keyframes = True  # a keyframe's target is its sensor depth, as good at a revisit as when it was made

    def __init__(self, icp: IcpConfig, feature_pose: FeaturePoseConfig, keyframe_rule: KeyframeConfig,
                 device: torch.device, predictor: Predictor, geometry: GeometryPoseConfig | None = None,
                 noise: DepthNoise | None = None):
        self.icp_cfg, self.feature_pose = icp, feature_pose
        self.keyframe_rule = keyframe_rule  # the keyframe and map-only criteria (config section ``keyframes``)
        self.geometry = geometry if geometry is not None else GeometryPoseConfig()
        self.predictor = predictor
        self.icp = ProjectiveIcp(icp, open3d_device(device), noise)
        self.tracker = SensorTracker(self.icp, feature_pose, keyframe_rule.min_overlap, self.geometry)
        self._keyframe: SensorFrame | None = None
        self._recent: deque[Keyframe] = deque(maxlen=icp.model_keyframes)  # the local model's keyframes
        self._pyramids: dict[int, tuple[Frame, DepthPyramid]] = {}  # a few keyframes' pyramids (loop candidates recur)
        self._geometries: dict[int, tuple[Frame, GeometryFeatures]] = {}  # the same for geometric features

    @property
    def concurrent_backend(self) -> bool:
        """No network anywhere; tracking against the keyframe alone reads no world pose (a local model renders
        the recent keyframes at their world poses, which a solve moves)."""
        return self.icp_cfg.target == "keyframe"

    def fresh_pointmap(self, frame: Frame) -> Pointmap:
        return self.predictor.keyframe_pointmap(frame)

    def start_keyframe(self, frame: Frame, prediction=None, pointmap: Pointmap | None = None) -> Pointmap:
        """The pointmap of a frame that becomes a keyframe; remembers its pyramid as the ICP target."""
        self._keyframe = prediction if prediction is not None else self.predict(frame, None)
        return pointmap if pointmap is not None else self.fresh_pointmap(frame)

    def keyframe_features(self):
        """SIFT of the current keyframe for the feature pose (computed now if tracking has not yet needed it;
        retrieval indexes the strongest of them, so a keyframe is described once), or None when the feature
        pose is off."""
        if self.feature_pose.when == "never":
            return None
        return self._keyframe.sift(self.feature_pose.max_features)

    def summary(self) -> dict:
        """summary.json ``tracking``: what the feature check did."""
        return {"tracking": self.tracker.counts.as_dict()}

    def frame_features(self, prediction):
        """The frame's SIFT when tracking computed it (a lost frame's relocalisation reuses it), else None."""
        return prediction.features if isinstance(prediction, SensorFrame) else None

    def pair_pass(self, kf_i: Keyframe, kf_j: Keyframe, T_ij: np.ndarray, pixels: torch.Tensor | None = None) -> PairPass:
        """No network: keyframe j's sensor points moved into camera i by the current estimate T_ij (only the
        flat ``pixels`` of j when given: the backend keeps a grid of them)."""
        X_i, C_i = kf_i.pointmap.X, kf_i.pointmap.C  # each read once: a sensor keyframe rebuilds them from its depth
        X_jj, C_jj = kf_j.pointmap.X, kf_j.pointmap.C
        T = torch.as_tensor(T_ij, dtype=X_jj.dtype, device=X_jj.device)
        X_j, C_j = X_jj.reshape(-1, 3), C_jj.reshape(-1)
        if pixels is not None:
            X_j, C_j = X_j[pixels], C_j[pixels]
        X_ji = X_j @ T[:3, :3].T + T[:3, 3]
        X_ji = torch.where(C_j[:, None] > 0, X_ji, torch.zeros_like(X_ji))  # no depth, no point
        if pixels is None:
            X_ji, C_j = X_ji.reshape(X_jj.shape), C_jj
        K = torch.as_tensor(kf_i.K, dtype=X_i.dtype, device=X_i.device)
        return PairPass(X_i, C_i, X_ji, C_j, K=K, pixels=pixels)  # sensor points lie on their pixel rays

    def relative_pose(self, kf_c: Keyframe, kf_k: Keyframe, features_c=None, features_k=None) -> np.ndarray | None:
        """T_ck from feature matches + depth (PnP RANSAC), refined by ICP; None when either fails. Where either
        keyframe has too little texture (`low_texture`), the guess comes from the geometry (FPFH RANSAC).

        The keyframes' own SIFT (``feature_pose.max_features``, kept with the keyframe) are matched when they
        exist: the retrieval's 300 strongest leave too few inliers between views far apart, which is where
        loop closure matters."""
        features_c = kf_c.features if kf_c.features is not None else features_c
        features_k = kf_k.features if kf_k.features is not None else features_k
        guess = None
        if features_c is not None and features_k is not None:
            sift = relative_pose(features_c, kf_c.frame, features_k, kf_k.frame,
                                 min_inliers=self.feature_pose.min_inliers)
            guess = None if sift is None else sift.T_ab
        textureless = features_c is None or features_k is None or self.low_texture(features_c) or \
            self.low_texture(features_k)
        geometric = False
        if guess is None and self.geometry.enabled and textureless:  # too little texture: the geometry alone
            pose = geometric_pose(self._geometric(kf_c.frame), self._geometric(kf_k.frame), self.geometry)
            guess, geometric = (None, False) if pose is None else (pose.T_ab, True)
        if guess is None:
            return None
        # Every source pixel (icp.source_stride is for tracking): a loop edge moves the whole graph.
        r = self.icp.align(self._pyramid(kf_k.frame), self._pyramid(kf_c.frame), guess, stride=1)
        if not r.ok:
            return None
        return self._weigh_geometric(kf_c, kf_k, r.T_target_source) if geometric else r.T_target_source

    def _weigh_geometric(self, kf_c: Keyframe, kf_k: Keyframe, T_geometric: np.ndarray) -> np.ndarray | None:
        """A geometric T_ck (refined) against ICP from the current poses, as the feature check weighs one
        (`SensorTracker._colour_decides`): the faces of a symmetric scene register onto each other as well as onto
        themselves, so where the two disagree the pose whose colour agrees better stands (the geometric one where
        the colour cannot tell). None when ICP from the current poses fails and they disagree: the candidate
        came from those poses, and a geometric pose with nothing beside it is not enough for an edge that
        moves the map (on the cabinet every such pose put the keyframe on another face of the box)."""
        if not self.geometry.colour_decides:
            return T_geometric
        T_now = np.linalg.inv(kf_c.T_WC) @ kf_k.T_WC
        r = self.icp.align(self._pyramid(kf_k.frame), self._pyramid(kf_c.frame), T_now, stride=1)
        frame, K = kf_k.frame, kf_c.frame.K
        points = sample_points(frame.depth, frame.K, AGREEMENT_STRIDE)
        if r.ok and disagreement_px(points, K, r.T_target_source, T_geometric) <= self.feature_pose.agree_px:
            return T_geometric
        if not r.ok:
            return None
        grey = sample_intensity(frame.rgb, frame.depth, AGREEMENT_STRIDE)
        now_colour, geometry_colour = (
            photometric_agreement(points, grey, kf_c.frame.depth, kf_c.frame.rgb, K, T, self.icp_cfg.gate)
            for T in (r.T_target_source, T_geometric))
        return r.T_target_source if now_colour > geometry_colour else T_geometric

    def low_texture(self, features) -> bool:
        """Does a keyframe or lost frame with these SIFT features have too little texture for retrieval (fewer
        than ``geometry_pose.min_texture``)? Then the backend takes its candidates from the poses. False when
        the features were not computed (``feature_pose.when: never``) or geometric registration is off."""
        return self.geometry.enabled and features is not None and len(features) < self.geometry.min_texture

    def _geometric(self, frame: Frame) -> GeometryFeatures:
        """The frame's geometric features: the current keyframe's when computed, else cached like pyramids
        (4× as many: a fortieth of a pyramid's memory each)."""
        if self._keyframe is not None and frame is self._keyframe.frame:
            return self._keyframe.geometric(self.geometry)
        return _cached(self._geometries, frame, 4 * PYRAMID_CACHE, lambda: describe_geometry(frame, self.geometry))

    def _pyramid(self, frame: Frame):
        """The current keyframe's pyramid when ``frame`` is its frame (loop candidates are verified against
        the new keyframe), else one built now."""
        if self._keyframe is not None and frame is self._keyframe.frame:
            return self._keyframe.pyramid
        return _cached(self._pyramids, frame, PYRAMID_CACHE, lambda: self.icp.pyramid(frame.depth, frame.K))

    def predict(self, frame: Frame, keyframe: Keyframe | None) -> SensorFrame:
        return SensorFrame(frame, self.icp.pyramid(frame.depth, frame.K))

    def scale(self, prediction, frame: Frame):
        return prediction  # sensor depth is metric

    def track(self, prediction: SensorFrame, keyframe: Keyframe, T_kf_init: np.ndarray,
              T_kf_prev: np.ndarray) -> Track:
        """ICP from the motion prior (and from the last frame's pose ``T_kf_prev``), checked by the feature
        pose (`SensorTracker`)."""
        model = None
        if self.icp_cfg.target == "local_model":
            if not self._recent or self._recent[-1] is not keyframe:
                self._recent.append(keyframe)
            model = (list(self._recent), keyframe)
        assert self._keyframe is not None, "start_keyframe comes first"  # the pipeline starts with a keyframe
        r, verified = self.tracker.track(prediction, self._target(keyframe), T_kf_init, T_kf_prev, model)
        return Track(r.T_target_source, r.ok, r.reason, r.inlier_fraction, verified=verified)

    def is_new_keyframe(self, track: Track) -> bool:
        return track.score < self.keyframe_rule.min_overlap

    def update_keyframe(self, keyframe: Keyframe, track: Track) -> None:
        """ICP-tracked frames add nothing to the keyframe."""

    def on_lost(self) -> None:
        """ICP keeps no per-frame state."""

    def release_caches(self) -> None:
        """The loop candidates' pyramids and geometric features (~7 MB a pyramid)."""
        self._pyramids.clear()
        self._geometries.clear()

    def caches(self) -> list[tuple[object, int]]:
        """(owner, bytes) of what the caches hold now: the current keyframe's pyramid, the loop candidates'
        pyramids and geometric features, for the memory ledger (`tools.memory_ledger`)."""
        held: list[tuple[object, int]] = []
        if self._keyframe is not None:
            held.append((self._keyframe.pyramid, self._keyframe.pyramid.nbytes))
        held += [(pyramid, pyramid.nbytes) for _frame, pyramid in self._pyramids.values()]
        held += [(g, g.nbytes) for _frame, g in self._geometries.values()]
        return held

    def reuse_keyframe(self, keyframe: Keyframe) -> None:
        """The keyframe's pyramid (cached, or built again from its depth) becomes the ICP target."""
        self._keyframe = self._target(keyframe)

    def wants_map_only(self, track: Track) -> bool:
        """Its ICP overlap says the frame sees what its keyframe does not (``keyframes.min_overlap`` <= overlap
        < ``keyframes.map_only_overlap``)."""
        rule = self.keyframe_rule
        return rule.map_only and rule.min_overlap <= track.score < rule.map_only_overlap

    def map_only_pointmap(self, frame: Frame, prediction) -> Pointmap:
        """The frame's back-projected sensor depth."""
        return self.fresh_pointmap(frame)

    def _target(self, keyframe: Keyframe) -> SensorFrame:
        """The ICP target of ``keyframe``: the current keyframe's, or one from its frame (cached pyramid, the
        keyframe's own SIFT)."""
        if self._keyframe is not None and self._keyframe.frame is keyframe.frame:
            return self._keyframe
        features = keyframe.features if isinstance(keyframe.features, LocalFeatures) else None
        return SensorFrame(keyframe.frame, self._pyramid(keyframe.frame), features)


class PointmapFrontEnd:
    """Two-view passes, the scale site, projective matching and Sim(3) tracking (paper Sec. III-B–D)."""

    # Capabilities (see `pow3rmap.tracking.protocols`).
    two_view = True
    learned_confidence = True  # the backend's Q = φ(√(C·C)) of Eq. 7
    metric_depth = False  # predictions up to a scale per pass: the backend optimises Sim(3) (the paper)
    needs_initial_pose = False  # a two-view pass relates any two keyframes by itself
    solve_policy: Literal["every_keyframe", "on_loop"] = "every_keyframe"  # the paper
    pixel_stride = 1  # every pixel (the paper)
    correspondences = 8192  # per edge direction: per-pixel network noise wants more averaging than sensor depth
    concurrent_backend = False  # edges are network passes, and the network is tracking's
    reuses_keyframes = False  # a revisit check would cost a network pass per candidate keyframe

    def __init__(self, sites: SitesConfig, keyframe_rule: KeyframeConfig, tracking: TrackingConfig,
                 matching: MatchingConfig, predictor: PairPredictor):
        self.sites = sites
        self.keyframe_rule = keyframe_rule  # the keyframe and map-only criteria (config section ``keyframes``)
        self.predictor = predictor
        self.tracker = PointmapTracker(tracking, matching)

    def fresh_pointmap(self, frame: Frame) -> Pointmap:
        """The predictor's single-view pass, scaled by the scale site."""
        pm = self.predictor.keyframe_pointmap(frame)
        if self.sites.scale:
            pm = Pointmap(X=pm.X * depth_scale_factor(pm.X, self._depth(frame, pm.X), self.sites.scale_min_pixels),
                          C=pm.C, rgb=pm.rgb)
        return pm

    def start_keyframe(self, frame: Frame, prediction=None, pointmap: Pointmap | None = None) -> Pointmap:
        self.tracker.reset()
        if pointmap is not None:
            return pointmap
        if prediction is not None:  # a tracked frame: its own self-view X^f_f of the (scaled) pass
            return Pointmap(X=prediction.X_ii, C=prediction.C_ii, rgb=self._rgb(frame, prediction.X_ii.device))
        return self.fresh_pointmap(frame)  # a fresh start

    def pair_pass(self, kf_i: Keyframe, kf_j: Keyframe, T_ij: np.ndarray | None = None, pixels=None) -> PairPass:
        """The scaled pass F(I^i, I^j) (the pose estimate is not needed: the network relates the views; the
        network predicts every pixel, so ``pixels`` is ignored)."""
        pred = self.scale(self.predictor.predict_pair(kf_i.frame, kf_j.frame), kf_i.frame)
        return PairPass(pred.X_ii, pred.C_ii, pred.X_ji, pred.C_ji)

    def relative_pose(self, kf_c: Keyframe, kf_k: Keyframe, features_c=None, features_k=None) -> np.ndarray | None:
        """T_ck from one pass F(I^c, I^k): k's points in both cameras (X_jj, X_ji), rigidly aligned."""
        pred = self.scale(self.predictor.predict_pair(kf_c.frame, kf_k.frame), kf_c.frame)
        usable = ((pred.C_ji > 0) & (pred.C_jj > 0) & torch.isfinite(pred.X_ji).all(-1)
                  & torch.isfinite(pred.X_jj).all(-1)).reshape(-1)
        idx = torch.nonzero(usable)[:, 0]
        idx = idx[:: max(1, idx.numel() // RELATIVE_POSE_POINTS)]
        src = pred.X_jj.reshape(-1, 3)[idx].double().cpu().numpy()
        dst = pred.X_ji.reshape(-1, 3)[idx].double().cpu().numpy()
        try:
            R, t, _ = umeyama(src, dst, with_scale=False)
        except TrajectoryError:  # fewer than three usable points, or degenerate ones
            return None
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        return T

    def predict(self, frame: Frame, keyframe: Keyframe):
        return self.predictor.predict_pair(frame, keyframe.frame)

    def scale(self, prediction, frame: Frame):
        if not self.sites.scale:
            return prediction
        s = depth_scale_factor(prediction.X_ii, self._depth(frame, prediction.X_ii), self.sites.scale_min_pixels)
        return prediction.scaled(s)

    def track(self, prediction, keyframe: Keyframe, T_kf_init: np.ndarray, T_kf_prev: np.ndarray) -> Track:
        """Sim(3) tracking from ``T_kf_init`` (the Gauss-Newton solve converges from far; ``T_kf_prev`` unused)."""
        r = self.tracker.track(prediction, keyframe, T_kf_init)
        return Track(r.T_kf, r.ok, r.reason, r.omega, r.X_kk, r.C_kk)

    def is_new_keyframe(self, track: Track) -> bool:
        return track.score < self.keyframe_rule.omega_threshold

    def update_keyframe(self, keyframe: Keyframe, track: Track) -> None:
        """Eq. 2: per pixel, the keyframe keeps the most confident prediction it has received."""
        pm = keyframe.pointmap
        assert track.X_kk is not None and track.C_kk is not None  # `track` sets them on every Track it makes
        X, C = fuse_most_confident(pm.X, pm.C, track.X_kk, track.C_kk)
        keyframe.pointmap = Pointmap(X=X, C=C, rgb=pm.rgb)

    def keyframe_features(self):
        """None: retrieval describes two-view keyframes itself (tokens or SIFT)."""
        return None

    def low_texture(self, features) -> bool:
        """False: a two-view pass relates views without texture, and retrieval on its tokens decides."""
        return False

    def frame_features(self, prediction):
        return None

    def summary(self) -> dict:
        return {}

    def on_lost(self) -> None:
        """A lost frame's matches are no warm start for the next one: start from the identity again."""
        self.tracker.reset()

    def release_caches(self) -> None:
        """Nothing: the predictor's token cache is a few frames' worth."""

    def caches(self) -> list[tuple[object, int]]:
        """Nothing held to go faster (see `release_caches`)."""
        return []

    def reuse_keyframe(self, keyframe: Keyframe) -> None:
        """The last pass's matches are no warm start against another keyframe (not called: no reuse yet)."""
        self.tracker.reset()

    def wants_map_only(self, track: Track) -> bool:
        """ω_k says the frame overlaps its keyframe only partly."""
        rule = self.keyframe_rule
        return rule.map_only and rule.omega_threshold <= track.score < rule.map_only_omega

    def map_only_pointmap(self, frame: Frame, prediction) -> Pointmap:
        """The frame's (scaled) self-view pointmap."""
        return Pointmap(X=prediction.X_ii, C=prediction.C_ii, rgb=self._rgb(frame, prediction.X_ii.device))

    @staticmethod
    def _depth(frame: Frame, like: torch.Tensor) -> torch.Tensor:
        return frame.on(like.device).depth.to(like.dtype)

    @staticmethod
    def _rgb(frame: Frame, device: torch.device) -> torch.Tensor:
        return frame.on(device).rgb


def _cached(cache: dict, frame: Frame, limit: int, build):
    """What ``build()`` makes for ``frame``, kept in ``cache`` (id(frame) → (frame, value), most recently used
    last, at most ``limit`` entries); the frame is kept with its value so a reused id is never mistaken."""
    key = id(frame)
    entry = cache.pop(key, None)
    if entry is None or entry[0] is not frame:
        entry = (frame, build())
    cache[key] = entry
    while len(cache) > limit:
        cache.pop(next(iter(cache)))
    return entry[1]


def make_frontend(cfg: Config, device: torch.device, predictor: Predictor) -> FrontEnd:
    """The front end for the predictor, built from the sections it reads: two-view tracking when the predictor
    runs two-view passes, else ICP."""
    if is_pair_predictor(predictor):
        return PointmapFrontEnd(cfg.sites, cfg.keyframes, cfg.tracking, cfg.matching, predictor)
    return IcpFrontEnd(cfg.icp, cfg.feature_pose, cfg.keyframes, device, predictor, cfg.geometry_pose,
                       DepthNoise.from_config(cfg.depth_noise))
