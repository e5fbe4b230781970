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

`Backend` is a façade: `Backend.__init__` builds its parts, one module each, and hands each its collaborators —
the `graph.FactorGraph` (edges and adjacency), the `poses.PoseStore` (the lock, the resumed keyframes, the
write-back), the `keyframe_edges.EdgeBuilder`, the `loop_closure.LoopCloser`, the `relocalisation.Relocaliser`,
the `solve_schedule.SolveScheduler` and the work's runner (`deferred.InlineWork` or `deferred.DeferredWork`).
Each part keeps its own counters; `Backend.summary` merges them.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np
import torch

from ..config import BackendConfig, GeometryPoseConfig, MatchingConfig, RelocConfig
from ..frames import Frame
from ..mapping.keyframes import KeyframeMap
from ..timing import StageTimer
from ..tracking.protocols import PairSource
from .confidence_map import ConfidenceMap
from .deferred import DeferredWork, InlineWork
from .edges import MatchWeights
from .graph import CONSECUTIVE, RELOC, Edge, FactorGraph
from .keyframe_edges import EdgeBuilder
from .loop_closure import LoopCloser
from .planes import AnchoredPlanes
from .poses import PoseStore
from .records import KeyframeCosts, SolveRecord
from .relocalisation import Relocalisation, Relocaliser
from .settings import resolve_settings
from .solve_schedule import SolveScheduler

