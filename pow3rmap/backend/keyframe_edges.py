"""Building the backend's edges between keyframes from the front end's passes (`edges` does the matching).

An edge (i, j) is both directions matched from the front end's two-view passes at the current relative pose,
or, for a front end that needs an initial pose (``needs_initial_pose``: the sensor), at a measured one (SIFT
RANSAC + ICP), then kept with the edge. A retrieved candidate whose measured pose the current poses already
explain (within ``backend.redundant_px``) and that is a few edges from the keyframe is redundant: no edge.
"""

from __future__ import annotations

import numpy as np
import torch

from ..config import BackendConfig, MatchingConfig
from ..geometry.pose_agreement import disagreement_px
from ..geometry.umeyama import rotation_angle_deg
from ..mapping.keyframes import Keyframe, KeyframeMap
from ..timing import StageTimer
from ..tracking.protocols import PairSource
from .edges import MatchWeights, compact_directions, grid_pixels, matched_direction
from .graph import LOOP, Edge, FactorGraph
from .poses import PoseStore
from .records import Candidate
from .settings import ResolvedSettings

POSE_CHECK_STRIDE = 16  # a relative pose is compared with the current poses on every 16th pixel (~770 points)


class EdgeBuilder:
    """Edges between keyframes, candidates verified into edges, and the retrieval features that verify them.

    ``extra`` (in the methods below): keyframes not (yet) in the map, by index: a lost frame's probe, or a
    keyframe posed where a measured relative pose puts it."""

    def __init__(self, cfg: BackendConfig, matching: MatchingConfig, settings: ResolvedSettings, frontend: PairSource,
                 keyframes: KeyframeMap, graph: FactorGraph, poses: PoseStore, weights: MatchWeights, retrieval,
                 timer: StageTimer):
        """``cfg``: the ``backend`` section (``redundant_px``, ``loop_turn_per_hop``); ``settings``: its resolved
        ``auto`` values (pixel stride, correspondence budget); ``retrieval``: the database (None: retrieval off)."""
        self.cfg, self.matching, self.settings = cfg, matching, settings
        self.frontend, self.map, self.graph, self.poses = frontend, keyframes, graph, poses
        self.weights, self.retrieval, self.timer = weights, retrieval, timer
        self.features: dict[int, object] = {}  # keyframe → its retrieval features (feature RANSAC of candidates)

    def accept(self, edge: Edge) -> None:
        self.graph.add(edge)

    def remember(self, k: int, features) -> None:
        """Keyframe k's features into the database, and kept for verifying candidates against k."""
        if self.retrieval is not None and features is not None:
            self.retrieval.add(k, features)
            self.features[k] = features

    def keyframe(self, k: int, extra: dict | None = None) -> Keyframe:
        return extra[k] if extra and k in extra else self.map.keyframes[k]

    def edge(self, i: int, j: int, kind: str, extra: dict | None = None, measured: bool = False) -> Edge:
        """Both directions of (i, j) from the front end's passes; the initial T_ij from the current poses
        (kept with the edge when ``measured``: the front end matched from a measured relative pose)."""
        with self.timer("edges"):
            kf_i, kf_j = self.keyframe(i, extra), self.keyframe(j, extra)
            T_ij = self.poses.relative(kf_i, kf_j)
            stride = self.settings.pixel_stride
            C_i, C_j = kf_i.pointmap.C, kf_j.pointmap.C  # read once: a sensor keyframe rebuilds C from its depth
            H, W = C_i.shape
            grid = None if stride == 1 else grid_pixels(H, W, stride, C_i.device)
            matched = [matched_direction(a, b, self.frontend.pair_pass(kf_a, kf_b, T, grid), C_a, C_b, self.weights,
                                         self.matching, stride)
                       for a, b, T, kf_a, kf_b, C_a, C_b in ((i, j, T_ij, kf_i, kf_j, C_i, C_j),
                                                              (j, i, np.linalg.inv(T_ij), kf_j, kf_i, C_j, C_i))]
            (fwd, f_fwd), (bwd, f_bwd) = compact_directions(matched, self.settings.max_correspondences)  # one host read
            return Edge(i, j, kind, fwd, bwd, min(f_fwd, f_bwd), T_ij=T_ij if measured else None)

    def candidate(self, c: int, k: int, kind: str, extra: dict | None = None, features_j=None,
                  T_ck: np.ndarray | None = None, redundant_if_explained: bool = False) -> Candidate:
        """A retrieved keyframe c for keyframe (or probe) k: relative pose if the front end needs one (``T_ck``
        when the caller has it already), then the edge and its match fraction. With ``redundant_if_explained``
        (c is a few edges from k already) a relative pose that the current poses explain ends it there."""
        kf_c, kf_k = self.keyframe(c, extra), self.keyframe(k, extra)
        if self.frontend.needs_initial_pose:
            if T_ck is None:
                T_ck = self.relative_pose(kf_c, kf_k, c, features_j)
            if T_ck is None:
                return Candidate(None, 0.0)
            if redundant_if_explained and self.pose_error_px(kf_c, kf_k, T_ck) <= self.cfg.redundant_px:
                return Candidate(None, 0.0, redundant=True)
            if kind == LOOP and self.turns_against_path(c, k, kf_c, kf_k, T_ck):
                return Candidate(None, 0.0, inconsistent=True)
            # Matching starts from T_ck: pose k (a copy) as if it were there, c unchanged.
            moved = Keyframe(kf_k.frame_index, kf_k.timestamp, self.poses.current(kf_c) @ T_ck, kf_k.K, kf_k.pointmap,
                             kf_k.frame)
            extra = {**(extra or {}), k: moved}
        edge = self.edge(c, k, kind, extra, measured=self.frontend.needs_initial_pose)
        return Candidate(edge, edge.match_fraction)

    def turns_against_path(self, c: int, k: int, kf_c: Keyframe, kf_k: Keyframe, T_ck: np.ndarray) -> bool:
        """Does the measured T_ck rotate the current relative pose by more than the path joining c and k could have
        drifted (``backend.loop_turn_per_hop`` per edge)? No path (a new part after a loss): no bound, no check."""
        per_hop = self.cfg.loop_turn_per_hop
        if per_hop <= 0:
            return False
        # Edges on the shortest path from k to c; none within 180° / per_hop edges: no turn could break the bound.
        hops = self.graph.hops(k, c, int(180.0 // per_hop) + 1)
        if hops is None:
            return False
        T_now = self.poses.relative(kf_c, kf_k)
        return rotation_angle_deg(T_now[:3, :3].T @ T_ck[:3, :3]) > per_hop * hops

    def pose_error_px(self, kf_c: Keyframe, kf_k: Keyframe, T_ck: np.ndarray) -> float:
        """How far a measured relative pose T_ck is from the current poses': the median distance (pixels of c)
        between k's points projected into c by the one and by the other (a grid of k's sensor points)."""
        T_now = self.poses.relative(kf_c, kf_k)
        X = kf_k.pointmap.X[::POSE_CHECK_STRIDE, ::POSE_CHECK_STRIDE].reshape(-1, 3)
        C = kf_k.pointmap.C[::POSE_CHECK_STRIDE, ::POSE_CHECK_STRIDE].reshape(-1)
        points = X[(C > 0) & torch.isfinite(X).all(-1)].double().cpu().numpy()
        return disagreement_px(points, kf_c.K, T_now, T_ck)

    def relative_pose(self, kf_c: Keyframe, kf_k: Keyframe, c: int, features_k) -> np.ndarray | None:
        """T_ck (k's camera into c's) to start matching from: from the pass (network front ends) or
        feature RANSAC refined by ICP (sensor)."""
        with self.timer("verify"):
            return self.frontend.relative_pose(kf_c, kf_k, self.features.get(c), features_k)
