"""The solve's device path (`backend.solve_on: device`: torch assembly, dense Cholesky or cholespy on device
tensors) against the host path (SciPy assembly, CHOLMOD), on the CPU and, where one is present, on CUDA.

Both paths build the same normal equations from the same linearisation; they differ only in the order the
blocks are summed and in the factorisation (LAPACK's dense Cholesky or cholespy vs CHOLMOD through SciPy's
matrix), i.e. by float64 rounding, ~1e-13 relative on these well-conditioned graphs (measured 8e-14 m and 2e-14
rad after a full solve). The bound of 1e-6 m and 1e-6 rad is a thousand times tighter than any pose accuracy the
backend reaches (the synthetic noise floor is centimetres) and a million times looser than the rounding, so it
fails only if the device path solves a different system or stops at a different iterate.
"""

import logging

import numpy as np
import pytest
import torch

from pow3rmap.backend.graph import DirectedEdge
from pow3rmap.backend.solver import SINGULAR, DeviceSystem, HostSystem, Problem, solve_graph, solves_on_device
from pow3rmap.backend.synthetic import make_graph, perturb
from pow3rmap.config import BackendConfig, load_config
from pow3rmap.config.presets import PRESET_DIR
from pow3rmap.geometry.lie import Sim3
from pow3rmap.testing import DEVICES, SHARED_DATA

CPU = torch.device("cpu")
HOST = dict(solve_on="host")
DENSE = dict(solve_on="device")  # 7·23 = 161 unknowns, below the default dense_solve_max_dim
SPARSE = dict(solve_on="device", dense_solve_max_dim=0)  # cholespy on the device's tensors


def _differences(a: torch.Tensor, b: torch.Tensor) -> tuple[float, float, float]:
    """Largest camera-centre distance (m), rotation angle (rad) and |log scale ratio| between two pose sets."""
    A, B = Sim3(a.cpu()), Sim3(b.cpu())
    rel = A.inv() * B
    angle = rel.log()[:, 3:6].norm(dim=-1)
    return (float((A.translation - B.translation).norm(dim=-1).max()), float(angle.max()),
            float(rel.scale.log().abs().max()))


@pytest.fixture(scope="module")
def graph():
    return make_graph(24, H=72, W=96, loops=6, seed=0)


def test_auto_keeps_the_host_path_on_the_cpu_and_takes_the_device_path_on_a_gpu():
    assert not solves_on_device(BackendConfig(), CPU)
    assert solves_on_device(BackendConfig(), torch.device("cuda"))  # a device object: no GPU needed to build it
    assert solves_on_device(BackendConfig(solve_on="device"), CPU)
    assert not solves_on_device(BackendConfig(solve_on="host"), torch.device("cuda"))


@pytest.mark.parametrize("path", [DENSE, SPARSE], ids=["dense", "sparse"])
@pytest.mark.parametrize("fix_scale", [False, True], ids=["sim3", "se3"])
def test_device_path_lands_where_the_host_path_does(graph, path, fix_scale):
    P = perturb(graph.poses, rotation=0.02, translation=0.05, log_scale=0.0 if fix_scale else 0.05, seed=1)
    cfg = dict(max_iter=20)
    host = solve_graph(P, graph.data, graph.edges, [0], BackendConfig(**cfg, **HOST), fix_scale=fix_scale)
    device = solve_graph(P, graph.data, graph.edges, [0], BackendConfig(**cfg, **path), fix_scale=fix_scale)
    assert host.ok and device.ok
    assert device.iterations == host.iterations >= 2
    assert device.fixed == host.fixed == (0,)
    dt, dr, ds = _differences(host.poses, device.poses)
    assert dt < 1e-6 and dr < 1e-6 and ds < 1e-6
    assert device.final_cost == pytest.approx(host.final_cost, rel=1e-9)
    assert device.final_cost < 0.05 * device.initial_cost  # a real solve, not two copies of the start
    if fix_scale:
        assert torch.equal(Sim3(device.poses).scale, Sim3(P).scale)


