"""What the backend's parts share: the attributes `Backend.__init__` sets and the methods one part calls on
another, declared once so that each part (`keyframe_edges`, `loop_closure`, `relocalisation`, `solve_schedule`)
reads alone and a type checker holds them to it.

Declarations only: nothing here runs. The values are set by `pow3rmap.backend.backend.Backend.__init__`, the
methods are defined by the part named beside each.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:
    from ..config import BackendConfig, GeometryPoseConfig, MatchingConfig, RelocConfig
    from ..mapping.keyframes import Keyframe, KeyframeMap
    from ..timing import StageTimer
    from ..tracking.protocols import PairSource
    from .backend import BackendStats
    from .edges import MatchWeights
    from .graph import Edge, FactorGraph
    from .keyframe_edges import Candidate
    from .planes import AnchoredPlanes
    from .settings import ResolvedSettings
    from .solve_schedule import SolveRecord, SolveWorker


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
    resolved: dict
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
