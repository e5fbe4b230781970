"""pow3rmap/tools/bench_memory.py and memory_ledger.py: the ledger counts what the map holds, each buffer once,
and a map entry holds no more than its budget."""

import numpy as np
import torch

from pow3rmap.config import load_config
from pow3rmap.io.datasets import open_sequence
from pow3rmap.pipeline import Pipeline
from pow3rmap.testing import BUNDLED_SAMPLE
from pow3rmap.tools.bench_memory import entry_budget, keyframe_kind
from pow3rmap.tools.memory_ledger import Ledger, account, per_entry


def test_the_ledger_counts_each_buffer_once():
    ledger = Ledger()
    t = torch.zeros(10, 3)
    ledger.add("a", t)
    ledger.add("a", t[2:])  # a view of the same storage
    ledger.add("b", torch.zeros(4, dtype=torch.uint8))
    array = np.zeros(8, dtype=np.float32)
    ledger.add("c", array)
    ledger.add("c", torch.from_numpy(array))  # a tensor sharing a NumPy array's memory
    ledger.add("c", array[4:])  # a NumPy view
    assert ledger.total("a") == 120 and ledger.total("c") == 32 and ledger.total() == 156
    assert ledger.total(device="host") == 156


def _bundled_run() -> Pipeline:
    seq = open_sequence(BUNDLED_SAMPLE)
    pipeline = Pipeline(load_config(None, ["model.name=sensor"]), torch.device("cpu"))
    for i in range(len(seq)):
        pipeline.step(seq[i])
    pipeline.finish()
    return pipeline


def test_map_entries_hold_no_more_than_their_budget():
    # The bundled 40 frames make 2 keyframes and 2 map-only entries at 512×384 (196,608 pixels).
    pipeline = _bundled_run()
    ledger = account(pipeline)
    kfs, mos = len(pipeline.map.keyframes), len(pipeline.map.map_only)
    assert kfs >= 2 and mos >= 1
    h, w = pipeline.map.keyframes[0].pointmap.C.shape
    pixels = h * w
    # Exactly what the shapes say: a keyframe's frame is colour 3 + depth 4 B a pixel; its pointmap holds nothing
    # more (rebuilt from that depth; a float32 X and C were 16 B a pixel more); a map-only entry depth 2 +
    # confidence 2 + colour 3.
    assert ledger.total("keyframe images") == kfs * pixels * 7
    assert ledger.total("keyframe pointmaps") == 0
    assert ledger.total("map-only images") == mos * pixels * 7
    assert keyframe_kind(pipeline) == "keyframe"
    entry = per_entry(ledger, kfs, mos)
    # The budget (docs/map.md §What a map entry holds): 7 B a pixel and 1 MiB for a sensor keyframe's features and
    # edges (the goal is 2.5 MiB at 512×384: 2.34 MiB), 7 B a pixel for a map-only entry (1.31 MiB; it was
    # 3.56 MiB as a float32 pointmap).
    assert entry["keyframe"] <= entry_budget("keyframe", pixels) <= 2.5 * 2**20
    assert entry["map-only"] <= entry_budget("map-only", pixels)
    assert entry["map-only"] <= 1.32 * 2**20  # what a 512×384 map-only entry holds, not the budget's own constant


def test_network_weights_are_counted_in_the_dtype_a_run_stores_them_in():
    from pow3rmap.tools.bench_memory import network_weight_bytes

    n, fp32, dtype = network_weight_bytes()  # the CPU: float32
    _, bf16, dtype_cuda = network_weight_bytes(None, torch.device("cuda"))  # CUDA default: bf16, heads float32
    heads = (768 + 1) * (4 + 8) * 16 * 16  # two linear heads, 768 -> (4 and 8 channels) × 16² pixels, with biases
    assert (dtype, dtype_cuda) == (torch.float32, torch.bfloat16) and n == 555_733_504
    assert fp32 == 4 * n and bf16 == 2 * (n - heads) + 4 * heads  # 2.07 GiB -> 1.04 GiB


def test_the_long_session_ate_uses_the_frames_with_ground_truth():
    # The bundled sample's ground truth covers its first 5 frames only (the rest are NaN): played forward and back
    # they are positions 0-4 and 75-79, one set in each 40-frame row. Clean depth tracks them to 0.1 mm (measured);
    # 5 mm is far from what a misaligned or NaN-poisoned ATE would read.
    from pow3rmap.io.datasets.pingpong import PingPong
    from pow3rmap.tools.bench_memory import block_ate

    frames = PingPong(open_sequence(BUNDLED_SAMPLE), 1)
    pipeline = Pipeline(load_config(None, ["model.name=sensor"]), torch.device("cpu"))
    for read in frames.reads():
        pipeline.process(read)
    pipeline.finish()
    rows = [{"frames": 40}, {"frames": 80}]
    ate = block_ate(pipeline, frames.gt_poses, rows)
    assert 0 <= ate < 0.5 and all(0 <= row["ate_cm"] < 0.5 for row in rows)
