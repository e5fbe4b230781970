"""Building the backend's edges between keyframes from the front end's passes (`edges` does the matching).

An edge (i, j) is both directions matched from the front end's two-view passes at the current relative pose,
or, for a front end that needs an initial pose (``needs_initial_pose``: the sensor), at a measured one (SIFT
RANSAC + ICP), then kept with the edge. A retrieved candidate whose measured pose the current poses already
explain (within ``backend.redundant_px``) and that is a few edges from the keyframe is redundant: no edge.
"""

from __future__ import annotations


from collections.abc import Iterator

import numpy as np
import torch

from ..geometry.pose_agreement import disagreement_px
from ..geometry.umeyama import rotation_angle_deg
from ..mapping.keyframes import Keyframe
from .edges import compact_directions, grid_pixels, matched_direction
from .graph import LOOP, Edge
from .state import BackendState, Candidate

POSE_CHECK_STRIDE = 16  # a relative pose is compared with the current poses on every 16th pixel (~770 points)


class EdgeBuilding(BackendState):
    """The edge part of `backend.Backend`: building, accepting and remembering edges and features.

    Uses of the backend: ``cfg`` (the ``backend`` section), ``map``, ``graph``, ``stats``, ``frontend``,
    ``retrieval``, ``weights``, ``matching``, ``settings``, ``timer``, ``_lock``, ``_features``, ``_adjacent``.
    """

    def _accept(self, edge: Edge) -> None:
        self.graph.add(edge)
        self._link(edge.i, edge.j)
        if edge.kind == LOOP:
            self.stats.loop_edges += 1

    def _link(self, i: int, j: int) -> None:
        self._adjacent.setdefault(i, set()).add(j)
        self._adjacent.setdefault(j, set()).add(i)

    def _rings(self, start: set[int], hops: int) -> Iterator[set[int]]:
        """The keyframes exactly 1, 2, ... ``hops`` edges from ``start`` (each edge is a tracked or verified
        relative pose), one set per hop, ending early when the graph around ``start`` is exhausted."""
        seen, frontier = set(start), set(start)
        for _ in range(hops):
            frontier = {b for a in frontier for b in self._adjacent.get(a, ())} - seen
            if not frontier:
                return
            seen |= frontier
            yield frontier

    def _within(self, start: set[int], hops: int) -> set[int]:
        """Keyframes at most ``hops`` edges from ``start``."""
        return set(start).union(*self._rings(start, hops))

    def _remember(self, k: int, features) -> None:
        if self.retrieval is not None and features is not None:
            self.retrieval.add(k, features)
            self._features[k] = features

    def _keyframe(self, k: int, extra: dict | None = None) -> Keyframe:
        return extra[k] if extra and k in extra else self.map.keyframes[k]

    def _edge(self, i: int, j: int, kind: str, extra: dict | None = None, measured: bool = False) -> Edge:
        """Both directions of (i, j) from the front end's passes; the initial T_ij from the current poses
        (kept with the edge when ``measured``: the front end matched from a measured relative pose)."""
        with self.timer("edges"):
            kf_i, kf_j = self._keyframe(i, extra), self._keyframe(j, extra)
            T_ij = np.linalg.inv(kf_i.T_WC) @ kf_j.T_WC
            stride = self.settings.pixel_stride
            H, W = kf_i.pointmap.C.shape
            grid = None if stride == 1 else grid_pixels(H, W, stride, kf_i.pointmap.C.device)
            matched = [matched_direction(a, b, self.frontend.pair_pass(kf_a, kf_b, T, grid), kf_a.pointmap.C,
                                         kf_b.pointmap.C, self.weights, self.matching, stride)
                       for a, b, T, kf_a, kf_b in ((i, j, T_ij, kf_i, kf_j), (j, i, np.linalg.inv(T_ij), kf_j, kf_i))]
            (fwd, f_fwd), (bwd, f_bwd) = compact_directions(matched, self.settings.max_correspondences)  # one host read
            return Edge(i, j, kind, fwd, bwd, min(f_fwd, f_bwd), T_ij=T_ij if measured else None)

    def _candidate(self, c: int, k: int, kind: str, extra: dict | None = None, features_j=None,
                   T_ck: np.ndarray | None = None, redundant_if_explained: bool = False) -> Candidate:
        """A retrieved keyframe c for keyframe (or probe) k: relative pose if the front end needs one (``T_ck``
        when the caller has it already), then the edge and its match fraction. With ``redundant_if_explained``
        (c is a few edges from k already) a relative pose that the current poses explain ends it there."""
        kf_c, kf_k = self._keyframe(c, extra), self._keyframe(k, extra)
        if self.frontend.needs_initial_pose:
            if T_ck is None:
                T_ck = self._relative_pose(kf_c, kf_k, c, features_j)
            if T_ck is None:
                return Candidate(None, 0.0)
            if redundant_if_explained and self._pose_error_px(kf_c, kf_k, T_ck) <= self.cfg.redundant_px:
                return Candidate(None, 0.0, redundant=True)
            if kind == LOOP and self._turns_against_path(c, k, kf_c, kf_k, T_ck):
                return Candidate(None, 0.0, inconsistent=True)
            # Matching starts from T_ck: pose k (a copy) as if it were there, c unchanged.
            moved = Keyframe(kf_k.frame_index, kf_k.timestamp, kf_c.T_WC @ T_ck, kf_k.K, kf_k.pointmap, kf_k.frame)
            extra = {**(extra or {}), k: moved}
        edge = self._edge(c, k, kind, extra, measured=self.frontend.needs_initial_pose)
        return Candidate(edge, edge.match_fraction)

    def _turns_against_path(self, c: int, k: int, kf_c: Keyframe, kf_k: Keyframe, T_ck: np.ndarray) -> bool:
        """Does the measured T_ck rotate the current relative pose by more than the path joining c and k could have
        drifted (``backend.loop_turn_per_hop`` per edge)? No path (a new part after a loss): no bound, no check."""
        per_hop = self.cfg.loop_turn_per_hop
        if per_hop <= 0:
            return False
        # Edges on the shortest path from k to c; none within 180° / per_hop edges: no turn could break the bound.
        hops = next((n for n, ring in enumerate(self._rings({k}, int(180.0 // per_hop) + 1), 1) if c in ring), None)
        if hops is None:
            return False
        with self._lock:
            T_now = np.linalg.inv(kf_c.T_WC) @ kf_k.T_WC
        return rotation_angle_deg(T_now[:3, :3].T @ T_ck[:3, :3]) > per_hop * hops

    def _pose_error_px(self, kf_c: Keyframe, kf_k: Keyframe, T_ck: np.ndarray) -> float:
        """How far a measured relative pose T_ck is from the current poses': the median distance (pixels of c)
        between k's points projected into c by the one and by the other (a grid of k's sensor points)."""
        with self._lock:
            T_now = np.linalg.inv(kf_c.T_WC) @ kf_k.T_WC
        X = kf_k.pointmap.X[::POSE_CHECK_STRIDE, ::POSE_CHECK_STRIDE].reshape(-1, 3)
        C = kf_k.pointmap.C[::POSE_CHECK_STRIDE, ::POSE_CHECK_STRIDE].reshape(-1)
        points = X[(C > 0) & torch.isfinite(X).all(-1)].double().cpu().numpy()
        return disagreement_px(points, kf_c.K, T_now, T_ck)

    def _relative_pose(self, kf_c: Keyframe, kf_k: Keyframe, c: int, features_k) -> np.ndarray | None:
        """T_ck (k's camera into c's) to start matching from: from the pass (network front ends) or
        feature RANSAC refined by ICP (sensor)."""
        features_c = self._features.get(c)
        with self.timer("verify"):
            return self.frontend.relative_pose(kf_c, kf_k, features_c, features_k)
