"""The backend of Fig. 2 (4, 5): edges for every new keyframe, loop closure, relocalisation, the solve.

On every new keyframe k (paper Sec. III-E; docs/backend.md §On every new keyframe):

1. the edge to the previous keyframe, always kept (``consecutive``; `keyframe_edges`);
2. retrieval: loop edges to the keyframes the database returns (`loop_closure`);
3. a Gauss-Newton solve (`solver.solve_graph`) on the anchored keyframes (`planes`), over the keyframes the
   new edges touch or over the whole graph, when and where `solve_schedule` says.

A lost frame is relocalised against the map (`relocalisation`). The ``auto`` settings are resolved once, by
`settings.resolve_settings`, kept as `Backend.settings` and reported as `Backend.resolved`.

Modes: ``single`` runs the solve inside `add_keyframe` (deterministic); ``deferred`` runs all of
`add_keyframe`'s work on one background thread, joined at points the pipeline defines (`deferred`: outputs
identical to ``single``, while the front end tracks on the other core); ``thread`` runs the solve on one
background thread, so the front end goes on tracking. Edges are always built on the caller's thread
(they use the network, which is not shared between threads); the solve works on a snapshot of poses
and keyframe depths and writes back under a lock, carrying keyframes added meanwhile along with the
keyframe they were tracked from.

`Backend` is this module's class; its parts are mixins, one module each, each naming what it uses of it.
"""

from __future__ import annotations

import threading
import time
from typing import Callable

import numpy as np
import torch

from ..config import BackendConfig, GeometryPoseConfig, MatchingConfig, RelocConfig
from ..mapping.keyframes import KeyframeMap
from ..timing import StageTimer
from ..tracking.protocols import PairSource
from .confidence_map import ConfidenceMap
from .edges import MatchWeights
from .graph import CONSECUTIVE, LOOP, RELOC, Edge, FactorGraph
from .keyframe_edges import EdgeBuilding
from .loop_closure import LoopClosure
from .planes import AnchoredPlanes
from .relocalisation import Relocalisation, Relocalising
from .settings import resolve_settings
from .solve_schedule import SolveScheduling
from .deferred import DeferredWork
from .solve_worker import SolveWorker
from .state import BackendStats, SolveRecord

__all__ = ["Backend", "BackendStats", "Relocalisation", "SolveRecord"]


