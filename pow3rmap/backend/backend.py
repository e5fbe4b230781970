"""The backend of Fig. 2 (4, 5): edges for every new keyframe, loop closure, relocalisation, the solve.

On every new keyframe k (paper Sec. III-E; docs/backend.md §On every new keyframe):

1. the edge to the previous keyframe, always kept (``consecutive``);
2. retrieval: the keyframe's features query the database (top k above the score floor, keyframes
   older than ``retrieval.min_gap``) and are then inserted; each candidate c is passed in both
   directions and matched, and becomes a ``loop`` edge when min(match fraction) ≥ ω_l;
3. a Gauss-Newton solve (`solver.solve_graph`) on the anchored keyframes. With ``backend.scope: local``
   it frees only the keyframes the new edges touch and their neighbours within ``local_hops`` edges, and
   holds the keyframes that share an edge with them fixed, so its cost follows the new edges, not the
   map; a new loop or relocalisation edge whose median reprojection error at the current poses exceeds
   ``global_px`` (a drift the current poses do not explain) makes that solve global. ``scope: global``
   solves over the whole graph every time (the paper).

A loop candidate already joined to the new keyframe by a path of at most ``redundant_hops`` edges is
redundant when its measured relative pose (sensor: SIFT RANSAC + ICP) agrees with the current poses
within ``redundant_px``: the graph already holds that constraint, and building the edge and solving would
cost two edge directions and a solve for nothing. When they disagree (a chain of weak consecutive edges,
e.g. at low frame rates) the edge is added as any loop edge.

Relocalisation (a lost frame): the frame queries the database without being inserted; it becomes a
keyframe only if every candidate (``reloc.strict``) clears ``reloc.min_match_fraction``; its pose
starts from the first candidate's, moved by the relative pose the pass (or the feature RANSAC of the
sensor front end) gives, and a solve follows. Tracking continues from the relocalised keyframe. The
relocalised frame is also matched with the ``reloc.recover_keyframes`` keyframes made just before the loss:
they may have drifted on the way into it, and those edges let the solve correct them.

Without texture (the front end's `low_texture`: too few SIFT features for retrieval) candidates come from
the poses instead: the keyframes whose view holds most of the new keyframe's points at the current poses
(a lost frame: at its last tracked pose), verified by the front end's geometric registration.

Modes: ``single`` runs the solve inside `add_keyframe` (deterministic); ``thread`` runs it on one
background thread, so the front end goes on tracking. Edges are always built on the caller's thread
(they use the network, which is not shared between threads); the solve works on a snapshot of poses
and keyframe depths and writes back under a lock, carrying keyframes added meanwhile along with the
keyframe they were tracked from.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from ..config import BackendConfig, GeometryPoseConfig, MatchingConfig, RelocConfig
from ..frames import Frame
from ..geometry.camera import pixel_rays
from ..geometry.lie import Sim3
from ..geometry.pose_agreement import disagreement_px, sample_points, view_overlap
from ..mapping.keyframes import Keyframe, KeyframeMap
from ..types import Pointmap
from ..timing import StageTimer
from ..tracking.protocols import PairSource
from .confidence_map import ConfidenceMap
from .edges import MatchWeights, compact_directions, grid_pixels, matched_direction
from .graph import CONSECUTIVE, LOOP, RELOC, DirectedEdge, Edge, FactorGraph, component_roots, gauge_keyframes
from .solver import KeyframeData, median_pixel_error, solve_graph

log = logging.getLogger(__name__)

POSE_CHECK_STRIDE = 16  # a relative pose is compared with the current poses on every 16th pixel (~770 points)


@dataclass
class BackendStats:
    """Counters for summary.json."""

    solves: int = 0
    singular_solves: int = 0
    solve_ms: float = 0.0
    iterations: int = 0
    loop_candidates: int = 0
    loop_edges: int = 0
    reloc_attempts: int = 0
    reloc_successes: int = 0
    redundant_candidates: int = 0
    loop_no_pose: int = 0  # candidates without a relative pose (too little feature support, or ICP failed)
    loop_low_fraction: int = 0  # candidates whose edge's match fraction is below backend.min_match_fraction
    recovery_edges: int = 0  # a relocalised frame's edges to the keyframes made just before the loss
    local_solves: int = 0
    global_solves: int = 0
    last_cost: float = float("nan")

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class SolveRecord:
    """One solve, for benchmarks: the keyframe that asked for it, its scope and cost."""

    keyframe: int
    scope: str  # "local" or "global"
    keyframes: int  # poses freed
    edges: int  # directed edges linearised
    correspondences: int
    iterations: int
    ms: float


@dataclass(frozen=True)
class Relocalisation:
    """An accepted relocalisation, to be added as keyframe ``index`` by the pipeline."""

    index: int
    T_WC: np.ndarray
    pointmap: Pointmap
    edges: list[Edge]
    features: object = None


@dataclass
class _Candidate:
    edge: Edge | None
    fraction: float
    redundant: bool = False  # near in the graph, and its measured relative pose agrees with the current poses


class Backend:
    """Factor graph, retrieval database and the global solve, behind one small interface."""

    def __init__(self, cfg: BackendConfig, frontend: PairSource, keyframes: KeyframeMap, retrieval, device: torch.device,
                 *, matching: MatchingConfig, reloc: RelocConfig, min_gap: int, anchor: bool,
                 sync: Callable[[], None] | None = None, geometry: GeometryPoseConfig | None = None):
        """``cfg`` is the ``backend`` section; edges are matched with ``matching``, lost frames relocalised by
        ``reloc``; loop candidates are at least ``min_gap`` keyframes old (``retrieval.min_gap``); ``anchor``
        is the depth-anchoring site (``sites.anchor``); ``sync`` waits for the device at the boundaries of the
        timer's parts (`StageTimer`, ``runtime.profile``); ``geometry``: how many candidates the poses give a
        keyframe without texture (``geometry_pose``)."""
        self.cfg = cfg
        self.geometry = geometry if geometry is not None else GeometryPoseConfig()
        self.matching, self.reloc, self.min_gap, self.anchor = matching, reloc, min_gap, anchor
        self.frontend = frontend
        self.map = keyframes
        self.retrieval = retrieval
        self.device = device
        self.graph = FactorGraph()
        self.stats = BackendStats()
        phi = None
        if frontend.learned_confidence:
            path = cfg.confidence_map
            phi = ConfidenceMap.load(path) if path else ConfidenceMap.default()
        self.weights = MatchWeights(phi, cfg.q_min)
        policy = cfg.solve
        if policy == "auto":
            policy = frontend.solve_policy
        self._solve_every_keyframe = policy == "every_keyframe"
        scale = cfg.scale
        self._fix_scale = frontend.metric_depth if scale == "auto" else scale == "fixed"
        stride = cfg.pixel_stride
        self._pixel_stride = stride if stride is not None else frontend.pixel_stride
        budget = cfg.max_correspondences
        if budget is None:
            budget = frontend.correspondences
        self._budget = budget or None  # 0: every correspondence
        self._features: dict[int, object] = {}
        self._frozen = 0  # keyframes below this index came from a resumed map: no solve moves them
        self._adjacent: dict[int, set[int]] = {}  # every edge's keyframes (solve windows, redundancy)
        self._anchored = AnchoredPlanes(anchor, device)  # the keyframes' anchored depths, resident on the device
        self.keyframe_ms: dict[int, float] = {}  # backend wall time each keyframe caused (edges, loops, solves)
        self.solves: list[SolveRecord] = []
        self._rays: torch.Tensor | None = None
        self.timer = StageTimer(sync=sync)  # describe, query, verify, edges, check (ms, all keyframes); solves: stats.solve_ms
        self._window: set[int] | None = set()  # keyframes the pending solve frees; None = all (global)
        self._lock = threading.Lock()  # keyframe poses: written by the solve, read by the front end
        self._thread: threading.Thread | None = None
        self._pending = False
        self._wake = threading.Condition(self._lock)
        self._stop = False
        self._error: BaseException | None = None
        if cfg.mode == "thread":
            self._thread = threading.Thread(target=self._worker, name="pow3rmap-backend", daemon=True)
            self._thread.start()

    # -- the interface the pipeline uses ----------------------------------------------------------

    def add_keyframe(self, k: int, reloc: Relocalisation | None = None, tracked: bool = True) -> None:
        """Connect keyframe k (consecutive + loop edges, or its relocalisation edges) and solve.

        ``tracked`` is False for a keyframe started at a guessed pose after tracking was lost: it gets no
        consecutive edge (matches made at a guessed pose measure nothing and would fight a later loop edge),
        so it starts a part of the graph of its own until a loop edge joins it to the rest."""
        t0 = time.perf_counter()
        new: list[Edge] = []
        if reloc is not None:
            for edge in reloc.edges:
                self._accept(edge)
                new.append(edge)
            self._remember(k, reloc.features)
        else:
            if k > 0 and tracked:  # built now, while its pass is at hand: a later solve costs no more for it
                edge = self._edge(k - 1, k, CONSECUTIVE)
                self._accept(edge)
                new.append(edge)
            new += self._close_loops(k)
        constraints = [e for e in new if e.kind != CONSECUTIVE]
        if k > 0 and (self._solve_every_keyframe or constraints):
            self._request_solve(self._solve_window(k, new, constraints))
        self._charge(k, (time.perf_counter() - t0) * 1e3)

    def add_resumed_keyframe(self, k: int) -> None:
        """Keyframe k of a resumed map (`pow3rmap.pipeline.Pipeline.resume_from`): indexed for retrieval, so
        frames of the new session can relocalise against it and close loops with it, and held where the first
        session left it (its edges are not stored, so no solve moves it; new edges move the new keyframes)."""
        kf = self.map.keyframes[k]
        if self.retrieval is not None:
            with self.timer("describe"):
                self._remember(k, self.retrieval.describe(kf.frame, known=kf.features))
        self._frozen = max(self._frozen, k + 1)

    def relocalise(self, frame: Frame, features=None, strict: bool | None = None,
                   T_WC_guess: np.ndarray | None = None) -> Relocalisation | None:
        """Try to place a lost frame against the map; None when retrieval or the matches say no.
        ``features``: the frame's SIFT when tracking computed it already; ``strict``: every candidate must pass
        (None: ``reloc.strict``), else at least one; ``T_WC_guess``: (4, 4) where the frame was last tracked,
        for the candidates of a frame without texture (None: retrieval only, e.g. a resumed session)."""
        strict = self.reloc.strict if strict is None else strict
        if self.retrieval is None or not self.reloc.enabled or not self.map:
            return None
        self.wait()
        self.stats.reloc_attempts += 1
        full, features = features, self.retrieval.describe(frame, known=features)
        hits = [c for c, _score in self.retrieval.query(features)]  # retrieval.k candidates above min_score
        if not hits and T_WC_guess is not None and self.frontend.low_texture(full if full is not None else features):
            hits = self._nearby(frame.depth, frame.K, T_WC_guess, exclude=set())
            strict = False  # candidates from a pose that may be off: one that verifies is enough
        if not hits:
            return None
        pointmap = self.frontend.fresh_pointmap(frame)
        probe = Keyframe(frame.index, frame.timestamp, np.eye(4), frame.K.copy(), pointmap, frame, full)
        edges = self._reloc_edges(probe, hits, features, strict)
        if not edges:
            return None
        self.stats.reloc_successes += 1
        return Relocalisation(len(self.map), probe.T_WC, pointmap, edges, features)

    def _reloc_edges(self, probe: Keyframe, hits: list[int], features, strict: bool) -> list[Edge]:
        """Edges of a lost frame (``probe``, posed here from the first candidate that gives a relative pose)
        to its candidates ``hits``, then to the keyframes made just before the loss; [] when refused."""
        n = len(self.map)
        first, T_first_new = None, None
        for c in hits if not strict else hits[:1]:
            probe.T_WC = self.map.keyframes[c].T_WC.copy()
            T_first_new = self._relative_pose(self.map.keyframes[c], probe, c, features)
            if T_first_new is not None:
                first = c
                break
        if first is None:
            return []
        probe.T_WC = self.map.keyframes[first].T_WC @ T_first_new
        edges = []
        for c in hits:
            known = T_first_new if c == first else None  # the first candidate's pose is already known
            cand = self._candidate(c, n, RELOC, extra={n: probe}, features_j=features, T_ck=known)
            if cand.edge is not None and cand.fraction >= self.reloc.min_match_fraction:
                edges.append(cand.edge)
            elif strict:
                log.info("relocalisation of frame %d against keyframe %d refused (match fraction %.2f)",
                         probe.frame_index, c, cand.fraction)
                return []
        if not edges:
            return []
        recent = [c for c in range(n - 1, max(n - 1 - self.reloc.recover_keyframes, -1), -1)
                  if c >= self._frozen and c not in hits]
        for c in recent:  # the keyframes made on the way into the loss, which may carry its drift
            cand = self._candidate(c, n, RELOC, extra={n: probe}, features_j=features)
            if cand.edge is not None and cand.fraction >= self.reloc.min_match_fraction:
                edges.append(cand.edge)
                self.stats.recovery_edges += 1
        return edges

    def _nearby(self, depth: np.ndarray, K: np.ndarray, T_WC: np.ndarray, exclude: set[int]) -> list[int]:
        """Keyframes (not in ``exclude``, nor from a resumed map) whose view holds at least
        ``geometry_pose.nearby_min_overlap`` of a view's points (``depth`` (H, W) metres with ``K``, at world
        pose ``T_WC``) at the current poses, most overlapping first, ``geometry_pose.nearby`` at most."""
        geometry = self.geometry
        pts = sample_points(depth, K, POSE_CHECK_STRIDE)
        if not len(pts):
            return []
        ids = [c for c in range(self._frozen, len(self.map)) if c not in exclude]
        if not ids:
            return []
        with self._lock:
            T_c_view = np.linalg.inv(np.stack([self.map.keyframes[c].T_WC for c in ids])) @ T_WC
        overlap = view_overlap(pts, T_c_view, self.map.keyframes[ids[0]].K, depth.shape)
        order = np.argsort(-overlap, kind="stable")
        return [ids[i] for i in order[:geometry.nearby] if overlap[i] >= geometry.nearby_min_overlap]

    def wait(self) -> None:
        """Block until no solve is pending or running (thread mode); re-raise a worker failure."""
        if self._thread is not None:
            with self._wake:
                while self._pending and self._error is None:
                    self._wake.wait()
        if self._error is not None:
            raise self._error

    def close(self) -> None:
        """Finish pending work and stop the worker thread."""
        self.wait()
        if self._thread is not None:
            with self._wake:
                self._stop = True
                self._wake.notify_all()
            self._thread.join()
            self._thread = None

    def pose(self, k: int) -> np.ndarray:
        """Keyframe k's current T_WC (consistent with a solve running on the worker thread)."""
        with self._lock:
            return self.map.keyframes[k].T_WC.copy()

    def summary(self) -> dict:
        s = self.stats.as_dict()
        s.update(edges=len(self.graph), consecutive_edges=self.graph.count(CONSECUTIVE),
                 reloc_edges=self.graph.count(RELOC), mode=self.cfg.mode,
                 correspondences=sum(len(d) for d in self.graph.directed()))
        with self._lock:
            ms = np.array(list(self.keyframe_ms.values()), dtype=np.float64)
        if ms.size:
            s.update(keyframe_ms_median=float(np.median(ms)), keyframe_ms_p95=float(np.percentile(ms, 95)),
                     keyframe_ms_max=float(ms.max()))
        stages = {**self.timer.totals_ms, "solve": self.stats.solve_ms} if self.stats.solves else self.timer.totals_ms
        s["stage_ms"] = {k: round(v, 3) for k, v in stages.items()}  # totals over the run
        return s

    # -- edges ------------------------------------------------------------------------------------

    def _accept(self, edge: Edge) -> None:
        self.graph.add(edge)
        self._link(edge.i, edge.j)
        if edge.kind == LOOP:
            self.stats.loop_edges += 1

    def _link(self, i: int, j: int) -> None:
        self._adjacent.setdefault(i, set()).add(j)
        self._adjacent.setdefault(j, set()).add(i)

    def _within(self, start: set[int], hops: int) -> set[int]:
        """Keyframes at most ``hops`` edges from ``start`` (each edge is a tracked or verified relative pose)."""
        seen, frontier = set(start), set(start)
        for _ in range(hops):
            frontier = {b for a in frontier for b in self._adjacent.get(a, ())} - seen
            if not frontier:
                break
            seen |= frontier
        return seen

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
            if cand.edge is None:
                self.stats.loop_no_pose += 1
            elif cand.fraction < self.cfg.min_match_fraction:
                self.stats.loop_low_fraction += 1
            else:
                self._accept(cand.edge)
                accepted.append(cand.edge)
                log.info("loop closure: keyframe %d ↔ %d (match fraction %.2f)", c, k, cand.fraction)
        return accepted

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
            stride = self._pixel_stride
            H, W = kf_i.pointmap.C.shape
            grid = None if stride == 1 else grid_pixels(H, W, stride, kf_i.pointmap.C.device)
            matched = [matched_direction(a, b, self.frontend.pair_pass(kf_a, kf_b, T, grid), kf_a.pointmap.C,
                                         kf_b.pointmap.C, self.weights, self.matching, stride)
                       for a, b, T, kf_a, kf_b in ((i, j, T_ij, kf_i, kf_j), (j, i, np.linalg.inv(T_ij), kf_j, kf_i))]
            (fwd, f_fwd), (bwd, f_bwd) = compact_directions(matched, self._budget)  # one host read for both
            return Edge(i, j, kind, fwd, bwd, min(f_fwd, f_bwd), T_ij=T_ij if measured else None)

    def _candidate(self, c: int, k: int, kind: str, extra: dict | None = None, features_j=None,
                   T_ck: np.ndarray | None = None, redundant_if_explained: bool = False) -> _Candidate:
        """A retrieved keyframe c for keyframe (or probe) k: relative pose if the front end needs one (``T_ck``
        when the caller has it already), then the edge and its match fraction. With ``redundant_if_explained``
        (c is a few edges from k already) a relative pose that the current poses explain ends it there."""
        kf_c, kf_k = self._keyframe(c, extra), self._keyframe(k, extra)
        if self.frontend.needs_initial_pose:
            if T_ck is None:
                T_ck = self._relative_pose(kf_c, kf_k, c, features_j)
            if T_ck is None:
                return _Candidate(None, 0.0)
            if redundant_if_explained and self._pose_error_px(kf_c, kf_k, T_ck) <= self.cfg.redundant_px:
                return _Candidate(None, 0.0, redundant=True)
            # Matching starts from T_ck: pose k (a copy) as if it were there, c unchanged.
            moved = Keyframe(kf_k.frame_index, kf_k.timestamp, kf_c.T_WC @ T_ck, kf_k.K, kf_k.pointmap, kf_k.frame)
            extra = {**(extra or {}), k: moved}
        edge = self._edge(c, k, kind, extra, measured=self.frontend.needs_initial_pose)
        return _Candidate(edge, edge.match_fraction)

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

    # -- the solve --------------------------------------------------------------------------------

    def _solve_window(self, k: int, new: list[Edge], constraints: list[Edge]) -> set[int] | None:
        """The keyframes the solve for keyframe k frees: None (all) for a global solve."""
        if self.cfg.scope == "global":
            return None
        if constraints:
            with self.timer("check"):
                if self._unexplained(constraints):
                    return None
        touched = {k} | {e.i for e in new} | {e.j for e in new}
        return self._within(touched, self.cfg.local_hops)

    def _unexplained(self, edges: list[Edge]) -> bool:
        """Does any of these edges disagree with the current poses by more than ``global_px``? An edge matched
        from a measured relative pose is compared by that pose; the others by their median reprojection error."""
        for e in edges:
            if e.T_ij is not None:
                px = self._pose_error_px(self.map.keyframes[e.i], self._keyframe(e.j), e.T_ij)
                if px > self.cfg.global_px:
                    log.info("backend: edge %d-%d is %.1f px from the current poses: global solve", e.i, e.j, px)
                    return True
        directed = [d for e in edges if e.T_ij is None for d in (e.forward, e.backward) if len(d) > 0]
        if not directed:
            return False
        ids = sorted({d.i for d in directed} | {d.j for d in directed})
        poses, data, local = self._snapshot(ids)
        worst = max(median_pixel_error(_reindexed([d], local), poses, data, self.cfg) for d in directed)
        if worst > self.cfg.global_px:
            log.info("backend: a new edge is %.1f px from the current poses: global solve", worst)
            return True
        return False

    def _charge(self, k: int, ms: float) -> None:
        with self._lock:
            self.keyframe_ms[k] = self.keyframe_ms.get(k, 0.0) + ms

    def _request_solve(self, window: set[int] | None) -> None:
        if self._thread is None:
            self._solve(window, len(self.map) - 1)
            return
        with self._wake:
            self._window = None if window is None or self._window is None else self._window | window
            self._pending = True
            self._wake.notify_all()

    def _worker(self) -> None:
        while True:
            with self._wake:
                while not self._pending and not self._stop:
                    self._wake.wait()
                if self._stop and not self._pending:
                    return
                window, self._window = self._window, set()
            try:
                self._solve(window, len(self.map) - 1)
            except BaseException as exc:  # handed to the front end by wait(): a bug must not hang the run
                self._error = exc
            with self._wake:
                self._pending = False
                self._wake.notify_all()

    def _snapshot(self, ids: list[int]) -> tuple[torch.Tensor, KeyframeData, dict[int, int]]:
        """Poses (len(ids), 8) and keyframe data of the keyframes ``ids``, and keyframe → row."""
        keyframes = self.map.keyframes[:]  # the list may grow meanwhile; entries are stable
        chosen = [keyframes[k] for k in ids]
        with self._lock:
            T = np.stack([kf.T_WC for kf in chosen])
        poses = Sim3.from_matrix(torch.as_tensor(T, dtype=torch.float64, device=self.device)).data
        depth, confidence, rows = self._anchored.planes(list(zip(ids, chosen)))
        first = chosen[0]
        H, W = first.pointmap.C.shape
        K = torch.as_tensor(first.K, dtype=torch.float64)
        if self._rays is None:  # every keyframe shares K: the pixel rays are computed once
            self._rays = pixel_rays(H, W, K).float().to(self.device)
        data = KeyframeData(depth, confidence, self._rays, K.float().to(self.device), H, W, rows=rows)
        return poses, data, {k: r for r, k in enumerate(ids)}

    def _solve(self, window: set[int] | None, trigger: int) -> None:
        """One solve over ``window`` (None = every keyframe): the edges touching it, their other keyframes
        fixed, plus the graph's gauge keyframes."""
        t0 = time.perf_counter()
        N = len(self.map)
        everything = [d for d in self.graph.directed() if d.i < N and d.j < N]
        gauge = set(gauge_keyframes(N, everything)) | set(range(self._frozen))  # and a resumed map's keyframes
        if window is None:
            free = set(range(N)) - gauge
            directed = everything
        else:
            free = {k for k in window if k < N} - gauge
            directed = [d for d in everything if d.i in free or d.j in free]
        ids = sorted({d.i for d in directed} | {d.j for d in directed} | free)
        if not ids:
            return
        poses, data, local = self._snapshot(ids)
        fixed = [local[k] for k in ids if k not in free]
        fixed += [local[k] for k in _unanchored_components(ids, directed, set(ids) - free)]
        solution = solve_graph(poses, data, _reindexed(directed, local), fixed, self.cfg,
                              fix_scale=self._fix_scale)
        new = Sim3(solution.poses).matrix().cpu().numpy()
        with self._lock:
            keyframes = self.map.keyframes
            last = N - 1
            old_last = keyframes[last].T_WC.copy()
            for k, r in local.items():
                if k in free:
                    keyframes[k].T_WC = new[r]
            correction = keyframes[last].T_WC @ np.linalg.inv(old_last)
            for kf in keyframes[N:]:  # added while solving: they move with the keyframe they came from
                kf.T_WC = correction @ kf.T_WC
        ms = (time.perf_counter() - t0) * 1e3
        self.stats.solves += 1
        self.stats.iterations += solution.iterations
        self.stats.last_cost = solution.final_cost
        self.stats.solve_ms += ms
        scope = "global" if window is None else "local"
        if window is None:
            self.stats.global_solves += 1
        else:
            self.stats.local_solves += 1
        self.solves.append(SolveRecord(trigger, scope, len(free), len(directed), solution.correspondences,
                                       solution.iterations, ms))
        if self._thread is not None:
            self._charge(trigger, ms)  # on the worker: add_keyframe's own time did not include it
        if solution.status == "singular":
            self.stats.singular_solves += 1


