"""What the backend's parts report: each part's counters (merged once, by `backend.Backend.summary`), a retrieved
candidate's verdict, one solve's record, and the backend time each keyframe caused."""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from .graph import Edge


@dataclass
class LoopStats:
    """`loop_closure.LoopCloser`'s counters (summary.json ``backend``)."""

    loop_candidates: int = 0
    loop_edges: int = 0
    redundant_candidates: int = 0
    loop_no_pose: int = 0  # candidates without a relative pose (too little feature support, or ICP failed)
    loop_low_fraction: int = 0  # candidates whose edge's match fraction is below backend.min_match_fraction
    loop_inconsistent: int = 0  # measured poses that turn against the graph's path more than it could have drifted
    revisit_candidates: int = 0  # a revisit's pair (keyframe left, keyframe reused) without an edge yet
    revisit_edges: int = 0  # of those, accepted (loop edges, counted in loop_edges too)


@dataclass
class RelocStats:
    """`relocalisation.Relocaliser`'s counters."""

    reloc_attempts: int = 0
    reloc_successes: int = 0
    recovery_edges: int = 0  # a relocalised frame's edges to the keyframes made just before the loss


@dataclass
class SolveStats:
    """`solve_schedule.SolveScheduler`'s counters."""

    solves: int = 0
    singular_solves: int = 0
    solve_ms: float = 0.0
    iterations: int = 0
    local_solves: int = 0
    global_solves: int = 0
    last_cost: float = float("nan")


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


class KeyframeCosts:
    """Backend wall time (ms) each keyframe caused: its edges, loops and solves, charged from either thread."""

    def __init__(self) -> None:
        self._ms: dict[int, float] = {}
        self._lock = threading.Lock()  # the solve worker charges its solves while the caller charges edges

    def charge(self, k: int, ms: float) -> None:
        with self._lock:
            self._ms[k] = self._ms.get(k, 0.0) + ms

    def as_dict(self) -> dict[int, float]:
        with self._lock:
            return dict(self._ms)

    def percentiles(self) -> dict[str, float]:
        """summary.json's keyframe_ms_median, _p95 and _max; {} before the first keyframe."""
        ms = np.array(list(self.as_dict().values()), dtype=np.float64)
        if not ms.size:
            return {}
        return dict(keyframe_ms_median=float(np.median(ms)), keyframe_ms_p95=float(np.percentile(ms, 95)),
                    keyframe_ms_max=float(ms.max()))
