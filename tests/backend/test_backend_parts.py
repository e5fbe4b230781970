"""Each part of the backend alone, with fake collaborators (no network, no dataset): the factor graph's adjacency,
the pose store's write-back, the loop closer's and relocaliser's decisions, the scheduler's windows."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from pow3rmap.backend.deferred import DeferredWork, InlineWork
from pow3rmap.backend.graph import CONSECUTIVE, LOOP, RELOC, DirectedEdge, Edge, FactorGraph
from pow3rmap.backend.loop_closure import LoopCloser
from pow3rmap.backend.poses import PoseStore
from pow3rmap.backend.records import Candidate, KeyframeCosts
from pow3rmap.backend.relocalisation import Relocaliser
from pow3rmap.backend.solve_schedule import SolveScheduler
from pow3rmap.config import BackendConfig, GeometryPoseConfig, RelocConfig
from pow3rmap.mapping.keyframes import KeyframeMap
from pow3rmap.timing import StageTimer


def _edge(i: int, j: int, kind: str = CONSECUTIVE, T_ij=None) -> Edge:
    """An edge without correspondences (the parts under test read only its keyframes, kind and pose)."""
    none = torch.zeros(0, dtype=torch.int32)
    return Edge(i, j, kind, DirectedEdge(i, j, none, none, none.half()), DirectedEdge(j, i, none, none, none.half()),
                1.0, T_ij=T_ij)


def _translation(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


def _map(n: int) -> KeyframeMap:
    """n fake keyframes (only what the parts read: a pose, K, a frame with depth) on a line, 0.1 m apart."""
    m = KeyframeMap()
    for k in range(n):
        m.add(SimpleNamespace(T_WC=_translation(0.1 * k), K=np.eye(3), features=None,  # type: ignore[arg-type]
                              frame=SimpleNamespace(depth=np.ones((4, 4))), frame_index=k, timestamp=float(k)))
    return m


# -- the factor graph -------------------------------------------------------------------------------------------------

def test_the_graph_knows_its_neighbours_rings_and_parts():
    g = FactorGraph()
    for i, j in [(0, 1), (1, 2), (2, 3), (5, 6)]:
        g.add(_edge(i, j))
    assert g.has_edge(2, 1) and g.has_edge(1, 2) and not g.has_edge(0, 2)
    assert g.neighbours(1) == {0, 2} and g.neighbours(4) == set()
    assert list(g.rings({0}, 5)) == [{1}, {2}, {3}]  # ends when the part is exhausted
    assert g.within({0}, 2) == {0, 1, 2}
    assert g.hops(0, 3, 5) == 3 and g.hops(0, 3, 2) is None and g.hops(0, 5, 9) is None
    assert g.parts(range(7)) == {0: 0, 1: 0, 2: 0, 3: 0, 4: 4, 5: 5, 6: 5}
    assert len(g) == 4 and g.count(CONSECUTIVE) == 4


# -- the pose store ---------------------------------------------------------------------------------------------------

def test_a_solve_moves_the_keyframes_added_meanwhile_with_the_one_they_came_from():
    m = _map(4)
    store = PoseStore(m)
    before = store.relative(m.keyframes[2], m.keyframes[3])
    new = np.stack([_translation(0.0), _translation(0.5), _translation(0.7)])  # rows of keyframes 0, 1, 2
    store.write(new, {0: 0, 1: 1, 2: 2}, free={1, 2}, N=3)  # keyframe 3 arrived while keyframes 0-2 were solved
    assert store.pose(0)[0, 3] == pytest.approx(0.0)  # not free: left alone
    assert store.pose(2)[0, 3] == pytest.approx(0.7, abs=1e-12)
    np.testing.assert_allclose(store.relative(m.keyframes[2], m.keyframes[3]), before, atol=1e-12)  # as tracked
    copy = store.pose(1)
    copy[0, 3] = 9.0
    assert store.pose(1)[0, 3] == pytest.approx(0.5)  # a read is a copy


def test_frozen_keyframes_only_grow():
    store = PoseStore(_map(5))
    store.freeze_below(3)
    store.freeze_below(2)
    assert store.frozen == 3


# -- the loop closer --------------------------------------------------------------------------------------------------

class FakeRetrieval:
    def __init__(self, hits):
        self.hits, self.added = hits, []

    def describe(self, frame, known=None):
        return "features"

    def query(self, features, exclude=()):
        return [(c, 1.0) for c in self.hits if c not in exclude]

    def add(self, k, features):
        self.added.append(k)


class FakeEdges:
    """Candidates decided by a table: keyframe c → Candidate; accepted edges go into the graph."""

    def __init__(self, graph, verdicts):
        self.graph, self.verdicts, self.remembered = graph, verdicts, []

    def candidate(self, c, k, kind, extra=None, features_j=None, T_ck=None, redundant_if_explained=False):
        return self.verdicts[c](c, k, kind)

    def accept(self, edge):
        self.graph.add(edge)

    def remember(self, k, features):
        self.remembered.append(k)

    def relative_pose(self, kf_c, kf_k, c, features):
        return self.verdicts[c](c, None, "pose")


FRONTEND = SimpleNamespace(needs_initial_pose=True, low_texture=lambda features: False,
                           fresh_pointmap=lambda frame: "pointmap")


def _closer(graph, edges, retrieval, n=12):
    m = _map(n)
    return LoopCloser(BackendConfig(min_match_fraction=0.3), GeometryPoseConfig(), 2, FRONTEND, m, graph,
                      PoseStore(m), edges, retrieval, StageTimer())  # type: ignore[arg-type]


def test_the_loop_closer_keeps_good_candidates_and_counts_each_refusal_by_its_reason():
    graph = FactorGraph()
    graph.add(_edge(4, 11))  # an edge the graph has already: not a candidate again
    verdicts = {
        1: lambda c, k, kind: Candidate(_edge(c, k, kind), 0.8),  # accepted
        2: lambda c, k, kind: Candidate(_edge(c, k, kind), 0.1),  # too few matches
        3: lambda c, k, kind: Candidate(None, 0.0, redundant=True),
        5: lambda c, k, kind: Candidate(None, 0.0, inconsistent=True),
        6: lambda c, k, kind: Candidate(None, 0.0),  # no relative pose
    }
    edges = FakeEdges(graph, verdicts)
    closer = _closer(graph, edges, FakeRetrieval([1, 2, 3, 4, 5, 6, 10]))  # 10 is within min_gap of 11
    accepted = closer.close(11)
    assert [(e.i, e.j, e.kind) for e in accepted] == [(1, 11, LOOP)] and graph.has_edge(1, 11)
    s = closer.stats
    assert (s.loop_candidates, s.loop_edges, s.loop_low_fraction, s.redundant_candidates, s.loop_inconsistent,
            s.loop_no_pose) == (5, 1, 1, 1, 1, 1)
    assert edges.remembered == [11]  # the keyframe's features go into the database after the query


def test_a_revisit_adds_one_edge_once():
    graph = FactorGraph()
    closer = _closer(graph, FakeEdges(graph, {7: lambda c, k, kind: Candidate(_edge(c, k, kind), 0.9)}),
                     FakeRetrieval([]))
    assert closer.revisit(7, 2, np.eye(4)) is not None
    assert closer.revisit(7, 2, np.eye(4)) is None  # the graph has it now
    assert (closer.stats.revisit_candidates, closer.stats.revisit_edges, closer.stats.loop_edges) == (1, 1, 1)


def test_without_retrieval_there_is_no_loop_closure():
    graph = FactorGraph()
    assert _closer(graph, FakeEdges(graph, {}), None).close(5) == []


# -- the relocaliser --------------------------------------------------------------------------------------------------

def _relocaliser(verdicts, hits, strict, n=6):
    m = _map(n)
    graph = FactorGraph()
    store = PoseStore(m)
    edges = FakeEdges(graph, verdicts)
    loops = _closer(graph, edges, None)
    reloc = Relocaliser(RelocConfig(strict=strict, min_match_fraction=0.3, recover_keyframes=2), FRONTEND, m, store,
                        edges, loops, FakeRetrieval(hits))  # type: ignore[arg-type]
    frame = SimpleNamespace(index=99, timestamp=9.9, K=np.eye(3), depth=np.ones((4, 4)))
    return reloc, frame


def _good(c, k, kind):
    return np.eye(4) if kind == "pose" else Candidate(_edge(c, k, kind), 0.9)


def _poor(c, k, kind):
    return np.eye(4) if kind == "pose" else Candidate(_edge(c, k, kind), 0.1)


def test_a_strict_relocalisation_is_refused_when_any_candidate_fails():
    reloc, frame = _relocaliser({1: _good, 2: _poor}, hits=[1, 2], strict=True)
    assert reloc.ready() and reloc.relocalise(frame) is None
    assert (reloc.stats.reloc_attempts, reloc.stats.reloc_successes) == (1, 0)


def test_a_lenient_relocalisation_also_joins_the_keyframes_made_before_the_loss():
    verdicts = {1: _good, 2: _poor, 5: _good, 4: _poor}
    reloc, frame = _relocaliser(verdicts, hits=[1, 2], strict=False)
    placed = reloc.relocalise(frame)
    assert placed is not None and placed.index == 6
    assert [(e.i, e.kind) for e in placed.edges] == [(1, RELOC), (5, RELOC)]  # candidate 1, then recovery edge 5
    np.testing.assert_allclose(placed.T_WC, _translation(0.1))  # keyframe 1's pose moved by the identity
    assert (reloc.stats.reloc_successes, reloc.stats.recovery_edges) == (1, 1)


# -- the scheduler and the work's runners ----------------------------------------------------------------------------

class FakePoseCheck:
    """`EdgeBuilder`'s pose check: a measured edge's disagreement with the current poses, from a table."""

    def __init__(self, px):
        self.px = px

    def pose_error_px(self, kf_c, kf_k, T_ck):
        return self.px

    def keyframe(self, k, extra=None):
        return None


def _scheduler(px, scope="local", hops=1):
    m = _map(8)
    graph = FactorGraph()
    for k in range(7):
        graph.add(_edge(k, k + 1))
    cfg = BackendConfig(scope=scope, local_hops=hops, global_px=5.0)
    settings = SimpleNamespace(fix_scale=False)
    return SolveScheduler(cfg, settings, m, graph, PoseStore(m), FakePoseCheck(px), None, InlineWork(),  # type: ignore[arg-type]
                          KeyframeCosts(), StageTimer(), None)  # type: ignore[arg-type]


def test_a_local_window_frees_the_touched_keyframes_and_their_neighbours():
    loop = _edge(2, 7, LOOP, T_ij=np.eye(4))
    assert _scheduler(px=1.0).window(7, [loop], [loop]) == {1, 2, 3, 6, 7}
    assert _scheduler(px=1.0, hops=0).window(7, [loop], [loop]) == {2, 7}


def test_a_constraint_the_poses_do_not_explain_makes_the_solve_global():
    loop = _edge(2, 7, LOOP, T_ij=np.eye(4))
    assert _scheduler(px=50.0).window(7, [loop], [loop]) is None
    assert _scheduler(px=1.0, scope="global").window(7, [loop], [loop]) is None


def test_inline_work_runs_and_writes_at_once_deferred_work_at_the_join():
    done: list[str] = []
    inline = InlineWork()
    inline.run(lambda: inline.hold(lambda: done.append("inline")))
    assert done == ["inline"]
    deferred = DeferredWork()
    deferred.run(lambda: deferred.hold(lambda: done.append("deferred")))
    deferred.join()  # the write waits for the join on this thread, whenever the job ran
    assert done == ["inline", "deferred"] and deferred.summary()["joins"] == 1
    deferred.close()


def test_keyframe_costs_add_up_and_summarise():
    costs = KeyframeCosts()
    assert costs.percentiles() == {}
    for k, ms in [(0, 1.0), (1, 2.0), (1, 3.0)]:
        costs.charge(k, ms)
    assert costs.as_dict() == {0: 1.0, 1: 5.0}
    assert costs.percentiles()["keyframe_ms_max"] == pytest.approx(5.0)


# -- the edge builder ------------------------------------------------------------------------------------------------

def _rotation_z(deg: float) -> np.ndarray:
    T = np.eye(4)
    a = np.deg2rad(deg)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return T


def _builder(relative_pose, n=4):
    """An `EdgeBuilder` over n keyframes 0.1 m apart, each seeing a wall 2 m ahead; the front end's relative pose
    is ``relative_pose``; matching itself (`edge`) is replaced by a record of the poses it would start from."""
    from pow3rmap.backend.keyframe_edges import EdgeBuilder
    from pow3rmap.types import Pointmap

    m = _map(n)
    K = np.array([[100.0, 0, 16], [0, 100.0, 16], [0, 0, 1]])
    v, u = torch.meshgrid(torch.arange(32.0), torch.arange(32.0), indexing="ij")
    X = torch.stack([(u - 16) / 100 * 2, (v - 16) / 100 * 2, torch.full_like(u, 2.0)], -1)
    for kf in m.keyframes:
        kf.K, kf.pointmap = K, Pointmap(X, torch.ones(32, 32), torch.zeros(32, 32, 3, dtype=torch.uint8))
    graph = FactorGraph()
    for k in range(n - 1):
        graph.add(_edge(k, k + 1))
    frontend = SimpleNamespace(needs_initial_pose=True, relative_pose=relative_pose)
    builder = EdgeBuilder(BackendConfig(redundant_px=1.0, loop_turn_per_hop=15.0), None, None, frontend, m, graph,
                          PoseStore(m), None, FakeRetrieval([]), StageTimer())  # type: ignore[arg-type]
    started = []
    builder.edge = lambda i, j, kind, extra=None, measured=False: (  # type: ignore[method-assign]
        started.append(builder.keyframe(j, extra).T_WC) or _edge(i, j, kind))
    return builder, started


def test_a_candidate_without_a_relative_pose_gets_no_edge():
    builder, started = _builder(lambda kf_c, kf_k, f_c, f_k: None)
    cand = builder.candidate(0, 3, LOOP)
    assert cand.edge is None and not cand.redundant and started == []


def test_a_relative_pose_the_poses_explain_is_redundant_only_when_asked():
    explained = _translation(0.3)  # keyframe 3 in keyframe 0's camera, as the current poses have it
    builder, started = _builder(lambda kf_c, kf_k, f_c, f_k: explained)
    assert builder.candidate(0, 3, LOOP, redundant_if_explained=True).redundant and started == []
    assert builder.candidate(0, 3, LOOP).edge is not None  # retrieved from afar: matched all the same


def test_matching_starts_where_the_measured_pose_puts_the_keyframe():
    measured = _translation(0.35)  # 5 cm from the current relative pose: not explained, within the turn bound
    builder, started = _builder(lambda kf_c, kf_k, f_c, f_k: measured)
    cand = builder.candidate(0, 3, LOOP, redundant_if_explained=True)
    assert cand.edge is not None and not cand.redundant
    np.testing.assert_allclose(started[0], _translation(0.0) @ measured)  # keyframe 0's pose moved by T_03
    assert builder.poses.pose(3)[0, 3] == pytest.approx(0.3)  # the map's keyframe itself is not moved


def test_a_loop_that_turns_against_a_short_path_is_inconsistent():
    builder, _ = _builder(lambda kf_c, kf_k, f_c, f_k: _translation(0.3) @ _rotation_z(90.0))
    assert builder.candidate(0, 3, LOOP).inconsistent  # 90° over 3 edges of at most 15° each
    builder, _ = _builder(lambda kf_c, kf_k, f_c, f_k: _translation(0.3) @ _rotation_z(30.0))
    assert not builder.candidate(0, 3, LOOP).inconsistent  # 30° within 45°
    assert not builder.candidate(0, 3, RELOC).inconsistent  # relocalisation edges are not checked


def test_remembered_features_go_into_the_database_and_verify_later_candidates():
    seen = []
    builder, _ = _builder(lambda kf_c, kf_k, f_c, f_k: seen.append(f_c))
    builder.remember(1, "features of 1")
    builder.remember(2, None)  # nothing to index
    builder.candidate(1, 3, LOOP)
    assert builder.retrieval.added == [1] and seen == ["features of 1"]
