"""The factor graph over keyframes: directed correspondence sets, frozen when an edge is created.

An undirected edge (i, j) of the paper (the consecutive edge, a loop edge, a relocalisation edge) is
stored as its two directions (Eq. 5-6 traverse E±). Direction ``i ← j`` holds, for pixels m of
keyframe j, the pixel n of keyframe i that matched it and the calibrated confidence Q_mn of Eq. 7:

    residual(m) = [Π(ŷ_n) − Π(T_ij · x̂_m);  log z(ŷ_n) − log z(T_ij · x̂_m)],   T_ij = T_WCi⁻¹ · T_WCj

where x̂ and ŷ are the keyframes' (anchored) ray-constrained pointmaps. Only correspondences that
passed matching and the Q gate are kept (compacted), so memory is what the matches need: 10 bytes
per correspondence (two int32 pixels and a float16 Q, as `edges.compact_directions` stores them), no
fixed per-keyframe buffer.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np
import torch

Tensor = torch.Tensor

# Edge kinds, recorded for summaries and the viewer.
CONSECUTIVE = "consecutive"
LOOP = "loop"
RELOC = "reloc"


@dataclass(frozen=True)
class DirectedEdge:
    """Correspondences from keyframe ``j`` into keyframe ``i`` (direction i ← j).

    Attributes:
        i, j: keyframe indices (measurement side i, moved side j).
        pix_j: (L,) integer pixels m of keyframe j (n = v·W + u convention; int32 as built by the backend).
        pix_i: (L,) integer matched pixels n of keyframe i.
        q: (L,) floating calibrated confidence Q_mn (> the gate), frozen at creation (float16 as built).
    """

    i: int
    j: int
    pix_j: Tensor
    pix_i: Tensor
    q: Tensor

    def __len__(self) -> int:
        return int(self.pix_j.shape[0])


@dataclass(frozen=True)
class Edge:
    """An undirected edge: both directions, how it came about, and its match fractions."""

    i: int
    j: int
    kind: str
    forward: DirectedEdge  # i ← j
    backward: DirectedEdge  # j ← i
    match_fraction: float  # min of the two directions' match fractions
    T_ij: np.ndarray | None = None  # (4, 4) the relative pose the edge was matched from, when measured (sensor loop edges)


@dataclass
class FactorGraph:
    """Edges between keyframes, never pruned (the paper keeps every edge), and who is joined to whom.

    The adjacency is kept as edges arrive, so ``has_edge`` is O(1) and the rings around a keyframe cost what
    they visit, not the whole edge list.
    """

    edges: list[Edge] = field(default_factory=list)
    _adjacent: dict[int, set[int]] = field(default_factory=dict, repr=False)

    def add(self, edge: Edge) -> None:
        self.edges.append(edge)
        self._adjacent.setdefault(edge.i, set()).add(edge.j)
        self._adjacent.setdefault(edge.j, set()).add(edge.i)

    def directed(self) -> list[DirectedEdge]:
        """Every direction of every edge that carries correspondences."""
        out: list[DirectedEdge] = []
        for e in self.edges:
            out.extend(d for d in (e.forward, e.backward) if len(d) > 0)
        return out

    def has_edge(self, i: int, j: int) -> bool:
        return j in self._adjacent.get(i, ())

    def neighbours(self, k: int) -> set[int]:
        """The keyframes one edge from k."""
        return set(self._adjacent.get(k, ()))

    def rings(self, start: Iterable[int], hops: int) -> Iterator[set[int]]:
        """The keyframes exactly 1, 2, ... ``hops`` edges from ``start`` (each edge is a tracked or verified
        relative pose), one set per hop, ending early when the graph around ``start`` is exhausted."""
        seen, frontier = set(start), set(start)
        for _ in range(hops):
            frontier = {b for a in frontier for b in self._adjacent.get(a, ())} - seen
            if not frontier:
                return
            seen |= frontier
            yield frontier

    def within(self, start: Iterable[int], hops: int) -> set[int]:
        """Keyframes at most ``hops`` edges from ``start``."""
        start = set(start)
        return start.union(*self.rings(start, hops))

    def hops(self, a: int, b: int, most: int) -> int | None:
        """Edges on the shortest path from a to b; None when there is none of at most ``most`` edges."""
        return next((n for n, ring in enumerate(self.rings({a}, most), 1) if b in ring), None)

    def parts(self, nodes: Iterable[int]) -> dict[int, int]:
        """{keyframe: the lowest keyframe of its connected part} over ``nodes`` and the edges between them
        (`component_roots`)."""
        nodes = list(nodes)
        inside = set(nodes)
        return component_roots(nodes, [e for e in self.edges if e.i in inside and e.j in inside])

    def count(self, kind: str) -> int:
        return sum(e.kind == kind for e in self.edges)

    def __len__(self) -> int:
        return len(self.edges)


def gauge_keyframes(num_keyframes: int, directed: list[DirectedEdge]) -> list[int]:
    """The keyframes held fixed: the lowest index of every connected component.

    Keyframe 0 fixes the world (all 7 gauge DoF, scale included). A component that is not connected
    to keyframe 0 (tracking was re-initialised after a loss with no usable edge) has its own free
    gauge; fixing its first keyframe keeps the system non-singular and leaves that part of the map
    where the front end put it. Keyframes without correspondences are their own component.
    """
    lowest = component_roots(range(num_keyframes), directed)
    return sorted(set(lowest.values()))


def component_roots(nodes, directed) -> dict[int, int]:
    """{keyframe: the lowest keyframe of its connected component} over ``nodes`` and the edges between them
    (anything with ``.i`` and ``.j``: `DirectedEdge` or `Edge`; union-find; every edge's keyframes must be among
    ``nodes``)."""
    parent = {k: k for k in nodes}

    def root(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for d in directed:
        ra, rb = root(d.i), root(d.j)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)  # the root is always the component's lowest index
    return {k: root(k) for k in parent}
