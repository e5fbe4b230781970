"""The global Sim(3) solve on synthetic keyframe graphs with known poses (pow3rmap.backend.synthetic).

The synthetic matcher rounds to the nearest pixel, so the true poses are not the exact minimum: the
"noise floor" is the solution reached from the true poses, and a solve from perturbed poses must land
on it. Pose errors are in metres (the room is 5 × 3 × 6 m, the camera circle 1 m in radius).
"""

import logging

import numpy as np
import pytest
import torch

from pow3rmap.backend.graph import DirectedEdge, gauge_keyframes
from pow3rmap.backend.solver import SINGULAR, Problem, assemble, solve_graph
from pow3rmap.backend.synthetic import correspondences, make_graph, perturb
from pow3rmap.config import BackendConfig
from pow3rmap.geometry.lie import Sim3
from pow3rmap.testing import DEVICES


def _pose_error(a: torch.Tensor, b: torch.Tensor) -> tuple[float, float]:
    """Largest camera-centre distance (m) and largest |log scale ratio| between two pose sets."""
    d = Sim3(a).inv() * Sim3(b)
    return float((Sim3(a).translation - Sim3(b).translation).norm(dim=-1).max()), float(d.scale.log().abs().max())


@pytest.fixture(scope="module")
def graph():
    return make_graph(24, H=72, W=96, loops=6, seed=0)


def test_gradient_matches_finite_differences(graph):
    # The assembled g is minus the gradient of the robust cost (Huber disabled: a plain quadratic), so a
    # central difference along any direction must agree. Step 1e-4 keeps float32 residual rounding
    # (≈1e-7 relative) far below the measured change; 0.5 % covers the O(step²) term.
    cfg = BackendConfig(huber=1e9)
    P = perturb(graph.poses, 0.01, 0.02, 0.02, seed=3)
    problem = Problem(graph.edges, graph.data, cfg)
    i, j, M, v, _ = problem.linearise(Sim3(P))
    N = P.shape[0]
    variable = np.arange(N) - 1  # keyframe 0 fixed
    _, g = assemble(i, j, M, v, Sim3(P), variable)
    d = torch.zeros(N, 7, dtype=torch.float64)
    gen = torch.Generator().manual_seed(0)
    d[1:] = 1e-4 * torch.randn(N - 1, 7, generator=gen, dtype=torch.float64)
    fd = (problem.cost(Sim3(P).retr(d)) - problem.cost(Sim3(P).retr(-d))) / 2
    predicted = -float(g @ d[1:].reshape(-1).numpy())
    assert fd == pytest.approx(predicted, rel=5e-3)


@pytest.mark.parametrize("device", DEVICES)
def test_solve_from_perturbed_poses_reaches_the_noise_floor(device):
    G = make_graph(24, H=72, W=96, loops=6, seed=0, device=device)
    cfg = BackendConfig(max_iter=20)
    floor = solve_graph(G.poses, G.data, G.edges, [0], cfg)
    P = perturb(G.poses, rotation=0.02, translation=0.05, log_scale=0.05, seed=1)
    start_error = _pose_error(P, G.poses)[0]
    sol = solve_graph(P, G.data, G.edges, [0], cfg)
    assert sol.ok and floor.ok
    # Measured on this graph: perturbed by up to 17 cm, both solves end within 0.1 mm of each other,
    # and the floor itself sits 3-4 cm from the truth (1-pixel rounding at 96 × 72, walls 1-4 m away).
    assert start_error > 0.05
    assert _pose_error(sol.poses, floor.poses)[0] < 1e-3
    assert sol.final_cost == pytest.approx(floor.final_cost, rel=1e-5)
    assert sol.final_cost < 0.02 * sol.initial_cost
    assert _pose_error(floor.poses, G.poses)[0] < 0.06


def test_the_gauge_keyframe_does_not_move(graph):
    P = perturb(graph.poses, 0.02, 0.05, 0.05, seed=2)
    sol = solve_graph(P, graph.data, graph.edges, [0], BackendConfig())
    assert torch.equal(sol.poses[0], P[0])  # bit for bit: never updated
    assert sol.fixed == (0,)


def test_a_component_cut_off_from_keyframe_zero_is_fixed_at_its_first_keyframe():
    # Keyframes 0-3 and 4-7 joined by nothing (tracking re-initialised after a loss): each part has its
    # own gauge. Without fixing keyframe 4 the system would be singular.
    G = make_graph(8, H=48, W=64, loop_pairs=[], seed=0)
    cut = [e for e in G.edges if {e.i, e.j} != {3, 4}]
    assert gauge_keyframes(8, cut) == [0, 4]
    P = perturb(G.poses, 0.01, 0.02, 0.02, seed=4)
    sol = solve_graph(P, G.data, cut, gauge_keyframes(8, cut), BackendConfig())
    assert sol.ok
    assert torch.equal(sol.poses[4], P[4])
    # Relative poses inside the cut-off part are still solved: 5-7 move to where 4 says they are.
    rel_true = Sim3(G.poses[4]).inv() * Sim3(G.poses[5:])
    rel_sol = Sim3(sol.poses[4]).inv() * Sim3(sol.poses[5:])
    assert float((rel_true.translation - rel_sol.translation).norm(dim=-1).max()) < 0.05