def _reindexed(directed: list[DirectedEdge], local: dict[int, int]) -> list[DirectedEdge]:
    """The same correspondences with keyframe indices replaced by rows of the solve (no copies)."""
    return [DirectedEdge(local[d.i], local[d.j], d.pix_j, d.pix_i, d.q) for d in directed]


def _unanchored_components(ids: list[int], directed: list[DirectedEdge], fixed: set[int]) -> list[int]:
    """The lowest keyframe of each connected part of the solve's graph that holds no fixed keyframe (its
    gauge would otherwise be free)."""
    roots = component_roots(ids, directed)
    return sorted(set(roots.values()) - {roots[k] for k in fixed})


def sensor_depth(kf: Keyframe, device: torch.device) -> torch.Tensor | None:
    """(P,) float32 the keyframe's sensor depth on ``device`` (0 = no data); None without a source frame."""
    if kf.frame is None:
        return None
    return torch.from_numpy(kf.frame.depth).reshape(-1).to(device, torch.float32)


def anchored_rows(kf: Keyframe, anchor: bool, device: torch.device,
                  sensor: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(P,) float32 ray-constrained depth (the sensor's where it has data, when ``anchor``; 0 = no point) and
    (P,) float32 canonical confidence of one keyframe. ``sensor``: its `sensor_depth` when the caller holds it
    on the device already (else it is uploaded here)."""
    z = kf.pointmap.X[..., 2].reshape(-1).to(device, torch.float32)
    C = kf.pointmap.C.reshape(-1).to(device, torch.float32)
    z = torch.where(torch.isfinite(z) & (C > 0), z, torch.zeros_like(z))
    if anchor:
        sensor = sensor if sensor is not None else sensor_depth(kf, device)
        if sensor is not None:
            z = torch.where(sensor > 0, sensor, z)
    return z, C


def keyframe_data(keyframes: list[Keyframe], anchor: bool, device: torch.device) -> KeyframeData:
    """The solve's view of the keyframes: ray-constrained depths (anchored to the sensor where it has
    data, when ``anchor``) and canonical confidences, stacked (the backend keeps them resident instead:
    `AnchoredPlanes`). The anchored copy never leaves the backend."""
    rows = [anchored_rows(kf, anchor, device) for kf in keyframes]
    first = keyframes[0]
    H, W = first.pointmap.C.shape
    K = torch.as_tensor(first.K, dtype=torch.float64)
    return KeyframeData(torch.stack([z for z, _ in rows]), torch.stack([C for _, C in rows]),
                        pixel_rays(H, W, K).float().to(device), K.float().to(device), H, W)


class AnchoredPlanes:
    """Every keyframe's anchored depth and canonical confidence (`anchored_rows`), resident on the device in
    two (capacity, P) float32 planes, so a solve reads them in place (`KeyframeData.rows`) instead of uploading
    or stacking them.

    A keyframe's row is built once per pointmap: a two-view keyframe's pointmap is replaced while frames fuse
    into it, and its next snapshot writes it again. Rows are never overwritten: a rebuilt row goes to a fresh
    slot, so a solve running on the worker thread (``backend.mode: thread``) keeps reading the rows of its own
    snapshot, as it did from a private copy. When the planes are full, the live rows are copied into new planes
    1.5× their number (the abandoned slots are dropped then), so the copies cost O(1) rows per row written.

    Sensor depths are uploaded once per keyframe and kept on the device while that keyframe's pointmap still
    changes (a re-anchoring then needs no upload); a snapshot that finds a keyframe's pointmap unchanged
    drops its sensor copy (re-uploaded should it ever change again), so only the keyframes being fused hold
    one (~1 at a time).
    """

    GROWTH = 1.5
    MIN_CAPACITY = 16

    def __init__(self, anchor: bool, device: torch.device):
        self.anchor, self.device = anchor, device
        self.depth: torch.Tensor | None = None  # (capacity, P) float32
        self.confidence: torch.Tensor | None = None
        self._used = 0  # slots written in the current planes
        self._slot: dict[int, int] = {}  # keyframe → its row
        self._source: dict[int, object] = {}  # keyframe → the pointmap its row was built from
        self._sensor: dict[int, torch.Tensor | None] = {}  # keyframe → its sensor depth on the device
        self._lock = threading.Lock()  # the front end's thread and the solve worker both take snapshots

    def planes(self, keyframes: list[tuple[int, Keyframe]]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> depth, confidence (capacity, P) float32 and rows (n,) int64 (device): the row of each given
        (index, keyframe), built or rebuilt first where its pointmap is new."""
        with self._lock:
            stale = []
            for k, kf in keyframes:
                if self._source.get(k) is kf.pointmap:
                    self._sensor.pop(k, None)  # unchanged since its row was built: its pointmap has settled
                else:
                    stale.append((k, kf))
            if stale:
                self._write(stale)
            rows = torch.tensor([self._slot[k] for k, _ in keyframes], dtype=torch.int64).to(self.device)
            assert self.depth is not None and self.confidence is not None  # every keyframe's row is written
            return self.depth, self.confidence, rows

    def _write(self, stale: list[tuple[int, Keyframe]]) -> None:
        built = []
        for k, kf in stale:
            if self.anchor and k not in self._sensor:
                self._sensor[k] = sensor_depth(kf, self.device)
            built.append(anchored_rows(kf, self.anchor, self.device, self._sensor.get(k)))
        capacity = 0 if self.depth is None else self.depth.shape[0]
        if self._used + len(built) > capacity:
            self._grow({k for k, _ in stale}, len(built), built[0][0].numel())
        assert self.depth is not None and self.confidence is not None  # _grow made them when there were none
        start = self._used
        self.depth[start:start + len(built)] = torch.stack([z for z, _ in built])
        self.confidence[start:start + len(built)] = torch.stack([C for _, C in built])
        for n, (k, kf) in enumerate(stale):
            self._slot[k], self._source[k] = start + n, kf.pointmap
        self._used = start + len(built)

    def _grow(self, rebuilt: set[int], extra: int, P: int) -> None:
        """New planes holding the live rows (those not about to be rebuilt), with room for ``extra`` more."""
        live = [k for k in self._slot if k not in rebuilt]
        capacity = max(self.MIN_CAPACITY, int(self.GROWTH * (len(live) + extra)) + 1)
        depth = torch.zeros(capacity, P, dtype=torch.float32, device=self.device)
        confidence = torch.zeros_like(depth)
        if live:
            assert self.depth is not None and self.confidence is not None  # live rows live in them
            old = torch.tensor([self._slot[k] for k in live], dtype=torch.int64).to(self.device)
            depth[: len(live)] = self.depth.index_select(0, old)
            confidence[: len(live)] = self.confidence.index_select(0, old)
        for n, k in enumerate(live):
            self._slot[k] = n
        for k in rebuilt:
            self._slot.pop(k, None)
        self.depth, self.confidence, self._used = depth, confidence, len(live)