@pytest.mark.parametrize("path", [DENSE, SPARSE], ids=["dense", "sparse"])
def test_host_and_device_systems_take_the_same_step_through_the_same_interface(graph, path):
    # One linearisation, a keyframe that no edge touches (held by both: δ = 0 there, listed as not moved).
    P = perturb(graph.poses, rotation=0.02, translation=0.05, log_scale=0.05, seed=1)
    problem = Problem([e for e in graph.edges if 5 not in (e.i, e.j)], graph.data, BackendConfig())
    T = Sim3(P)
    i, j, M, v, _ = problem.linearise(T)
    steps, fixed = [], []
    for System, cfg in ((HostSystem, HOST), (DeviceSystem, path)):
        system = System(i, j, P.shape[0], [0], BackendConfig(**cfg), fix_scale=False)
        steps.append(system.step(M, v, T))
        fixed.append(system.fixed_keyframes())
    host, device = steps
    assert host.ok and device.ok and not host.all_held and not device.all_held
    assert fixed[0] == fixed[1] == [0, 5]
    assert torch.allclose(host.delta, device.delta, atol=1e-9) and not host.delta[5].any()
    assert host.norm == pytest.approx(device.norm, rel=1e-9)


@pytest.mark.parametrize("device", DEVICES)
def test_device_path_on_each_device_agrees_with_the_cpu_host_path(device):
    # On CUDA the blocks are summed by atomics in no fixed order and cuSOLVER factorises: still rounding only.
    G = make_graph(24, H=72, W=96, loops=6, seed=0, device=device)
    P = perturb(G.poses, rotation=0.02, translation=0.05, log_scale=0.05, seed=1)
    G_cpu = make_graph(24, H=72, W=96, loops=6, seed=0)
    host = solve_graph(P.cpu(), G_cpu.data, G_cpu.edges, [0], BackendConfig(max_iter=20, **HOST))
    for path in (DENSE, SPARSE):
        sol = solve_graph(P, G.data, G.edges, [0], BackendConfig(max_iter=20, **path))
        assert sol.ok and sol.poses.device.type == torch.device(device).type
        assert sol.iterations == host.iterations
        dt, dr, ds = _differences(host.poses, sol.poses)
        assert dt < 1e-6 and dr < 1e-6 and ds < 1e-6


@pytest.mark.parametrize("path", [DENSE, SPARSE], ids=["dense", "sparse"])
def test_device_path_holds_a_keyframe_without_valid_correspondences(path):
    G = make_graph(5, H=48, W=64, loop_pairs=[], seed=0)
    empty = [DirectedEdge(e.i, e.j, e.pix_j, e.pix_i, torch.zeros_like(e.q)) if 4 in (e.i, e.j) else e
             for e in G.edges]  # keyframe 4's matches all have zero weight
    P = perturb(G.poses, 0.01, 0.02, 0.02, seed=5)
    host = solve_graph(P, G.data, empty, [0], BackendConfig(**HOST))
    sol = solve_graph(P, G.data, empty, [0], BackendConfig(**path))
    assert sol.ok and sol.fixed == host.fixed == (0, 4)
    assert torch.equal(sol.poses[4], P[4])  # never updated
    assert _differences(host.poses, sol.poses)[0] < 1e-6


@pytest.mark.parametrize("path", [DENSE, SPARSE], ids=["dense", "sparse"])
def test_device_path_reports_a_non_finite_system_as_singular(path, caplog):
    G = make_graph(5, H=48, W=64, loop_pairs=[], seed=0)
    P = G.poses.clone()
    P[2, 0] = float("nan")
    with caplog.at_level(logging.WARNING, logger="pow3rmap"):
        sol = solve_graph(P, G.data, G.edges, [0], BackendConfig(**path))
    assert sol.status == SINGULAR and sol.iterations == 0
    assert "did not factorise" in caplog.text
    assert torch.equal(sol.poses[1], P[1])


