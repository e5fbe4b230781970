"""When the backend solves, over which keyframes, and on which thread.

A new keyframe asks for a solve (`SolveScheduling._request_solve`) when the backend solves on every keyframe
or when a loop or relocalisation edge arrived. With ``backend.scope: local`` the solve frees the keyframes
the new edges touch and their neighbours within ``local_hops`` edges (`SolveScheduling._solve_window`); a new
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

import numpy as np
import torch

from ..geometry.camera import pixel_rays
from ..geometry.lie import Sim3
from .graph import DirectedEdge, Edge, component_roots, gauge_keyframes
from .solver import KeyframeData, median_pixel_error, solve_graph
from .state import BackendState, SolveRecord

log = logging.getLogger(__name__)


class SolveScheduling(BackendState):
    """The solve part of `backend.Backend`: choosing a solve's window, running it now or on the worker, and
    writing its poses back.

    Uses of the backend: ``cfg`` (the ``backend`` section), ``map``, ``graph``, ``stats``, ``solves``,
    ``keyframe_ms``, ``timer``, ``device``, ``settings``, ``_lock``, ``_worker``, ``_anchored``, ``_rays``,
    ``_frozen``, and `keyframe_edges.EdgeBuilding`'s ``_within``, ``_keyframe`` and ``_pose_error_px``.
    """

    def join(self) -> None:
        """Deferred mode: wait for the keyframe work on the background thread and write its poses (`deferred`);
        nothing otherwise."""
        if self._deferred is not None:
            self._deferred.join()

    def wait(self) -> None:
        """Block until no solve is pending or running (thread mode), or the deferred work is joined; re-raise a
        worker failure."""
        self.join()
        if self._worker is not None:
            self._worker.wait()
            if self._worker.error is not None:
                raise self._worker.error

    def close(self) -> None:
        """Finish pending work and stop the worker thread."""
        self.wait()
        if self._worker is not None:
            self._worker.stop()
            self._worker = None
        if self._deferred is not None:
            self._deferred.close()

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
        worst = max(median_pixel_error(reindexed([d], local), poses, data, self.cfg) for d in directed)
        if worst > self.cfg.global_px:
            log.info("backend: a new edge is %.1f px from the current poses: global solve", worst)
            return True
        return False

    def _charge(self, k: int, ms: float) -> None:
        with self._lock:
            self.keyframe_ms[k] = self.keyframe_ms.get(k, 0.0) + ms

    def _request_solve(self, window: set[int] | None) -> None:
        if self._worker is None:
            self._solve(window, len(self.map) - 1)
        else:
            self._worker.request(window)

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
        fixed += [local[k] for k in unanchored_components(ids, directed, set(ids) - free)]
        solution = solve_graph(poses, data, reindexed(directed, local), fixed, self.cfg,
                               fix_scale=self.settings.fix_scale)
        self._write_back(Sim3(solution.poses).matrix().cpu().numpy(), local, free, N)
        ms = (time.perf_counter() - t0) * 1e3
        self._count(solution, window is None, trigger, len(free), len(directed), ms)

    def _write_back(self, new: np.ndarray, local: dict[int, int], free: set[int], N: int) -> None:
        """The solved poses ``new`` (rows ``local``) of the ``free`` keyframes into the map; keyframes added while
        solving (index ≥ N) move with the last solved keyframe, the one they were tracked from. In deferred mode
        the write waits for the join (`deferred.DeferredWork.hold`)."""
        if self._deferred is not None:
            self._deferred.hold(lambda: self._apply_poses(new, local, free, N))
        else:
            self._apply_poses(new, local, free, N)

    def _apply_poses(self, new: np.ndarray, local: dict[int, int], free: set[int], N: int) -> None:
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

    def _count(self, solution, is_global: bool, trigger: int, freed: int, edges: int, ms: float) -> None:
        """A finished solve's counters (`backend.BackendStats`) and its `SolveRecord`."""
        self.stats.solves += 1
        self.stats.iterations += solution.iterations
        self.stats.last_cost = solution.final_cost
        self.stats.solve_ms += ms
        scope = "global" if is_global else "local"
        if is_global:
            self.stats.global_solves += 1
        else:
            self.stats.local_solves += 1
        self.solves.append(SolveRecord(trigger, scope, freed, edges, solution.correspondences,
                                       solution.iterations, ms))
        if self._worker is not None:
            self._charge(trigger, ms)  # on the worker: add_keyframe's own time did not include it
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
