"""When the backend solves, over which keyframes, and on which thread.

A new keyframe asks for a solve (`SolveScheduler.request`) when the backend solves on every keyframe
or when a loop or relocalisation edge arrived. With ``backend.scope: local`` the solve frees the keyframes
the new edges touch and their neighbours within ``local_hops`` edges (`SolveScheduler.window`); a new
constraint the current poses do not explain (more than ``global_px`` off) makes it global.

``backend.mode: single`` solves at once, on the caller's thread; ``deferred`` runs the whole keyframe's work,
solve included, on a background thread and writes its poses at the pipeline's next join (`deferred`); ``thread`` hands the window to `SolveWorker`,
one background thread, and windows asked for while a solve runs are merged into the next one. A solve works
on a snapshot of poses and anchored depths (`planes.AnchoredPlanes`) and writes back under the backend's lock,
carrying keyframes added meanwhile along with the keyframe they were tracked from.
"""

from __future__ import annotations

import logging
import time
from typing import Protocol

import numpy as np
import torch

from ..config import BackendConfig
from ..geometry.camera import pixel_rays
from ..geometry.lie import Sim3
from ..mapping.keyframes import KeyframeMap
from ..timing import StageTimer
from .graph import DirectedEdge, Edge, FactorGraph, component_roots, gauge_keyframes
from .keyframe_edges import EdgeBuilder
from .planes import AnchoredPlanes
from .poses import PoseStore
from .records import KeyframeCosts, SolveRecord, SolveStats
from .settings import ResolvedSettings
from .solver import KeyframeData, median_pixel_error, solve_graph
from .solve_worker import SolveWorker

log = logging.getLogger(__name__)


class PoseWrites(Protocol):
    """Where a solve's write-back goes: at once (`deferred.InlineWork`) or at the next join (`deferred.DeferredWork`)."""

    def hold(self, write) -> None: ...