class Backend(EdgeBuilding, LoopClosure, Relocalising, SolveScheduling):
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
        self.settings = resolve_settings(cfg, solve_policy=frontend.solve_policy, metric_depth=frontend.metric_depth,
                                         pixel_stride=frontend.pixel_stride, correspondences=frontend.correspondences,
                                         concurrent=frontend.concurrent_backend, device=device)
        self._features: dict[int, object] = {}
        self._frozen = 0  # keyframes below this index came from a resumed map: no solve moves them
        self._adjacent: dict[int, set[int]] = {}  # every edge's keyframes (solve windows, redundancy)
        self._anchored = AnchoredPlanes(anchor, device)  # the keyframes' anchored depths, resident on the device
        self.keyframe_ms: dict[int, float] = {}  # backend wall time each keyframe caused (edges, loops, solves)
        self.solves: list[SolveRecord] = []
        self._rays: torch.Tensor | None = None
        self.timer = StageTimer(sync=sync)  # describe, query, verify, edges, check (ms, all keyframes); solves: stats.solve_ms
        self._lock = threading.Lock()  # keyframe poses: written by the solve, read by the front end
        self._worker: SolveWorker | None = None
        self._deferred = DeferredWork() if self.settings.mode == "deferred" else None
        if cfg.mode == "thread":
            self._worker = SolveWorker(self._lock, lambda window: self._solve(window, len(self.map) - 1))

    # -- the interface the pipeline uses ----------------------------------------------------------

    def add_keyframe(self, k: int, reloc: Relocalisation | None = None, tracked: bool = True,
                     parent: int | None = None) -> None:
        """Connect keyframe k (consecutive + loop edges, or its relocalisation edges) and solve.

        ``tracked`` is False for a keyframe started at a guessed pose after tracking was lost: it gets no
        consecutive edge (matches made at a guessed pose measure nothing and would fight a later loop edge),
        so it starts a part of the graph of its own until a loop edge joins it to the rest. ``parent``: the
        keyframe it was tracked against, which the consecutive edge joins (None: k − 1).

        Deferred mode: the work runs on the background thread; the previous keyframe's is joined first."""
        self._run(lambda: self._connect(k, reloc, tracked, k - 1 if parent is None else parent))

    def add_revisit(self, i: int, j: int, T_ij: np.ndarray) -> None:
        """A tracked frame made existing keyframe j current again after keyframe i (`pipeline.revisit`): an edge
        (i, j) matched from the measured relative pose ``T_ij`` (j's camera in i's), unless the graph has one or
        the current poses already explain it (within ``backend.redundant_px``); a solve when it is new."""
        self._run(lambda: self._connect_revisit(i, j, T_ij))

    def _run(self, work) -> None:
        """``work`` now, or (deferred mode) on the background thread after the previous work is joined."""
        if self._deferred is None:
            work()
            return
        self._deferred.join()
        self._deferred.submit(work)

    def _connect_revisit(self, i: int, j: int, T_ij: np.ndarray) -> None:
        """`add_revisit`'s work."""
        t0 = time.perf_counter()
        if not self.graph.has_edge(i, j):
            self.stats.revisit_candidates += 1
            cand = self._candidate(i, j, LOOP, T_ck=T_ij, redundant_if_explained=True)
            if cand.redundant:
                self.stats.redundant_candidates += 1
            elif cand.edge is not None and cand.fraction >= self.cfg.min_match_fraction:
                self._accept(cand.edge)
                self.stats.revisit_edges += 1
                self._request_solve(self._solve_window(j, [cand.edge], [cand.edge]))
        self._charge(j, (time.perf_counter() - t0) * 1e3)

    def _connect(self, k: int, reloc: Relocalisation | None, tracked: bool, parent: int) -> None:
        """`add_keyframe`'s work."""
        t0 = time.perf_counter()
        new: list[Edge] = []
        if reloc is not None:
            for edge in reloc.edges:
                self._accept(edge)
                new.append(edge)
            self._remember(k, reloc.features)
        else:
            if k > 0 and tracked:  # built now, while its pass is at hand: a later solve costs no more for it
                edge = self._edge(parent, k, CONSECUTIVE)
                self._accept(edge)
                new.append(edge)
            new += self._close_loops(k)
        constraints = [e for e in new if e.kind != CONSECUTIVE]
        if k > 0 and (self.settings.every_keyframe or constraints):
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

    def pose(self, k: int) -> np.ndarray:
        """Keyframe k's current T_WC (consistent with a solve running on the worker thread)."""
        with self._lock:
            return self.map.keyframes[k].T_WC.copy()

    @property
    def resolved(self) -> dict:
        """Setting → what its "auto" became (`settings.ResolvedSettings.as_dict`), for summary.json."""
        return self.settings.as_dict()

    def summary(self) -> dict:
        """Counters and timings for summary.json's ``backend``; ``resolved`` holds what the "auto" settings
        resolved to in this run (config.yaml keeps what was asked for)."""
        s = self.stats.as_dict()
        s.update(edges=len(self.graph), consecutive_edges=self.graph.count(CONSECUTIVE),
                 reloc_edges=self.graph.count(RELOC), mode=self.settings.mode,
                 correspondences=sum(len(d) for d in self.graph.directed()), resolved=self.resolved)
        with self._lock:
            ms = np.array(list(self.keyframe_ms.values()), dtype=np.float64)
        if ms.size:
            s.update(keyframe_ms_median=float(np.median(ms)), keyframe_ms_p95=float(np.percentile(ms, 95)),
                     keyframe_ms_max=float(ms.max()))
        if self._deferred is not None:
            d = self._deferred
            s.update(joins=d.joins, joins_waited=d.waited, join_wait_ms=round(1e3 * d.wait_s, 3))
        stages = {**self.timer.totals_ms, "solve": self.stats.solve_ms} if self.stats.solves else self.timer.totals_ms
        s["stage_ms"] = {k: round(v, 3) for k, v in stages.items()}  # totals over the run
        return s