__all__ = ["Backend", "Relocalisation", "SolveRecord"]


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
        self.cfg, self.map, self.retrieval = cfg, keyframes, retrieval
        self.settings = resolve_settings(cfg, solve_policy=frontend.solve_policy, metric_depth=frontend.metric_depth,
                                         pixel_stride=frontend.pixel_stride, correspondences=frontend.correspondences,
                                         concurrent=frontend.concurrent_backend, device=device)
        self.graph = FactorGraph()
        self.poses = PoseStore(keyframes)
        self.timer = StageTimer(sync=sync)  # describe, query, verify, edges, check (ms, all keyframes); solves: their stats
        self.costs = KeyframeCosts()
        phi = (ConfidenceMap.load(cfg.confidence_map) if cfg.confidence_map else ConfidenceMap.default()) \
            if frontend.learned_confidence else None
        self.edges = EdgeBuilder(cfg, matching, self.settings, frontend, keyframes, self.graph, self.poses,
                                 MatchWeights(phi, cfg.q_min), retrieval, self.timer)
        self.loops = LoopCloser(cfg, geometry if geometry is not None else GeometryPoseConfig(), min_gap, frontend,
                                keyframes, self.graph, self.poses, self.edges, retrieval, self.timer)
        self.relocaliser = Relocaliser(reloc, frontend, keyframes, self.poses, self.edges, self.loops, retrieval)
        self.work = DeferredWork() if self.settings.mode == "deferred" else InlineWork()
        self.scheduler = SolveScheduler(cfg, self.settings, keyframes, self.graph, self.poses, self.edges,
                                        AnchoredPlanes(anchor, device), self.work, self.costs, self.timer, device)

    # -- the interface the pipeline uses ----------------------------------------------------------

    def add_keyframe(self, k: int, reloc: Relocalisation | None = None, tracked: bool = True,
                     parent: int | None = None) -> None:
        """Connect keyframe k (consecutive + loop edges, or its relocalisation edges) and solve.

        ``tracked`` is False for a keyframe started at a guessed pose after tracking was lost: it gets no
        consecutive edge (matches made at a guessed pose measure nothing and would fight a later loop edge),
        so it starts a part of the graph of its own until a loop edge joins it to the rest. ``parent``: the
        keyframe it was tracked against, which the consecutive edge joins (None: k − 1).

        Deferred mode: the work runs on the background thread; the previous keyframe's is joined first."""
        self.work.run(lambda: self._connect(k, reloc, tracked, k - 1 if parent is None else parent))

    def add_revisit(self, i: int, j: int, T_ij: np.ndarray) -> None:
        """A tracked frame made existing keyframe j current again after keyframe i (`pipeline.revisit`): an edge
        (i, j) matched from the measured relative pose ``T_ij`` (j's camera in i's), unless the graph has one or
        the current poses already explain it (within ``backend.redundant_px``); a solve when it is new."""
        self.work.run(lambda: self._connect_revisit(i, j, T_ij))

    def add_resumed_keyframe(self, k: int) -> None:
        """Keyframe k of a resumed map (`pow3rmap.pipeline.Pipeline.resume_from`): indexed for retrieval, so
        frames of the new session can relocalise against it and close loops with it, and held where the first
        session left it (its edges are not stored, so no solve moves it; new edges move the new keyframes)."""
        kf = self.map.keyframes[k]
        if self.retrieval is not None:
            with self.timer("describe"):
                self.edges.remember(k, self.retrieval.describe(kf.frame, known=kf.features))
        self.poses.freeze_below(k + 1)

    def relocalise(self, frame: Frame, features=None, strict: bool | None = None,
                   T_WC_guess: np.ndarray | None = None) -> Relocalisation | None:
        """Place a lost frame against the map (`relocalisation.Relocaliser.relocalise`), once pending solves are
        done; None when it cannot be placed."""
        if not self.relocaliser.ready():
            return None
        self.wait()
        return self.relocaliser.relocalise(frame, features, strict, T_WC_guess)

    def pose(self, k: int) -> np.ndarray:
        """Keyframe k's current T_WC (consistent with a solve running on the worker thread)."""
        return self.poses.pose(k)

    def join(self) -> None:
        """Deferred mode: wait for the keyframe work on the background thread and write its poses (`deferred`);
        nothing otherwise."""
        self.work.join()

    def wait(self) -> None:
        """Block until the deferred work is joined and no solve is pending or running; re-raise a worker failure."""
        self.work.join()
        self.scheduler.wait()

    def close(self) -> None:
        """Finish pending work and stop the background threads."""
        self.wait()
        self.scheduler.close()
        self.work.close()

    @property
    def solves(self) -> list[SolveRecord]:
        return self.scheduler.records

    @property
    def keyframe_ms(self) -> dict[int, float]:
        """Keyframe → the backend wall time (ms) it caused: edges, loops, solves."""
        return self.costs.as_dict()

    @property
    def resolved(self) -> dict:
        """Setting → what its "auto" became (`settings.ResolvedSettings.as_dict`), for summary.json."""
        return self.settings.as_dict()

    def summary(self) -> dict:
        """Counters and timings for summary.json's ``backend``; ``resolved`` holds what the "auto" settings
        resolved to in this run (config.yaml keeps what was asked for)."""
        solve = self.scheduler.stats
        s = {**solve.__dict__, **self.loops.stats.__dict__, **self.relocaliser.stats.__dict__}
        s.update(edges=len(self.graph), consecutive_edges=self.graph.count(CONSECUTIVE),
                 reloc_edges=self.graph.count(RELOC), mode=self.settings.mode,
                 correspondences=sum(len(d) for d in self.graph.directed()), resolved=self.resolved)
        s.update(self.costs.percentiles(), **self.work.summary())
        stages = {**self.timer.totals_ms, "solve": solve.solve_ms} if solve.solves else self.timer.totals_ms
        s["stage_ms"] = {k: round(v, 3) for k, v in stages.items()}  # totals over the run
        return s

    # -- a keyframe's work (on the background thread in deferred mode) ----------------------------

    def _connect(self, k: int, reloc: Relocalisation | None, tracked: bool, parent: int) -> None:
        t0 = time.perf_counter()
        new: list[Edge] = []
        if reloc is not None:
            for edge in reloc.edges:
                self.edges.accept(edge)
                new.append(edge)
            self.edges.remember(k, reloc.features)
        else:
            if k > 0 and tracked:  # built now, while its pass is at hand: a later solve costs no more for it
                edge = self.edges.edge(parent, k, CONSECUTIVE)
                self.edges.accept(edge)
                new.append(edge)
            new += self.loops.close(k)
        constraints = [e for e in new if e.kind != CONSECUTIVE]
        if k > 0 and (self.settings.every_keyframe or constraints):
            self.scheduler.request(self.scheduler.window(k, new, constraints))
        self.costs.charge(k, (time.perf_counter() - t0) * 1e3)

    def _connect_revisit(self, i: int, j: int, T_ij: np.ndarray) -> None:
        t0 = time.perf_counter()
        edge = self.loops.revisit(i, j, T_ij)
        if edge is not None:
            self.scheduler.request(self.scheduler.window(j, [edge], [edge]))
        self.costs.charge(j, (time.perf_counter() - t0) * 1e3)
