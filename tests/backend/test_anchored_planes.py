"""The backend's resident anchored depths (`AnchoredPlanes`): the rows a solve reads in place are exactly the
stacked `keyframe_data`, a fused (replaced) pointmap gets a new row while an earlier snapshot keeps its own,
growth keeps every row, and a keyframe's sensor depth goes to the device once however often it is re-anchored.
"""

import dataclasses

import numpy as np
import torch

import pow3rmap.backend.planes as planes_module
from pow3rmap.backend.planes import AnchoredPlanes
from pow3rmap.backend.solver import solve_graph
from pow3rmap.backend.synthetic import make_graph, perturb
from pow3rmap.config import BackendConfig
from pow3rmap.frames import Frame
from pow3rmap.geometry.lie import Sim3
from pow3rmap.mapping.keyframes import Keyframe
from pow3rmap.testing import keyframe_data
from pow3rmap.types import Pointmap

CPU = torch.device("cpu")


def _keyframes(G, scale: float = 1.1) -> list[Keyframe]:
    """Keyframes whose predicted depth is the true depth × ``scale`` with holes in the sensor depth (every 7th
    pixel), so the anchored rows mix sensor and predicted depth."""
    H, W = G.data.H, G.data.W
    K = G.data.K.double().numpy()
    out = []
    for k in range(G.poses.shape[0]):
        z = G.data.depth[k].reshape(H, W)
        X = G.data.rays.reshape(H, W, 3) * z[..., None] * scale
        sensor = z.numpy().astype(np.float32).copy()
        sensor.reshape(-1)[k % 7::7] = 0.0
        frame = Frame(k, float(k), np.zeros((H, W, 3), np.uint8), sensor, K)
        pm = Pointmap(X=X, C=torch.full((H, W), 1.0 + k), rgb=torch.zeros(H, W, 3, dtype=torch.uint8))
        out.append(Keyframe(k, float(k), Sim3(G.poses[k]).matrix().numpy(), K, pm, frame))
    return out


def _rows(planes, keyframes):
    depth, confidence, rows = planes.planes(list(enumerate(keyframes)))
    return depth[rows], confidence[rows]


def test_resident_rows_equal_the_stacked_keyframe_data_and_solve_the_same():
    G = make_graph(6, H=24, W=32, loops=1, seed=0)
    keyframes = _keyframes(G)
    stacked = keyframe_data(keyframes, anchor=True, device=CPU)
    planes = AnchoredPlanes(anchor=True, device=CPU)
    depth, confidence = _rows(planes, keyframes)
    assert torch.equal(depth, stacked.depth) and torch.equal(confidence, stacked.confidence)
    # The anchor took the sensor where it has data and the (10 % too deep) prediction in its holes.
    assert torch.equal(depth[0, 1:7], G.data.depth[0, 1:7]) and depth[0, 0] > G.data.depth[0, 0]
    # A solve reading the planes in place (rows into a store with spare capacity) is the stacked data's solve
    # bit for bit: the same values are gathered.
    d, c, rows = planes.planes(list(enumerate(keyframes)))
    assert d.shape[0] > len(keyframes)
    resident = dataclasses.replace(stacked, depth=d, confidence=c, rows=rows)
    P = perturb(G.poses, 0.01, 0.02, 0.0, seed=1)
    a = solve_graph(P, stacked, G.edges, [0], BackendConfig())
    b = solve_graph(P, resident, G.edges, [0], BackendConfig())
    assert a.iterations >= 1 and torch.equal(a.poses, b.poses) and a.final_cost == b.final_cost


def test_a_replaced_pointmap_gets_a_new_row_and_an_earlier_snapshot_keeps_its_own():
    G = make_graph(3, H=24, W=32, loop_pairs=[], seed=0)
    keyframes = _keyframes(G)
    planes = AnchoredPlanes(anchor=False, device=CPU)
    depth, confidence, rows = planes.planes(list(enumerate(keyframes)))
    before = depth[rows].clone()
    pm = keyframes[2].pointmap
    keyframes[2].pointmap = Pointmap(X=pm.X * 2.0, C=pm.C, rgb=pm.rgb)  # fused: a new pointmap object
    depth2, _, rows2 = planes.planes(list(enumerate(keyframes)))
    assert rows2[2] != rows[2] and torch.equal(rows2[:2], rows[:2])
    assert torch.allclose(depth2[rows2[2]], 2.0 * before[2])
    assert torch.equal(depth[rows], before)  # the first snapshot's rows are untouched (a running solve's view)


def test_growth_keeps_every_row_and_drops_the_abandoned_ones():
    G = make_graph(40, H=12, W=16, loop_pairs=[], seed=0)
    keyframes = _keyframes(G)
    stacked = keyframe_data(keyframes, anchor=True, device=CPU)
    planes = AnchoredPlanes(anchor=True, device=CPU)
    for n in range(1, 41):  # one keyframe more per snapshot, and the previous one fused (rebuilt) meanwhile
        if n >= 2:
            pm = keyframes[n - 2].pointmap
            keyframes[n - 2].pointmap = Pointmap(X=pm.X.clone(), C=pm.C, rgb=pm.rgb)
        depth, confidence = _rows(planes, keyframes[:n])
        assert torch.equal(depth, stacked.depth[:n]) and torch.equal(confidence, stacked.confidence[:n])
    # 79 rows written for 40 live ones: growth copied only the live rows, so the planes never held more than
    # 1.5 × 40 + 1 slots.
    assert 40 <= planes.depth.shape[0] <= int(1.5 * 40) + 1


def test_a_keyframe_sensor_depth_is_uploaded_once_while_it_is_fused(monkeypatch):
    G = make_graph(4, H=24, W=32, loop_pairs=[], seed=0)
    keyframes = _keyframes(G)
    uploads = []
    real = planes_module.sensor_depth
    monkeypatch.setattr(planes_module, "sensor_depth", lambda kf, device: uploads.append(kf.frame_index)
                        or real(kf, device))
    planes = AnchoredPlanes(anchor=True, device=CPU)
    for _ in range(5):  # keyframe 3 is fused between every two snapshots (a two-view front end's current one)
        pm = keyframes[3].pointmap
        keyframes[3].pointmap = Pointmap(X=pm.X * 1.01, C=pm.C, rgb=pm.rgb)
        depth, _ = _rows(planes, keyframes)
        counted = len(uploads)
        expected = keyframe_data(keyframes, anchor=True, device=CPU).depth  # uploads all four, not counted
        del uploads[counted:]
        assert torch.equal(depth, expected)
    assert sorted(uploads) == [0, 1, 2, 3]  # each once: the fused keyframe's stays resident
