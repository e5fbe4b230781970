"""The backend's schedule (local solves, global ones for unexplained loops) and its bounded solve memory.

The schedule is checked on real frames with revisits (the shared 7-Scenes kitchen, every 8th frame): it must
land where global solves land, on the same edges. The memory bound is checked on a synthetic graph whose
all-resident linearisation would need half a gigabyte.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pow3rmap.backend.solver import solve_graph
from pow3rmap.backend.synthetic import make_graph, perturb
from pow3rmap.config import BackendConfig
from pow3rmap.io.datasets import open_sequence
from pow3rmap.testing import SHARED_DATA, deterministic_run

KITCHEN = SHARED_DATA / "7scenes_redkitchen_first500"
needs_kitchen = pytest.mark.skipif(not KITCHEN.is_dir(), reason="../shared/data/7scenes_redkitchen_first500 is not present")
CPU = torch.device("cpu")


def _run(frames, *sets):
    return deterministic_run(frames, *sets)  # two schedules compared: Open3D's threaded sums would differ too


@needs_kitchen
def test_local_schedule_lands_where_global_solves_do_on_the_kitchen_loops():
    # 63 frames (every 8th: 6 cm and 2° apart), 21 keyframes, loop edges where the camera comes back.
    seq = open_sequence(KITCHEN, stride=8)
    frames = [seq[i] for i in range(len(seq))]
    local = _run(frames)
    full = _run(frames, "backend.scope=global", "backend.solve=every_keyframe")
    s_local, s_full = local.backend.summary(), full.backend.summary()
    assert s_local["loop_edges"] >= 1 and s_local["local_solves"] >= 1
    assert s_full["local_solves"] == 0 and s_full["global_solves"] == len(full.map) - 1
    # The same edges (the schedule changes where solves act, not what is matched) ...
    assert [(e.i, e.j, e.kind) for e in local.backend.graph.edges] == [(e.i, e.j, e.kind) for e in full.backend.graph.edges]
    # ... and the same keyframe poses within 1 cm (measured 1.4 mm): a local solve holds the keyframes outside
    # its window fixed, so it stops a little short of where a global one settles; the ATE here is ~5 cm.
    A = np.stack([k.T_WC for k in local.map])
    B = np.stack([k.T_WC for k in full.map])
    assert np.abs(A[:, :3, 3] - B[:, :3, 3]).max() < 0.01
    # Sensor depth is metric, so backend.scale auto holds every keyframe's scale at 1 (a free Sim(3) let it
    # drift by up to 7 % on the whole kitchen, which bent the fused map by centimetres).
    for T in (A, B):
        assert np.abs(np.cbrt(np.linalg.det(T[:, :3, :3])) - 1.0).max() < 1e-9
    # The local schedule's solves are cheaper: fewer correspondences linearised in all.
    lin = lambda p: sum(s.correspondences * (s.iterations + 1) for s in p.backend.solves)  # noqa: E731
    assert lin(local) < lin(full)


# Run in a fresh process with glibc returning every freed block over 64 kB to the system at once, so that the
# resident set follows live memory and its high-water mark (reset through /proc/self/clear_refs) is the solve's.
_MEASURE = """
import json
from pathlib import Path
from pow3rmap.backend.solver import solve_graph
from pow3rmap.backend.synthetic import make_graph, perturb
from pow3rmap.config import BackendConfig

def field(key):
    return next(int(l.split()[1]) for l in Path("/proc/self/status").read_text().splitlines() if l.startswith(key)) / 1024

def peak(fn):
    Path("/proc/self/clear_refs").write_text("5")
    base = field("VmRSS:")
    fn()
    return field("VmHWM:") - base

G = make_graph(30, H=192, W=256, loops=9, seed=0)
P = perturb(G.poses, rotation=0.005, translation=0.01, log_scale=0.005, seed=1)
solve = lambda chunk, cache: (lambda: solve_graph(P, G.data, G.edges, [0],
    BackendConfig(max_iter=2, chunk_correspondences=chunk, solve_cache_mb=cache)))
solve(1 << 16, 0)()  # warm-up: first-call allocations and lazy imports are not the solve's
print(json.dumps({"corr": sum(len(e) for e in G.edges), "small": peak(solve(1 << 16, 0)),
                  "cached": peak(solve(1 << 16, 256)), "large": peak(solve(1 << 20, 0))}))
"""


def _can_measure_peak() -> bool:
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return "VmHWM" in Path("/proc/self/status").read_text()
    except OSError:
        return False


@pytest.mark.skipif(not _can_measure_peak(), reason="needs Linux /proc/self/clear_refs to reset the peak RSS")
def test_solve_working_memory_is_set_by_the_chunk_not_by_the_graph():
    # 30 keyframes at 256x192, every pixel: 76 edge directions, 2.4 M correspondences (24 MB stored at 10 B).
    # Resident padded planes for the whole graph (~330 B per correspondence) would need about 0.8 GB.
    # Streamed with 64 k correspondences per chunk and no cache, a solve needs one chunk (measured 21 MB;
    # bound 64 k × 350 B + 20 MB of small per-edge blocks and allocator slack = 41 MB). The fixed-plane cache
    # adds at most 28 B per correspondence (68 MB here; measured 86 MB in all). A 16x larger chunk needs about
    # 16x more (measured 328 MB): the chunk sets the working memory, not the graph.
    env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536"}
    out = subprocess.run([sys.executable, "-c", _MEASURE], env=env, capture_output=True, text=True, timeout=300,
                         cwd=Path(__file__).resolve().parents[2], check=True)
    m = json.loads(out.stdout.strip().splitlines()[-1])
    assert m["corr"] > 2_000_000
    assert m["small"] < (65536 * 350) / 2**20 + 20, m
    assert m["cached"] < m["small"] + m["corr"] * 28 / 2**20 + 20, m
    assert 8 * m["small"] < m["large"] < (2**20 * 350) / 2**20 + 60, m


def test_streaming_changes_nothing_numerically():
    # One chunk per edge against all edges in one chunk, with and without the cache: the same poses to
    # 1e-6 (m and relative scale); only the order of float64 sums differs.
    G = make_graph(12, H=48, W=64, loops=3, seed=0)
    P = perturb(G.poses, rotation=0.005, translation=0.01, log_scale=0.005, seed=1)
    a = solve_graph(P, G.data, G.edges, [0], BackendConfig(max_iter=3, chunk_correspondences=1, solve_cache_mb=0))
    b = solve_graph(P, G.data, G.edges, [0], BackendConfig(max_iter=3, chunk_correspondences=1 << 22))
    assert a.iterations == b.iterations
    np.testing.assert_allclose(a.poses.numpy(), b.poses.numpy(), atol=1e-6)
