"""The backend of Fig. 2 (4, 5): edges for every new keyframe, loop closure, relocalisation, the solve.

On every new keyframe k (spec §7.1, paper Sec. III-E):

1. the edge to the previous keyframe, always kept (``consecutive``);
2. retrieval: the keyframe's features query the database (top k above the score floor, keyframes
   older than ``retrieval.min_gap``) and are then inserted; each candidate c is passed in both
   directions and matched, and becomes a ``loop`` edge when min(match fraction) ≥ ω_l;
3. one Gauss-Newton solve over the whole graph (`solver.solve_graph`) on the anchored keyframes.

Relocalisation (a lost frame): the frame queries the database without being inserted; it becomes a
keyframe only if every candidate (``reloc.strict``) clears ``reloc.min_match_fraction``; its pose
starts from the first candidate's, moved by the relative pose the pass (or the feature RANSAC of the
sensor front end) gives, and a solve follows. Tracking continues from the relocalised keyframe.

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

import numpy as np
import torch

from ..config import Config
from ..frames import Frame
from ..geometry.camera import backproject_depth
from ..geometry.lie import Sim3
from ..mapping.keyframes import Keyframe, KeyframeMap
from ..models.base import Pointmap
from .confidence_map import ConfidenceMap
from .edges import MatchWeights, match_direction
from .graph import CONSECUTIVE, LOOP, RELOC, Edge, FactorGraph, gauge_keyframes
from .solver import KeyframeData, solve_graph

log = logging.getLogger(__name__)

SENSOR_PIXEL_STRIDE = 4  # backend.pixel_stride when null, for the sensor front end (see BackendConfig)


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
    last_cost: float = float("nan")

    def as_dict(self) -> dict:
        return dict(self.__dict__)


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


class Backend:
    """Factor graph, retrieval database and the global solve, behind one small interface."""

    def __init__(self, cfg: Config, frontend, keyframes: KeyframeMap, retrieval, device: torch.device):
        self.cfg = cfg
        self.frontend = frontend
        self.map = keyframes
        self.retrieval = retrieval
        self.device = device
        self.graph = FactorGraph()
        self.stats = BackendStats()
        phi = None
        if frontend.learned_confidence:
            path = cfg.backend.confidence_map
            phi = ConfidenceMap.load(path) if path else ConfidenceMap.default()
        self.weights = MatchWeights(phi, cfg.backend.q_min)
        policy = cfg.backend.solve
        if policy == "auto":
            policy = "on_loop" if frontend.name == "icp" else "every_keyframe"
        self._solve_every_keyframe = policy == "every_keyframe"
        stride = cfg.backend.pixel_stride
        self._pixel_stride = stride if stride is not None else (SENSOR_PIXEL_STRIDE if frontend.name == "icp" else 1)
        self._features: dict[int, object] = {}
        self._unbuilt: list[tuple[int, int]] = []  # consecutive edges deferred by the on_loop policy
        self._lock = threading.Lock()  # keyframe poses: written by the solve, read by the front end
        self._thread: threading.Thread | None = None
        self._pending = False
        self._wake = threading.Condition(self._lock)
        self._stop = False
        self._error: BaseException | None = None
        if cfg.backend.mode == "thread":
            self._thread = threading.Thread(target=self._worker, name="pow3rmap-backend", daemon=True)
            self._thread.start()

    # -- the interface the pipeline uses ----------------------------------------------------------

    def add_keyframe(self, k: int, reloc: Relocalisation | None = None) -> None:
        """Connect keyframe k (consecutive + loop edges, or its relocalisation edges) and solve."""
        loops_before = self.stats.loop_edges
        if reloc is not None:
            for edge in reloc.edges:
                self._accept(edge)
            self._remember(k, reloc.features)
        else:
            if k > 0 and self._solve_every_keyframe:
                self._accept(self._edge(k - 1, k, CONSECUTIVE))
            elif k > 0:  # built when a solve needs it: until then the tracked poses are the answer
                self._unbuilt.append((k - 1, k))
                self.map.edges.append((k - 1, k))
            self._close_loops(k)
        new_constraint = reloc is not None or self.stats.loop_edges > loops_before
        if k > 0 and (self._solve_every_keyframe or new_constraint):
            self._request_solve()

    def relocalise(self, frame: Frame) -> Relocalisation | None:
        """Try to place a lost frame against the map; None when retrieval or the matches say no."""
        if self.retrieval is None or not self.cfg.reloc.enabled or not self.map:
            return None
        self.wait()
        self.stats.reloc_attempts += 1
        features = self.retrieval.describe(frame)
        hits = self.retrieval.query(features)  # retrieval.k candidates above retrieval.min_score
        if not hits:
            return None
        n = len(self.map)
        pointmap = self.frontend.fresh_pointmap(frame)
        first = self.map.keyframes[hits[0][0]]
        probe = Keyframe(frame.index, frame.timestamp, first.T_WC.copy(), frame.K.copy(), pointmap, frame)
        T_first_new = self._relative_pose(first, probe, hits[0][0], features)
        if T_first_new is None:
            return None
        probe.T_WC = first.T_WC @ T_first_new
        edges = []
        for c, _score in hits:
            known = T_first_new if c == hits[0][0] else None  # the first candidate's pose is already known
            cand = self._candidate(c, n, RELOC, extra={n: probe}, features_j=features, T_ck=known)
            ok = cand.edge is not None and cand.fraction >= self.cfg.reloc.min_match_fraction
            if ok:
                edges.append(cand.edge)
            elif self.cfg.reloc.strict:
                log.info("frame %d: relocalisation against keyframe %d refused (match fraction %.2f)",
                         frame.index, c, cand.fraction)
                return None
        if not edges:
            return None
        self.stats.reloc_successes += 1
        return Relocalisation(n, probe.T_WC, pointmap, edges, features)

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
        s.update(edges=len(self.graph) + len(self._unbuilt),
                 consecutive_edges=self.graph.count(CONSECUTIVE) + len(self._unbuilt),
                 reloc_edges=self.graph.count(RELOC), mode=self.cfg.backend.mode,
                 correspondences=sum(len(d) for d in self.graph.directed()))
        return s

    # -- edges ------------------------------------------------------------------------------------

    def _accept(self, edge: Edge) -> None:
        self.graph.add(edge)
        self.map.edges.append((edge.i, edge.j))
        if edge.kind == LOOP:
            self.stats.loop_edges += 1

    def _close_loops(self, k: int) -> None:
        if self.retrieval is None:
            return
        kf = self.map.keyframes[k]
        features = self.retrieval.describe(kf.frame)
        too_recent = set(range(max(0, k - self.cfg.retrieval.min_gap), k + 1))
        hits = self.retrieval.query(features, exclude=too_recent)
        self._remember(k, features)
        for c, _score in hits:
            if self.graph.has_edge(c, k):
                continue
            self.stats.loop_candidates += 1
            cand = self._candidate(c, k, LOOP, features_j=features)
            if cand.edge is not None and cand.fraction >= self.cfg.backend.min_match_fraction:
                self._accept(cand.edge)
                log.info("loop closure: keyframe %d ↔ %d (match fraction %.2f)", c, k, cand.fraction)

    def _remember(self, k: int, features) -> None:
        if self.retrieval is not None and features is not None:
            self.retrieval.add(k, features)
            self._features[k] = features

    def _keyframe(self, k: int, extra: dict | None = None) -> Keyframe:
        return extra[k] if extra and k in extra else self.map.keyframes[k]

    def _edge(self, i: int, j: int, kind: str, extra: dict | None = None) -> Edge:
        """Both directions of (i, j) from the front end's passes; the initial T_ij from the current poses."""
        kf_i, kf_j = self._keyframe(i, extra), self._keyframe(j, extra)
        T_ij = np.linalg.inv(kf_i.T_WC) @ kf_j.T_WC
        stride = self._pixel_stride
        fwd, f_fwd = match_direction(i, j, self.frontend.pair_pass(kf_i, kf_j, T_ij), kf_i.pointmap.C,
                                     kf_j.pointmap.C, self.weights, self.cfg.matching, stride)
        bwd, f_bwd = match_direction(j, i, self.frontend.pair_pass(kf_j, kf_i, np.linalg.inv(T_ij)), kf_j.pointmap.C,
                                     kf_i.pointmap.C, self.weights, self.cfg.matching, stride)
        return Edge(i, j, kind, fwd, bwd, min(f_fwd, f_bwd))

    def _candidate(self, c: int, k: int, kind: str, extra: dict | None = None, features_j=None,
                   T_ck: np.ndarray | None = None) -> _Candidate:
        """A retrieved keyframe c for keyframe (or probe) k: relative pose if the front end needs one (``T_ck``
        when the caller has it already), then the edge and its match fraction."""
        kf_c, kf_k = self._keyframe(c, extra), self._keyframe(k, extra)
        if self.frontend.needs_initial_pose:
            if T_ck is None:
                T_ck = self._relative_pose(kf_c, kf_k, c, features_j)
            if T_ck is None:
                return _Candidate(None, 0.0)
            # Matching starts from T_ck: pose k (a copy) as if it were there, c unchanged.
            moved = Keyframe(kf_k.frame_index, kf_k.timestamp, kf_c.T_WC @ T_ck, kf_k.K, kf_k.pointmap, kf_k.frame)
            extra = {**(extra or {}), k: moved}
        edge = self._edge(c, k, kind, extra)
        return _Candidate(edge, edge.match_fraction)

    def _relative_pose(self, kf_c: Keyframe, kf_k: Keyframe, c: int, features_k) -> np.ndarray | None:
        """T_ck (k's camera into c's) to start matching from: from the pass (network front ends) or
        feature RANSAC refined by ICP (sensor)."""
        features_c = self._features.get(c)
        return self.frontend.relative_pose(kf_c, kf_k, self.retrieval, features_c, features_k)

    # -- the solve --------------------------------------------------------------------------------

    def _request_solve(self) -> None:
        for i, j in self._unbuilt:  # on the caller's thread, like every pass (see the module docstring)
            self.graph.add(self._edge(i, j, CONSECUTIVE))
        self._unbuilt.clear()
        if self._thread is None:
            self._solve()
            return
        with self._wake:
            self._pending = True
            self._wake.notify_all()

    def _worker(self) -> None:
        while True:
            with self._wake:
                while not self._pending and not self._stop:
                    self._wake.wait()
                if self._stop and not self._pending:
                    return
            try:
                self._solve()
            except BaseException as exc:  # handed to the front end by wait(): a bug must not hang the run
                self._error = exc
            with self._wake:
                self._pending = False
                self._wake.notify_all()

    def _snapshot(self) -> tuple[torch.Tensor, KeyframeData]:
        keyframes = self.map.keyframes[:]  # the list may grow meanwhile; entries are stable
        with self._lock:
            T = np.stack([kf.T_WC for kf in keyframes])
        poses = Sim3.from_matrix(torch.as_tensor(T, dtype=torch.float64, device=self.device)).data
        return poses, keyframe_data(keyframes, anchor=self.cfg.sites.anchor, device=self.device)

    def _solve(self) -> None:
        t0 = time.perf_counter()
        poses, data = self._snapshot()
        N = poses.shape[0]
        directed = [d for d in self.graph.directed() if d.i < N and d.j < N]
        fixed = gauge_keyframes(N, directed)
        solution = solve_graph(poses, data, directed, fixed, self.cfg.backend)
        new = Sim3(solution.poses).matrix().cpu().numpy()
        with self._lock:
            keyframes = self.map.keyframes
            old_last = keyframes[N - 1].T_WC.copy()
            for k in range(N):
                keyframes[k].T_WC = new[k]
            correction = new[N - 1] @ np.linalg.inv(old_last)
            for kf in keyframes[N:]:  # added while solving: they move with the keyframe they came from
                kf.T_WC = correction @ kf.T_WC
        self.stats.solves += 1
        self.stats.iterations += solution.iterations
        self.stats.last_cost = solution.final_cost
        self.stats.solve_ms += (time.perf_counter() - t0) * 1e3
        if solution.status == "singular":
            self.stats.singular_solves += 1


def keyframe_data(keyframes: list[Keyframe], anchor: bool, device: torch.device) -> KeyframeData:
    """The solve's view of the keyframes: ray-constrained depths (anchored to the sensor where it has
    data, when ``anchor``) and canonical confidences. The anchored copy never leaves the backend."""
    depths, confs = [], []
    for kf in keyframes:
        z = kf.pointmap.X[..., 2].reshape(-1).to(device, torch.float32)
        C = kf.pointmap.C.reshape(-1).to(device, torch.float32)
        z = torch.where(torch.isfinite(z) & (C > 0), z, torch.zeros_like(z))
        if anchor and kf.frame is not None:
            sensor = torch.from_numpy(kf.frame.depth).reshape(-1).to(device, torch.float32)
            z = torch.where(sensor > 0, sensor, z)
        depths.append(z)
        confs.append(C)
    first = keyframes[0]
    H, W = first.pointmap.C.shape
    K = torch.as_tensor(first.K, dtype=torch.float64)
    rays = backproject_depth(torch.ones(H, W, dtype=torch.float64), K).reshape(-1, 3)  # K⁻¹·[u, v, 1]
    return KeyframeData(torch.stack(depths), torch.stack(confs), rays.float().to(device), K.float().to(device), H, W)
