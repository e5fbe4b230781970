"""What the backend's parts share, so that each part (`keyframe_edges`, `loop_closure`, `relocalisation`,
`solve_schedule`) reads alone and a type checker holds it to the rest:

- the records they fill: `BackendStats`, `Candidate`, `SolveRecord`;
- `BackendState`: the attributes `pow3rmap.backend.backend.Backend.__init__` sets and the methods one part calls
  on another, as declarations only (the part named beside each defines it).

This module imports no part, so the parts import it and not each other.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from .graph import Edge

if TYPE_CHECKING:
    from ..config import BackendConfig, GeometryPoseConfig, MatchingConfig, RelocConfig
    from ..mapping.keyframes import Keyframe, KeyframeMap
    from ..timing import StageTimer
    from ..tracking.protocols import PairSource
    from .edges import MatchWeights
    from .graph import FactorGraph
    from .planes import AnchoredPlanes
    from .settings import ResolvedSettings
    from .deferred import DeferredWork
    from .solve_worker import SolveWorker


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
    loop_inconsistent: int = 0  # measured poses that turn against the graph's path more than it could have drifted
    recovery_edges: int = 0  # a relocalised frame's edges to the keyframes made just before the loss
    revisit_candidates: int = 0  # a revisit's pair (keyframe left, keyframe reused) without an edge yet
    revisit_edges: int = 0  # of those, accepted (loop edges, counted in loop_edges too)
    local_solves: int = 0
    global_solves: int = 0
    last_cost: float = float("nan")

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class Candidate:
    """A retrieved keyframe's edge to the keyframe (or lost frame) it was retrieved for."""

    edge: Edge | None
    fraction: float
    redundant: bool = False  # near in the graph, and its measured relative pose agrees with the current poses
    inconsistent: bool = False  # joined by a path, and its measured pose turns against it beyond the path's drift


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


class BackendState:
    """The state every part of `Backend` works on (set in `Backend.__init__`)."""

    cfg: BackendConfig
    geometry: GeometryPoseConfig
    matching: MatchingConfig
    reloc: RelocConfig
    min_gap: int
    anchor: bool
    frontend: PairSource
    map: KeyframeMap
    retrieval: Any  # the retrieval database (pow3rmap.retrieval), or None with retrieval off
    device: torch.device
    graph: FactorGraph
    stats: BackendStats
    weights: MatchWeights
    settings: ResolvedSettings
    keyframe_ms: dict[int, float]
    solves: list[SolveRecord]
    timer: StageTimer
    _features: dict[int, object]
    _frozen: int
    _adjacent: dict[int, set[int]]
    _anchored: AnchoredPlanes
    _rays: torch.Tensor | None
    _lock: threading.Lock
    _worker: SolveWorker | None
    _deferred: DeferredWork | None

    if TYPE_CHECKING:  # defined by the parts; declared here for the parts that call them
        def pose(self, k: int) -> np.ndarray: ...  # backend
        def wait(self) -> None: ...  # solve_schedule
        def _accept(self, edge: Edge) -> None: ...  # keyframe_edges, and the rest below
        def _within(self, start: set[int], hops: int) -> set[int]: ...
        def _remember(self, k: int, features) -> None: ...
        def _keyframe(self, k: int, extra: dict | None = None) -> Keyframe: ...
        def _candidate(self, c: int, k: int, kind: str, extra: dict | None = None, features_j=None,
                       T_ck: np.ndarray | None = None, redundant_if_explained: bool = False) -> Candidate: ...
        def _pose_error_px(self, kf_c: Keyframe, kf_k: Keyframe, T_ck: np.ndarray) -> float: ...
        def _relative_pose(self, kf_c: Keyframe, kf_k: Keyframe, c: int, features_k) -> np.ndarray | None: ...
        def _nearby(self, depth: np.ndarray, K: np.ndarray, T_WC: np.ndarray, exclude: set[int]) -> list[int]: ...  # loop_closure
