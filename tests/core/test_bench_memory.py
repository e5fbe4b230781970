"""pow3rmap/tools/bench_memory.py: its ledger counts what the map holds, each storage once."""

import torch

from pow3rmap.config import load_config
from pow3rmap.io.datasets import open_sequence
from pow3rmap.pipeline import Pipeline
from pow3rmap.testing import BUNDLED_SAMPLE
from pow3rmap.tools.bench_memory import Ledger, account


def test_the_ledger_counts_each_storage_once():
    ledger = Ledger()
    t = torch.zeros(10, 3)
    ledger.add("a", t)
    ledger.add("a", t[2:])  # a view of the same storage
    ledger.add("b", torch.zeros(4, dtype=torch.uint8))
    assert ledger.total("a") == 120 and ledger.total() == 124 and ledger.total(device="cpu") == 124


def test_keyframe_pointmaps_cost_what_their_shapes_say():
    seq = open_sequence(BUNDLED_SAMPLE, max_frames=12)
    pipeline = Pipeline(load_config(None, ["model.name=sensor"]), torch.device("cpu"))
    for i in range(len(seq)):
        pipeline.step(seq[i])
    pipeline.finish()
    ledger = account(pipeline)
    h, w = seq[0].depth.shape
    # X float32 (12 B), C float32 (4 B), rgb uint8 (3 B) per pixel: 3.56 MiB at 512x384.
    assert ledger.total("keyframe pointmaps") == len(pipeline.map.keyframes) * h * w * 19
    assert ledger.total("keyframe frames", "host") == len(pipeline.map.keyframes) * h * w * (3 + 4)


def test_network_weights_are_counted_in_the_dtype_a_run_stores_them_in():
    from pow3rmap.tools.bench_memory import network_weight_bytes

    n, fp32, dtype = network_weight_bytes()  # the CPU: float32
    _, bf16, dtype_cuda = network_weight_bytes(None, torch.device("cuda"))  # CUDA default: bf16, heads float32
    heads = (768 + 1) * (4 + 8) * 16 * 16  # two linear heads, 768 -> (4 and 8 channels) × 16² pixels, with biases
    assert (dtype, dtype_cuda) == (torch.float32, torch.bfloat16) and n == 555_733_504
    assert fp32 == 4 * n and bf16 == 2 * (n - heads) + 4 * heads  # 2.07 GiB -> 1.04 GiB