def test_a_keyframe_without_valid_correspondences_is_held_where_it_is():
    G = make_graph(5, H=48, W=64, loop_pairs=[], seed=0)
    empty = [DirectedEdge(e.i, e.j, e.pix_j, e.pix_i, torch.zeros_like(e.q)) if 4 in (e.i, e.j) else e
             for e in G.edges]  # keyframe 4's matches all have zero weight
    P = perturb(G.poses, 0.01, 0.02, 0.02, seed=5)
    sol = solve_graph(P, G.data, empty, [0], BackendConfig())
    assert sol.ok and 4 in sol.fixed
    assert torch.equal(sol.poses[4], P[4])


def test_a_non_finite_system_is_a_singular_status_and_a_warning(caplog):
    G = make_graph(5, H=48, W=64, loop_pairs=[], seed=0)
    P = G.poses.clone()
    P[2, 0] = float("nan")
    with caplog.at_level(logging.WARNING, logger="pow3rmap"):
        sol = solve_graph(P, G.data, G.edges, [0], BackendConfig())
    assert sol.status == SINGULAR and not sol.ok
    assert "did not factorise" in caplog.text
    assert torch.equal(sol.poses[1], P[1])  # nothing applied


def test_a_loop_edge_closes_drift():
    # Consecutive edges matched under drifted poses (each step's yaw 0.6° off, as a front end drifts);
    # a loop edge from the true geometry between the last and first keyframes of the lap. Without it
    # the chain keeps its drift; with it the end comes back towards the start. (The drifted chain is
    # not a rigid motion of the true depth maps, so the chain's log-depth rows resist the loop too:
    # the closed error does not fall to 1/N of the drift.)
    N, H, W = 16, 72, 96
    G = make_graph(N, H=H, W=W, loop_pairs=[], seed=0)
    drift = Sim3.exp(torch.tensor([0, 0, 0, 0, 0.01, 0, 0], dtype=torch.float64))
    drifted = [Sim3(G.poses[0])]
    for k in range(1, N):
        step = Sim3(G.poses[k - 1]).inv() * Sim3(G.poses[k])
        drifted.append(drifted[-1] * drift * step)
    D = torch.stack([t.data for t in drifted])
    K = G.data.K.double()
    rays = G.data.rays.double()
    depth = G.data.depth.double()
    chain = []
    for k in range(1, N):
        for a, b in ((k - 1, k), (k, k - 1)):
            chain.append(correspondences(a, b, D, depth, rays, K, H, W, q=2.0))
    loop = [correspondences(a, b, G.poses, depth, rays, K, H, W, q=2.0) for a, b in ((0, N - 1), (N - 1, 0))]
    assert min(len(e) for e in loop) > 500  # the views overlap: a real loop

    def end_error(poses):
        rel = Sim3(poses[0]).inv() * Sim3(poses[N - 1])
        rel_true = Sim3(G.poses[0]).inv() * Sim3(G.poses[N - 1])
        return float((rel.translation - rel_true.translation).norm())

    cfg = BackendConfig(max_iter=20)
    open_chain = solve_graph(D, G.data, chain, [0], cfg)
    closed = solve_graph(D, G.data, chain + loop, [0], cfg)
    # Measured: the open chain keeps 15.1 cm of drift at keyframe 15; the loop cuts it to 4.5 cm.
    assert end_error(open_chain.poses) > 0.12
    assert end_error(closed.poses) < 0.4 * end_error(open_chain.poses)
    assert end_error(closed.poses) < 0.06


def test_fixed_scale_keeps_every_scale_and_still_solves_the_rigid_part(graph):
    # Metric depth (the sensor front end): the solve must not move any keyframe's scale. From poses
    # perturbed in rotation and translation only (scales exactly 1, as the truth's), the fixed-scale
    # solve keeps every scale bit for bit and lands where a fixed-scale solve from the true poses lands
    # (measured 0.25 µm apart; 1 mm allowed), at the cost the free solve reaches (measured 1e-4 apart).
    assert torch.allclose(Sim3(graph.poses).scale, torch.ones((), dtype=torch.float64))
    P = perturb(graph.poses, rotation=0.02, translation=0.05, log_scale=0.0, seed=4)
    cfg = BackendConfig(max_iter=20)
    fixed = solve_graph(P, graph.data, graph.edges, [0], cfg, fix_scale=True)
    floor = solve_graph(graph.poses, graph.data, graph.edges, [0], cfg, fix_scale=True)
    free = solve_graph(P, graph.data, graph.edges, [0], cfg)
    assert fixed.ok and free.ok and floor.ok
    assert torch.equal(Sim3(fixed.poses).scale, Sim3(P).scale)
    assert float(Sim3(free.poses).scale.log().abs().max()) > 1e-4  # the free solve does move scale here
    assert _pose_error(fixed.poses, floor.poses)[0] < 1e-3
    assert fixed.final_cost == pytest.approx(free.final_cost, rel=1e-3)
    assert fixed.final_cost < 0.05 * fixed.initial_cost
