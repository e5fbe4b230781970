"""pow3rmap/tools/bench_network.py runs its variants on the CPU and reports times, memory and errors vs fp32."""

import json

import torch

from pow3rmap.tools.bench_network import DEFINITIONS, build_predictors, main


def test_variants_at_the_tiny_configuration(tmp_path, capsys):
    out = tmp_path / "bench.json"
    args = ["--device", "cpu", "--threads", "1", "--definition", "tiny", "--size", "32x48", "--runs", "1",
            "--warmup", "0", "--variants", "bf16-autocast,bf16", "--json", str(out)]
    assert main(args) == 0
    assert "bf16-autocast" in capsys.readouterr().out
    res = json.loads(out.read_text())
    assert set(res["variants"]) == {"fp32", "bf16-autocast", "bf16"}  # fp32 added: the reference
    fp32, bf16 = res["variants"]["fp32"], res["variants"]["bf16"]
    for what in ("track", "pair"):
        assert fp32[what]["ratio_vs_fp32"] == 1.0 and fp32[what]["median_ms"] > 0 and fp32[what]["rel_err"] == {}
        worst = max(e[0] for e in bf16[what]["rel_err"].values())
        # bf16 really ran (errors far above fp32 rounding) and stayed within the parity tolerance of bf16 weights.
        assert 1e-4 < worst < 3e-2, worst
    # bf16 weights: half the bytes, except the heads' (float32); bf16 autocast keeps the fp32 weights.
    w32, w16 = fp32["track"]["weights_bytes"], bf16["track"]["weights_bytes"]
    assert res["variants"]["bf16-autocast"]["track"]["weights_bytes"] == w32
    assert w32 / 2 < w16 < w32


def test_variants_of_one_dtype_share_their_weights():
    p = build_predictors(DEFINITIONS["tiny"], ["fp32", "bf16-autocast", "bf16", "compiled"], torch.device("cpu"))

    def same(a, b):
        return p[a].model.enc_blocks[0].attn.qkv.weight.data_ptr() == p[b].model.enc_blocks[0].attn.qkv.weight.data_ptr()

    assert same("fp32", "bf16-autocast") and same("bf16", "compiled") and not same("fp32", "bf16")
    assert p["compiled"].model.compiled and not p["bf16"].model.compiled
