"""Loop closure for a new keyframe (paper Sec. III-E; docs/backend.md §On every new keyframe).

The keyframe's features query the retrieval database (top k above the score floor, keyframes older than
``retrieval.min_gap``) and are then inserted; each candidate c is passed in both directions and matched, and
becomes a ``loop`` edge when min(match fraction) ≥ ``backend.min_match_fraction``.

A candidate already joined to the new keyframe by a path of at most ``redundant_hops`` edges is redundant
when its measured relative pose (sensor: SIFT RANSAC + ICP) agrees with the current poses within
``redundant_px``: the graph already holds that constraint, and building the edge and solving would cost two
edge directions and a solve for nothing. When they disagree (a chain of weak consecutive edges, e.g. at low
frame rates) the edge is added as any loop edge.

Without texture (the front end's ``low_texture``: too few SIFT features for retrieval) candidates come from
the poses instead (`LoopCloser.nearby`): the keyframes whose view holds most of the new keyframe's points at
the current poses, verified by the front end's geometric registration.

A revisit (`pipeline.revisit`: a tracked frame made an old keyframe current again) is a loop candidate that comes
with its measured relative pose (`LoopCloser.revisit`).
"""

from __future__ import annotations

import logging

import numpy as np

from ..config import BackendConfig, GeometryPoseConfig
from ..geometry.pose_agreement import most_seen, seen_by
from ..mapping.keyframes import KeyframeMap
from ..timing import StageTimer
from ..tracking.protocols import PairSource
from .graph import LOOP, Edge, FactorGraph
from .keyframe_edges import EdgeBuilder
from .poses import PoseStore
from .records import LoopStats

log = logging.getLogger(__name__)


class LoopCloser:
    """Loop edges for a new keyframe, from retrieval (or, without texture, from the poses), and for revisits."""

    def __init__(self, cfg: BackendConfig, geometry: GeometryPoseConfig, min_gap: int, frontend: PairSource,
                 keyframes: KeyframeMap, graph: FactorGraph, poses: PoseStore, edges: EdgeBuilder, retrieval,
                 timer: StageTimer):
        """``cfg``: the ``backend`` section; ``geometry``: how many candidates the poses give a keyframe without
        texture (``geometry_pose``); ``min_gap``: candidates are at least this many keyframes old
        (``retrieval.min_gap``); ``retrieval``: the database (None: no loop closure)."""
        self.cfg, self.geometry, self.min_gap = cfg, geometry, min_gap
        self.frontend, self.map, self.graph, self.poses, self.edges = frontend, keyframes, graph, poses, edges
        self.retrieval, self.timer = retrieval, timer
        self.stats = LoopStats()

    def close(self, k: int) -> list[Edge]:
        """Keyframe k's accepted loop edges (already in the graph); k's features go into the database."""
        if self.retrieval is None:
            return []
        kf = self.map.keyframes[k]
        with self.timer("describe"):
            features = self.retrieval.describe(kf.frame, known=kf.features)
        too_recent = set(range(max(0, k - self.min_gap), k + 1))
        hops = self.cfg.redundant_hops
        near = self.graph.within({k}, hops) if hops and self.frontend.needs_initial_pose else set()
        with self.timer("query"):
            hits = [c for c, _score in self.retrieval.query(features, exclude=too_recent)]
            self.edges.remember(k, features)
            if self.frontend.low_texture(kf.features if kf.features is not None else features):
                hits += self.nearby(kf.frame.depth, kf.K, self.poses.pose(k), exclude=too_recent | set(hits))
        accepted = []
        for c in hits:
            if self.graph.has_edge(c, k):
                continue
            self.stats.loop_candidates += 1
            cand = self.edges.candidate(c, k, LOOP, features_j=features, redundant_if_explained=c in near)
            if cand.redundant:
                self.stats.redundant_candidates += 1
                continue
            if cand.inconsistent:
                self.stats.loop_inconsistent += 1
                continue
            if cand.edge is None:
                self.stats.loop_no_pose += 1
            elif cand.fraction < self.cfg.min_match_fraction:
                self.stats.loop_low_fraction += 1
            else:
                self._accept(cand.edge)
                accepted.append(cand.edge)
                log.info("loop closure: keyframe %d ↔ %d (match fraction %.2f)", c, k, cand.fraction)
        return accepted

    def revisit(self, i: int, j: int, T_ij: np.ndarray) -> Edge | None:
        """The edge (i, j) matched from the measured relative pose ``T_ij`` (j's camera in i's), accepted; None when
        the graph has one already, the current poses explain it (within ``backend.redundant_px``) or it fails."""
        if self.graph.has_edge(i, j):
            return None
        self.stats.revisit_candidates += 1
        cand = self.edges.candidate(i, j, LOOP, T_ck=T_ij, redundant_if_explained=True)
        if cand.redundant:
            self.stats.redundant_candidates += 1
            return None
        if cand.edge is None or cand.fraction < self.cfg.min_match_fraction:
            return None
        self._accept(cand.edge)
        self.stats.revisit_edges += 1
        return cand.edge

    def _accept(self, edge: Edge) -> None:
        self.edges.accept(edge)
        self.stats.loop_edges += 1

    def nearby(self, depth: np.ndarray, K: np.ndarray, T_WC: np.ndarray, exclude: set[int]) -> list[int]:
        """Keyframes (not in ``exclude``, nor from a resumed map) whose view holds at least
        ``geometry_pose.nearby_min_overlap`` of a view's points (facing them: `view_overlap` with normals)
        (``depth`` (H, W) metres with ``K``, at world pose ``T_WC``) at the current poses, most overlapping first,
        ``geometry_pose.nearby`` at most."""
        ids = [c for c in range(self.poses.frozen, len(self.map)) if c not in exclude]
        if not ids:
            return []
        views = self.poses.stack([self.map.keyframes[c] for c in ids])
        overlap = seen_by(depth, K, T_WC, views, K_views=self.map.keyframes[ids[0]].K, facing=True)
        return [ids[i] for i in most_seen(overlap, self.geometry.nearby_min_overlap, self.geometry.nearby)]
