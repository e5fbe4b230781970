"""Sensor front end tracking: point-to-plane ICP, checked and restarted by a feature-based pose.

ICP converges only from a start inside its basin. From the motion prior that holds at 30 Hz with slow
motion; after a gap, a jump or at a low frame rate it can converge to a wrong pose that still explains
most pixels (tens of centimetres off across a gap on TUM fr1/rpy and on the 7-Scenes kitchen at stride 16:
docs/performance.md §Figures behind the code), and nothing in ICP's own residuals tells. A second, independent
pose does: SIFT matches between the frame and its keyframe, lifted by the frame's depth, give a PnP RANSAC pose
(`retrieval.relative_pose`) whose error is far inside ICP's basin.

Per frame (``feature_pose.when: suspect``, the default):

1. ICP from the motion prior; when it is lost or would make a keyframe, a second ICP from the last
   frame's pose (a wrong velocity after a gap sends the first one astray); the better one is kept.
2. A frame is *suspect* when ICP is lost or its overlap is below ``keyframes.min_overlap``: those are the
   frames furthest from their keyframe, where the start is worst, and every wrong track we measured was
   one of them. Only suspect frames pay for SIFT (a large share of a frame's time on a CPU), so at 30 Hz it
   runs on the few frames that become keyframes, whose SIFT the retrieval needs anyway.
3. The feature pose. None ("not enough support": too few matches with depth, or RANSAC inliers) leaves
   the decision to ICP, which must then clear ``unverified_min_overlap`` (0.5). Otherwise, when ICP's pose lands the frame's points within ``agree_px`` of the
   feature pose's, ICP stands; else ICP is restarted from the feature pose and kept if it converges and
   agrees; else the frame is lost (and relocalisation tries it against the map). A frame whose two poses
   disagree is never tracked silently.

``always`` checks every frame, ``lost`` only lost frames, ``never`` not at all (ICP alone, as before).

Where SIFT has too little support (no texture), the check's pose comes from the geometry instead
(`geometry_pose`: FPFH + RANSAC, refined by ICP), so a textureless frame is checked like any other; geometry
alone is ambiguous in symmetric scenes, so where the two ICP minima disagree the colour decides (`_colour_decides`). A frame
whose geometry leaves pose directions unconstrained (one plane, two planes: the eigenvalues of the
point-to-plane normal matrix) is always checked; when neither colour nor geometry can pose it, its ICP pose
is kept but marked unverified (counted and warned), never passed off as tracked.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import logging

from ..config import FeaturePoseConfig, GeometryPoseConfig
from ..frames import Frame
from ..geometry.pose_agreement import disagreement_px, photometric_agreement, sample_intensity, sample_points
from ..mapping.keyframes import Keyframe
from ..retrieval.features import LocalFeatures, extract_sift
from ..retrieval.relative_pose import relative_pose
from .geometry_pose import (Conditioning, GeometryFeatures, describe_geometry, geometric_pose,
                            pyramid_conditioning)
from .icp import DepthPyramid, IcpResult, ProjectiveIcp
from .local_model import local_model_depth

log = logging.getLogger(__name__)

# Every 8th pixel of the frame's depth (~3000 points at 512×384) measures the disagreement of two poses.
AGREEMENT_STRIDE = 8
# Coarsest-level iterations × this for a start without a velocity: the default 10 stop short of ICP's own
# minimum in the kitchen's fastest rotation at stride 4, 20 reach it (docs/sensor_tracking.md §Fast rotation).
WIDE_START = 2


@dataclass
class SensorFrame:
    """The sensor front end's per-frame "prediction": the frame, its ICP pyramid, and (once computed) its
    SIFT, its geometric features and the conditioning of its geometry."""

    frame: Frame
    pyramid: DepthPyramid
    features: LocalFeatures | None = None
    geometry: GeometryFeatures | None = None
    conditioning: Conditioning | None = None

    def sift(self, max_features: int) -> LocalFeatures:
        if self.features is None:
            self.features = extract_sift(self.frame, max_features)
        return self.features

    def geometric(self, cfg: GeometryPoseConfig) -> GeometryFeatures:
        if self.geometry is None:
            self.geometry = describe_geometry(self.frame, cfg)
        return self.geometry

    def conditioned(self, weak_ratio: float) -> Conditioning:
        """The conditioning of the frame's coarsest pyramid level (ICP's first and widest basin)."""
        if self.conditioning is None:
            p = self.pyramid
            self.conditioning = pyramid_conditioning(p.vertex(p.levels - 1), p.normal(p.levels - 1), weak_ratio)
        return self.conditioning


@dataclass
class TrackingCounts:
    """What the feature check did over a run (summary.json ``tracking``)."""

    feature_checks: int = 0  # frames whose feature pose was computed
    agreed: int = 0  # ICP's pose agreed with the feature pose
    restarted: int = 0  # ICP disagreed (or was lost) and converged from the feature pose instead
    rejected: int = 0  # neither ICP agreed with the feature pose: the frame was lost
    not_enough_support: int = 0  # too few feature matches or inliers: ICP alone decided
    unverified_lost: int = 0  # of those, lost: ICP's overlap too small to trust without a check
    icp_retries: int = 0  # second ICP from the last frame's pose
    geometric_poses: int = 0  # feature checks posed from the geometry (SIFT had too little support)
    geometry_overruled: int = 0  # of those, ICP disagreed and stood: its pose agrees better with the colour
    degenerate: int = 0  # frames whose geometry leaves pose directions unconstrained (one or two planes)
    degenerate_unverified: int = 0  # of those, no pose from colour or geometry: written as unverified

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class SensorTracker:
    """Frame → keyframe ICP with the feature check of the module docstring."""

    def __init__(self, icp: ProjectiveIcp, cfg: FeaturePoseConfig, min_overlap: float,
                 geometry: GeometryPoseConfig | None = None):
        self.icp = icp
        self.cfg = cfg
        self.geometry = geometry if geometry is not None else GeometryPoseConfig()
        self.min_overlap = min_overlap
        self.counts = TrackingCounts()

    def track(self, source: SensorFrame, target: SensorFrame, T_init: np.ndarray, T_prev: np.ndarray,
              model: tuple[list[Keyframe], Keyframe] | None = None) -> tuple[IcpResult, bool]:
        """T_target_source of frame ``source`` against keyframe ``target`` from the motion prior ``T_init``
        and the last frame's pose ``T_prev`` (both (4, 4), source → target): the ICP result that stands
        (``ok`` False: lost, with its reason), and whether its pose is verified (False: the geometry leaves
        directions unconstrained and neither colour nor geometry could check it). ``model``: (keyframes,
        current keyframe) to render a local model from (``icp.target: local_model``) for the first alignment."""
        r = self._align_model(source, target, T_init, *model) if model else None
        if r is None or not r.ok:
            # Without a velocity (a track's first frame, after a keyframe whose motion is unknown) the start is
            # the last pose itself: the coarsest level gets WIDE_START times its iterations to get there.
            wide = WIDE_START if np.array_equal(T_init, T_prev) else 1
            r = self.icp.align(source.pyramid, target.pyramid, T_init, coarse_factor=wide)
        if self._suspect(r) and not np.array_equal(T_init, T_prev):
            self.counts.icp_retries += 1
            retry = self.icp.align(source.pyramid, target.pyramid, T_prev)
            if retry.ok and (not r.ok or retry.inlier_fraction > r.inlier_fraction):
                r = retry
        degenerate = self._degenerate(source)
        if not self._wants_features(r) and not degenerate:
            return r, True
        if self.cfg.when == "never":
            return (self._unverified(source, r), False) if r.ok else (r, True)
        self.counts.feature_checks += 1
        T_feature, refined, trusted = self._feature_pose(source, target)
        if refined is not None:
            decided = self._colour_decides(source, target, r, refined)
            if decided is not None:
                return decided, True
            if not trusted:  # a near-degenerate view's geometric pose only counts where the colour backs it
                T_feature = None
        if T_feature is None:
            self.counts.not_enough_support += 1
            if r.ok and r.inlier_fraction < self.cfg.unverified_min_overlap:
                self.counts.unverified_lost += 1
                why = (f"not enough feature support to verify ICP at {r.inlier_fraction:.0%} overlap "
                       f"(< feature_pose.unverified_min_overlap {self.cfg.unverified_min_overlap:g})")
                return IcpResult(r.T_target_source, r.inlier_fraction, r.rmse, ok=False, reason=why), True
            if degenerate and r.ok:
                return self._unverified(source, r), False
            return r, True
        return self._checked(source, target, r, T_feature), True

    def _checked(self, source: SensorFrame, target: SensorFrame, r: IcpResult, T_feature: np.ndarray) -> IcpResult:
        """ICP's result against an independent pose ``T_feature``: it stands when they agree, else ICP restarts
        from the feature pose, else the frame is lost."""
        points = sample_points(source.frame.depth, source.frame.K, AGREEMENT_STRIDE)
        K = target.frame.K
        apart = disagreement_px(points, K, r.T_target_source, T_feature)
        if r.ok and apart <= self.cfg.agree_px:
            self.counts.agreed += 1
            return r
        restart = self.icp.align(source.pyramid, target.pyramid, T_feature)
        apart_restart = disagreement_px(points, K, restart.T_target_source, T_feature)
        if restart.ok and apart_restart <= self.cfg.agree_px:
            self.counts.restarted += 1
            return restart
        if not r.ok and not restart.ok:
            return r  # ICP failed from every start: lost for ICP's own reason
        self.counts.rejected += 1
        # The disagreement of the poses ICP converged to (a lost ICP's pose says nothing): each is beyond agree_px,
        # or it would have stood above.
        converged = [px for px, result in ((apart, r), (apart_restart, restart)) if result.ok]
        why = (f"ICP and feature poses disagree by {min(converged):.0f} px "
               f"(> feature_pose.agree_px {self.cfg.agree_px:g})")
        return IcpResult(r.T_target_source, r.inlier_fraction, r.rmse, ok=False, reason=why)

    def _colour_decides(self, source: SensorFrame, target: SensorFrame, r: IcpResult,
                        refined: IcpResult) -> IcpResult | None:
        """ICP's pose ``r`` against a geometric one (``refined``: ICP from the RANSAC pose, ok): ``r`` when they
        agree; else the one the colour backs, or None to leave it to `_checked`'s restart (a well-conditioned
        view) or to ICP alone (a near-degenerate one). A geometric pose is itself an ICP minimum, so a restart
        from it confirms it without being independent of ICP, and geometry alone is ambiguous where the scene
        is symmetric (the faces of a box look alike): the pose under which the two images' grey levels correlate
        better stands (a lost ICP's never), if its ICP overlap is what ICP alone needs to stand without a check
        (``feature_pose.unverified_min_overlap``: on blurred frames both poses are wrong, and explain less).
        Flat grey cannot tell (None)."""
        frame = source.frame
        points = sample_points(frame.depth, frame.K, AGREEMENT_STRIDE)
        if r.ok and disagreement_px(points, target.frame.K, r.T_target_source,
                                    refined.T_target_source) <= self.cfg.agree_px:
            self.counts.agreed += 1
            return r
        if not self.geometry.colour_decides:
            return None
        grey = sample_intensity(frame.rgb, frame.depth, AGREEMENT_STRIDE)
        icp_colour, geometry_colour = (
            photometric_agreement(points, grey, target.frame.depth, target.frame.rgb, target.frame.K, T,
                                  self.icp.cfg.gate) if ok else -np.inf
            for T, ok in ((r.T_target_source, r.ok), (refined.T_target_source, True)))
        enough = self.cfg.unverified_min_overlap  # what ICP alone must explain to stand without a check
        if geometry_colour > icp_colour and refined.inlier_fraction >= enough:
            self.counts.restarted += 1
            return refined
        if icp_colour > geometry_colour and r.inlier_fraction >= enough:
            self.counts.geometry_overruled += 1
            return r
        return None  # NaN (the colour cannot tell), or the pose it backs explains too little of the frame

    def _feature_pose(self, source: SensorFrame,
                      target: SensorFrame) -> tuple[np.ndarray | None, IcpResult | None, bool]:
        """A (4, 4) T_target_source independent of ICP's start, the ICP result it is when the geometry gave it,
        and whether a restart may take it on its own: SIFT's pose when the colour supports one (None, True), else
        the geometry's (FPFH RANSAC refined by ICP; True when the voxel clouds are well conditioned too), else
        (None, None, False).

        The geometry is asked when the frame's ICP pyramid constrains every pose direction (`_degenerate`, the
        tracker's one test of it), not the voxel cloud's stricter test, which refused nearly every pose on
        near-degenerate views (a cabinet on a floor: docs/performance.md §Figures behind the code), and the pose
        here is weighed against ICP's (`_colour_decides`), never taken on trust."""
        feature = relative_pose(target.sift(self.cfg.max_features), target.frame, source.sift(self.cfg.max_features),
                                source.frame, min_inliers=self.cfg.min_inliers)
        if feature is not None:
            return feature.T_ab, None, True
        if not self.geometry.enabled or source.conditioned(self.geometry.weak_ratio).degenerate:
            return None, None, False
        pose = geometric_pose(target.geometric(self.geometry), source.geometric(self.geometry), self.geometry,
                              conditioned=False)
        if pose is None:
            return None, None, False
        refined = self.icp.align(source.pyramid, target.pyramid, pose.T_ab)
        if not refined.ok:
            return None, None, False
        self.counts.geometric_poses += 1
        return refined.T_target_source, refined, pose.conditioned

    def _degenerate(self, source: SensorFrame) -> bool:
        """Does the frame's geometry leave pose directions to the prior (counted once per frame)?"""
        if not self.geometry.enabled or not source.conditioned(self.geometry.weak_ratio).degenerate:
            return False
        self.counts.degenerate += 1
        return True

    def _unverified(self, source: SensorFrame, r: IcpResult) -> IcpResult:
        """Count and warn about a degenerate frame that nothing but ICP posed; its ICP result stands."""
        self.counts.degenerate_unverified += 1
        n = self.counts.degenerate_unverified
        if n == 1 or n % 50 == 0:
            log.warning("frame %d: its geometry is %s and no feature pose checks it; its pose is marked "
                        "unverified (%d so far)", source.frame.index,
                        source.conditioned(self.geometry.weak_ratio).describe(), n)
        return r

    def _align_model(self, source: SensorFrame, target: SensorFrame, T_init: np.ndarray, keyframes: list[Keyframe],
                     current: Keyframe) -> IcpResult:
        """ICP against the local model rendered at ``T_init``; its overlap is measured against the keyframe,
        which the keyframe criterion is about."""
        frame = source.frame
        depth = local_model_depth(keyframes, current, T_init, frame.K, frame.depth.shape)
        r = self.icp.align(source.pyramid, self.icp.pyramid(depth, frame.K), np.eye(4))
        if not r.ok:
            return r
        T = T_init @ r.T_target_source
        overlap = self.icp.overlap(source.pyramid, target.pyramid, T)
        ok = overlap >= self.icp.cfg.min_inlier_fraction
        return IcpResult(T, overlap, r.rmse, ok=ok, reason="" if ok else f"only {overlap:.0%} overlap with the keyframe")

    def _suspect(self, r: IcpResult) -> bool:
        return not r.ok or r.inlier_fraction < self.min_overlap

    def _wants_features(self, r: IcpResult) -> bool:
        when = self.cfg.when
        if when == "never":
            return False
        if when == "always":
            return True
        if when == "lost":
            return not r.ok
        return self._suspect(r)