class SolveScheduler:
    """Choosing a solve's window, running it now or on the worker (``backend.mode: thread``), writing its poses."""

    def __init__(self, cfg: BackendConfig, settings: ResolvedSettings, keyframes: KeyframeMap, graph: FactorGraph,
                 poses: PoseStore, edges: EdgeBuilder, planes: AnchoredPlanes, writes: PoseWrites,
                 costs: KeyframeCosts, timer: StageTimer, device: torch.device):
        """``cfg``: the ``backend`` section; ``edges`` compares a measured pose with the current ones; ``planes``:
        the keyframes' anchored depths on ``device``; ``writes``: when a solve's poses reach the map."""
        self.cfg, self.settings, self.map, self.graph, self.poses = cfg, settings, keyframes, graph, poses
        self.edges, self.planes, self.writes, self.costs = edges, planes, writes, costs
        self.timer, self.device = timer, device
        self.stats = SolveStats()
        self.records: list[SolveRecord] = []
        self._rays: torch.Tensor | None = None
        self.worker = (SolveWorker(poses.lock, lambda window: self.solve(window, len(self.map) - 1))
                       if cfg.mode == "thread" else None)

    def wait(self) -> None:
        """Block until no solve is pending or running on the worker; re-raise a worker failure."""
        if self.worker is not None:
            self.worker.wait()
            if self.worker.error is not None:
                raise self.worker.error

    def close(self) -> None:
        """Finish pending solves and stop the worker thread."""
        self.wait()
        if self.worker is not None:
            self.worker.stop()
            self.worker = None

    def window(self, k: int, new: list[Edge], constraints: list[Edge]) -> set[int] | None:
        """The keyframes the solve for keyframe k frees: None (all) for a global solve."""
        if self.cfg.scope == "global":
            return None
        if constraints:
            with self.timer("check"):
                if self._unexplained(constraints):
                    return None
        touched = {k} | {e.i for e in new} | {e.j for e in new}
        return self.graph.within(touched, self.cfg.local_hops)

    def request(self, window: set[int] | None) -> None:
        """A solve over ``window``: now, or next on the worker (merged with a window still pending)."""
        if self.worker is None:
            self.solve(window, len(self.map) - 1)
        else:
            self.worker.request(window)

    def _unexplained(self, edges: list[Edge]) -> bool:
        """Does any of these edges disagree with the current poses by more than ``global_px``? An edge matched
        from a measured relative pose is compared by that pose; the others by their median reprojection error."""
        for e in edges:
            if e.T_ij is not None:
                px = self.edges.pose_error_px(self.map.keyframes[e.i], self.edges.keyframe(e.j), e.T_ij)
                if px > self.cfg.global_px:
                    log.info("backend: edge %d-%d is %.1f px from the current poses: global solve", e.i, e.j, px)
                    return True
        directed = [d for e in edges if e.T_ij is None for d in (e.forward, e.backward) if len(d) > 0]
        if not directed:
            return False
        ids = sorted({d.i for d in directed} | {d.j for d in directed})
        poses, data, local = self._snapshot(ids)
        worst = max(median_pixel_error(reindexed([d], local), poses, data, self.cfg) for d in directed)
        if worst > self.cfg.global_px:
            log.info("backend: a new edge is %.1f px from the current poses: global solve", worst)
            return True
        return False

    def _snapshot(self, ids: list[int]) -> tuple[torch.Tensor, KeyframeData, dict[int, int]]:
        """Poses (len(ids), 8) and keyframe data of the keyframes ``ids``, and keyframe → row."""
        keyframes = self.map.keyframes[:]  # the list may grow meanwhile; entries are stable
        chosen = [keyframes[k] for k in ids]
        T = self.poses.stack(chosen)
        poses = Sim3.from_matrix(torch.as_tensor(T, dtype=torch.float64, device=self.device)).data
        depth, confidence, rows = self.planes.planes(list(zip(ids, chosen)))
        first = chosen[0]
        H, W = first.pointmap.C.shape
        K = torch.as_tensor(first.K, dtype=torch.float64)
        if self._rays is None:  # every keyframe shares K: the pixel rays are computed once
            self._rays = pixel_rays(H, W, K).float().to(self.device)
        data = KeyframeData(depth, confidence, self._rays, K.float().to(self.device), H, W, rows=rows)
        return poses, data, {k: r for r, k in enumerate(ids)}

    def solve(self, window: set[int] | None, trigger: int) -> None:
        """One solve over ``window`` (None = every keyframe): the edges touching it, their other keyframes
        fixed, plus the graph's gauge keyframes; asked for by keyframe ``trigger``."""
        t0 = time.perf_counter()
        N = len(self.map)
        everything = [d for d in self.graph.directed() if d.i < N and d.j < N]
        gauge = set(gauge_keyframes(N, everything)) | set(range(self.poses.frozen))  # and a resumed map's keyframes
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
        fixed += [local[k] for k in unanchored_components(ids, directed, set(ids) - free)]
        solution = solve_graph(poses, data, reindexed(directed, local), fixed, self.cfg,
                               fix_scale=self.settings.fix_scale)
        new = Sim3(solution.poses).matrix().cpu().numpy()
        self.writes.hold(lambda: self.poses.write(new, local, free, N))
        self._count(solution, window is None, trigger, len(free), len(directed), (time.perf_counter() - t0) * 1e3)

    def _count(self, solution, is_global: bool, trigger: int, freed: int, edges: int, ms: float) -> None:
        """A finished solve's counters (`records.SolveStats`) and its `SolveRecord`."""
        self.stats.solves += 1
        self.stats.iterations += solution.iterations
        self.stats.last_cost = solution.final_cost
        self.stats.solve_ms += ms
        scope = "global" if is_global else "local"
        if is_global:
            self.stats.global_solves += 1
        else:
            self.stats.local_solves += 1
        self.records.append(SolveRecord(trigger, scope, freed, edges, solution.correspondences,
                                        solution.iterations, ms))
        if self.worker is not None:
            self.costs.charge(trigger, ms)  # on the worker: add_keyframe's own time did not include it
        if solution.status == "singular":
            self.stats.singular_solves += 1


def reindexed(directed: list[DirectedEdge], local: dict[int, int]) -> list[DirectedEdge]:
    """The same correspondences with keyframe indices replaced by rows of the solve (no copies)."""
    return [DirectedEdge(local[d.i], local[d.j], d.pix_j, d.pix_i, d.q) for d in directed]


def unanchored_components(ids: list[int], directed: list[DirectedEdge], fixed: set[int]) -> list[int]:
    """The lowest keyframe of each connected part of the solve's graph that holds no fixed keyframe (its
    gauge would otherwise be free)."""
    roots = component_roots(ids, directed)
    return sorted(set(roots.values()) - {roots[k] for k in fixed})
