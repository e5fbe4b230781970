"""Relocalisation of a lost frame against the map (paper Sec. III-E; docs/backend.md).

The frame queries the retrieval database without being inserted; it becomes a keyframe only if every
candidate (``reloc.strict``) clears ``reloc.min_match_fraction``; its pose starts from the first candidate's,
moved by the relative pose the pass (or the feature RANSAC of the sensor front end) gives, and a solve
follows. Tracking continues from the relocalised keyframe. The relocalised frame is also matched with the
``reloc.recover_keyframes`` keyframes made just before the loss: they may have drifted on the way into it,
and those edges let the solve correct them.

A frame without texture (the front end's ``low_texture``) gets its candidates from the poses instead
(`loop_closure.LoopCloser.nearby`, at its last tracked pose); one that verifies is then enough.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..config import RelocConfig
from ..frames import Frame
from ..mapping.keyframes import Keyframe, KeyframeMap
from ..tracking.protocols import PairSource
from ..types import Pointmap
from .graph import RELOC, Edge
from .keyframe_edges import EdgeBuilder
from .loop_closure import LoopCloser
from .poses import PoseStore
from .records import RelocStats

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Relocalisation:
    """An accepted relocalisation, to be added as keyframe ``index`` by the pipeline."""

    index: int
    T_WC: np.ndarray
    pointmap: Pointmap
    edges: list[Edge]
    features: object = None


class Relocaliser:
    """Places a lost frame against the map: candidates from retrieval (or the poses), edges verified by ``edges``."""

    def __init__(self, cfg: RelocConfig, frontend: PairSource, keyframes: KeyframeMap, poses: PoseStore,
                 edges: EdgeBuilder, loops: LoopCloser, retrieval):
        """``cfg``: the ``reloc`` section; ``loops`` gives the candidates of a frame without texture (`nearby`);
        ``retrieval``: the database (None: no relocalisation)."""
        self.cfg, self.frontend, self.map, self.poses = cfg, frontend, keyframes, poses
        self.edges, self.loops, self.retrieval = edges, loops, retrieval
        self.stats = RelocStats()

    def ready(self) -> bool:
        """Is there anything to relocalise against (retrieval on, relocalisation on, a keyframe)?"""
        return self.retrieval is not None and self.cfg.enabled and bool(self.map)

    def relocalise(self, frame: Frame, features=None, strict: bool | None = None,
                   T_WC_guess: np.ndarray | None = None) -> Relocalisation | None:
        """Try to place a lost frame against the map (`ready` first; no solve may be running); None when retrieval
        or the matches say no. ``features``: the frame's SIFT when tracking computed it already; ``strict``: every
        candidate must pass (None: ``reloc.strict``), else at least one; ``T_WC_guess``: (4, 4) where the frame was
        last tracked, for the candidates of a frame without texture (None: retrieval only, e.g. a resumed session)."""
        strict = self.cfg.strict if strict is None else strict
        self.stats.reloc_attempts += 1
        full, features = features, self.retrieval.describe(frame, known=features)
        hits = [c for c, _score in self.retrieval.query(features)]  # retrieval.k candidates above min_score
        if not hits and T_WC_guess is not None and self.frontend.low_texture(full if full is not None else features):
            hits = self.loops.nearby(frame.depth, frame.K, T_WC_guess, exclude=set())
            strict = False  # candidates from a pose that may be off: one that verifies is enough
        if not hits:
            return None
        pointmap = self.frontend.fresh_pointmap(frame)
        probe = Keyframe(frame.index, frame.timestamp, np.eye(4), frame.K.copy(), pointmap, frame, full)
        edges = self._edges(probe, hits, features, strict)
        if not edges:
            return None
        self.stats.reloc_successes += 1
        return Relocalisation(len(self.map), probe.T_WC, pointmap, edges, features)

    def _edges(self, probe: Keyframe, hits: list[int], features, strict: bool) -> list[Edge]:
        """Edges of a lost frame (``probe``, posed here from the first candidate that gives a relative pose)
        to its candidates ``hits``, then to the keyframes made just before the loss; [] when refused."""
        n = len(self.map)
        first, T_first_new = None, None
        for c in hits if not strict else hits[:1]:
            probe.T_WC = self.poses.pose(c)
            T_first_new = self.edges.relative_pose(self.map.keyframes[c], probe, c, features)
            if T_first_new is not None:
                first = c
                break
        if first is None:
            return []
        probe.T_WC = self.poses.pose(first) @ T_first_new
        edges = []
        for c in hits:
            known = T_first_new if c == first else None  # the first candidate's pose is already known
            cand = self.edges.candidate(c, n, RELOC, extra={n: probe}, features_j=features, T_ck=known)
            if cand.edge is not None and cand.fraction >= self.cfg.min_match_fraction:
                edges.append(cand.edge)
            elif strict:
                log.info("relocalisation of frame %d against keyframe %d refused (match fraction %.2f)",
                         probe.frame_index, c, cand.fraction)
                return []
        if not edges:
            return []
        return edges + self._recovery_edges(probe, n, hits, features)

    def _recovery_edges(self, probe: Keyframe, n: int, hits: list[int], features) -> list[Edge]:
        """The probe's edges to the keyframes made on the way into the loss, which may carry its drift."""
        recent = [c for c in range(n - 1, max(n - 1 - self.cfg.recover_keyframes, -1), -1)
                  if c >= self.poses.frozen and c not in hits]
        edges = []
        for c in recent:
            cand = self.edges.candidate(c, n, RELOC, extra={n: probe}, features_j=features)
            if cand.edge is not None and cand.fraction >= self.cfg.min_match_fraction:
                edges.append(cand.edge)
                self.stats.recovery_edges += 1
        return edges