@pytest.mark.parametrize("path", [DENSE, SPARSE], ids=["dense", "sparse"])
def test_an_indefinite_system_fails_through_the_factorisation_not_an_exception(path):
    # Three keyframes at the identity (so Adj = I), keyframe 0 fixed, edges 0-1 and 0-2 with M = −0.5·I and 1-2
    # with M = m·I. Per unknown the reduced system is [[m − 0.5, −m], [−m, m − 0.5]]: for m = 2 its diagonal is
    # positive (no keyframe is held) but its eigenvalues are 3.5 and −0.5, not positive definite, and the dense
    # path's cholesky_ex info flag or cholespy's refusal must come back as a failed step; m = −1 gives −1.5·I
    # blocks (held: a zero or negative diagonal), and with every edge at +I it solves.
    i, j = torch.tensor([0, 0, 1]), torch.tensor([1, 2, 2])
    poses = Sim3(torch.tensor([[0.0] * 6 + [1.0, 1.0]] * 3, dtype=torch.float64))
    v = torch.ones(3, 7, dtype=torch.float64)
    eye = torch.eye(7, dtype=torch.float64)
    for scales, ok in (((-0.5, -0.5, 2.0), False), ((1.0, 1.0, 1.0), True)):
        M = torch.stack([s * eye for s in scales])
        system = DeviceSystem(i, j, 3, [0], BackendConfig(**path), fix_scale=False)
        step = system.step(M, v, poses)
        assert step.ok is ok and not step.all_held
        if ok:  # [[2, −1], [−1, 2]]·x = g per unknown, g_1 = Aᵀv(1-2 edge, −) + Aᵀv(0-1 edge, +) = 0, g_2 = 2
            assert torch.allclose(step.delta[1:], torch.tensor([2 / 3, 4 / 3], dtype=torch.float64)[:, None]
                                  .expand(2, 7), atol=1e-9)
    system = DeviceSystem(i, j, 3, [0], BackendConfig(**path), fix_scale=False)
    step = system.step(torch.stack([-0.5 * eye, -0.5 * eye, -1.0 * eye]), v, poses)
    assert step.all_held


KT0 = SHARED_DATA / "icl_nuim_lr_kt0_5frames"


@pytest.mark.skipif(not KT0.is_dir(), reason="../shared/data/icl_nuim_lr_kt0_5frames is not present")
def test_device_path_agrees_with_the_host_path_on_a_real_run():
    # The oracle on four wide-baseline ICL frames: 4 keyframes, a loop edge, a solve per keyframe.
    import dataclasses

    from pow3rmap.io.datasets import open_sequence
    from pow3rmap.pipeline import Pipeline

    seq = open_sequence(KT0, calib=str(PRESET_DIR / "calib" / "icl_nuim.yaml"))
    poses = [list(map(float, line.split())) for line in (KT0 / "pose.txt").read_text().splitlines() if line.strip()]
    frames = []
    for k, p in enumerate(poses):
        T = Sim3(torch.tensor(p[:3] + p[3:] + [1.0], dtype=torch.float64)).matrix().numpy()
        frames.append(dataclasses.replace(seq[k], pose_gt=T))

    def run(path: str) -> tuple[np.ndarray, dict]:
        pipeline = Pipeline(load_config(None, ["model.name=oracle", f"backend.solve_on={path}"]), CPU)
        for k in (2, 0, 1, 3):
            pipeline.step(frames[k])
        pipeline.finish()
        return np.stack(pipeline.poses()), pipeline.backend.summary()

    host, s_host = run("host")
    device, s_device = run("device")
    assert s_host["solves"] == s_device["solves"] >= 3 and s_host["loop_edges"] >= 1
    assert s_host["iterations"] == s_device["iterations"]
    assert np.abs(host[:, :3, 3] - device[:, :3, 3]).max() < 1e-6
    unit = lambda T: T[:, :3, :3] / np.cbrt(np.linalg.det(T[:, :3, :3]))[:, None, None]  # noqa: E731  (s·R → R)
    R = np.einsum("nji,njk->nik", unit(host), unit(device))  # R_hostᵀ·R_device
    angle = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert angle.max() < 1e-6
