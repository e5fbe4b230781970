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
the poses instead (`LoopClosure._nearby`): the keyframes whose view holds most of the new keyframe's points at
the current poses, verified by the front end's geometric registration.
"""

from __future__ import annotations

import logging

import numpy as np

from ..geometry.pose_agreement import most_seen, seen_by
from .graph import LOOP, Edge
from .state import BackendState

log = logging.getLogger(__name__)


class LoopClosure(BackendState):
    """The loop-closure part of `backend.Backend`.

    Uses of the backend: ``cfg`` (the ``backend`` section), ``geometry`` (``geometry_pose``), ``map``,
    ``graph``, ``stats``, ``frontend``, ``retrieval``, ``min_gap``, ``timer``, ``_lock``, ``_frozen``, `pose`,
    and `keyframe_edges.EdgeBuilding`'s ``_within``, ``_remember``, ``_candidate`` and ``_accept``.
    """

    def _close_loops(self, k: int) -> list[Edge]:
        if self.retrieval is None:
            return []
        kf = self.map.keyframes[k]
        with self.timer("describe"):
            features = self.retrieval.describe(kf.frame, known=kf.features)
        too_recent = set(range(max(0, k - self.min_gap), k + 1))
        hops = self.cfg.redundant_hops
        near = self._within({k}, hops) if hops and self.frontend.needs_initial_pose else set()
        with self.timer("query"):
            hits = [c for c, _score in self.retrieval.query(features, exclude=too_recent)]
            self._remember(k, features)
            if self.frontend.low_texture(kf.features if kf.features is not None else features):
                hits += self._nearby(kf.frame.depth, kf.K, self.pose(k), exclude=too_recent | set(hits))
        accepted = []
        for c in hits:
            if self.graph.has_edge(c, k):
                continue
            self.stats.loop_candidates += 1
            cand = self._candidate(c, k, LOOP, features_j=features, redundant_if_explained=c in near)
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

    def _nearby(self, depth: np.ndarray, K: np.ndarray, T_WC: np.ndarray, exclude: set[int]) -> list[int]:
        """Keyframes (not in ``exclude``, nor from a resumed map) whose view holds at least
        ``geometry_pose.nearby_min_overlap`` of a view's points (facing them: `view_overlap` with normals)
        (``depth`` (H, W) metres with ``K``, at world pose ``T_WC``) at the current poses, most overlapping first,
        ``geometry_pose.nearby`` at most."""
        ids = [c for c in range(self._frozen, len(self.map)) if c not in exclude]
        if not ids:
            return []
        with self._lock:
            views = np.stack([self.map.keyframes[c].T_WC for c in ids])
        overlap = seen_by(depth, K, T_WC, views, K_views=self.map.keyframes[ids[0]].K, facing=True)
        return [ids[i] for i in most_seen(overlap, self.geometry.nearby_min_overlap, self.geometry.nearby)]
