"""The Pow3R predictor's network settings: weights dtype and compute dtype per device, weights cast at load,
TF32 scoped to the heads, and torch.compile of the encoder and decoders (same outputs as eager)."""

from __future__ import annotations

import pytest
import torch

from pow3rmap.config import ModelConfig
from pow3rmap.device import tf32_matmuls
from pow3rmap.models.pow3r import Pow3R
from pow3rmap.models.pow3r_predictor import Pow3rPredictor, network_dtypes
from pow3rmap.testing import CUDA as needs_cuda
from pow3rmap.testing import DEVICES, synthetic_frames

CPU, CUDA = torch.device("cpu"), torch.device("cuda")  # a device object needs no GPU: only its type is read
BF16, FP16, FP32 = torch.bfloat16, torch.float16, torch.float32

# One encoder and one decoder block of width 32, with the release mode (CLS tokens, injection in block 0): the
# smallest network with every kind of block, so that inductor compiles it in seconds rather than minutes.
ONE_BLOCK_DEF = (
    "Pow3R(mode='inject[0]_cls', patch_embed_cls='ManyAR_PatchEmbed', img_size=(512, 512), "
    "head_type='linear_pts3d+conf;linear_pts3d+conf+pts3d2+conf2', pos_embed='RoPE100', enc_embed_dim=32, "
    "enc_depth=1, enc_num_heads=2, dec_embed_dim=32, dec_depth=1, dec_num_heads=2)"
)


def _frames(n=2, h=64, w=96, seed=0):
    """Smooth random RGB-D frames with a 640×480-like K scaled to w (values only need to be plausible)."""
    return synthetic_frames(n, h, w, seed, focal=0.8, noise=10.0)


@pytest.mark.parametrize(
    "precision, weights, device, expected",
    [
        ("auto", "auto", CUDA, (BF16, BF16)),  # the CUDA default: bf16 weights under bf16 autocast
        ("auto", "auto", CPU, (None, FP32)),  # the CPU default: fp32 as before (byte-identical runs)
        ("bf16", "auto", CPU, (BF16, FP32)),  # CPU autocast opt-in keeps fp32 weights, as before
        ("fp32", "auto", CUDA, (None, FP32)),
        ("fp16", "auto", CUDA, (FP16, FP16)),
        ("auto", "bfloat16", CPU, (BF16, BF16)),  # reduced weights make auto compute in their dtype
        ("auto", "float16", CUDA, (FP16, FP16)),
        ("bf16", "bfloat16", CPU, (BF16, BF16)),
        ("auto", "float32", CUDA, (BF16, FP32)),  # fp32 weights under bf16 autocast (the former CUDA setting)
    ],
)
def test_network_dtypes(precision, weights, device, expected):
    assert network_dtypes(ModelConfig(precision=precision, weights_dtype=weights), device) == expected


def test_predictor_casts_the_weights_it_is_given():
    torch.manual_seed(0)
    model = Pow3R.from_definition(ONE_BLOCK_DEF)
    predictor = Pow3rPredictor(model, ModelConfig(name="pow3r", weights_dtype="bfloat16"), CPU)
    assert (predictor.dtype, predictor.weights_dtype) == (BF16, BF16)
    assert predictor.model.enc_blocks[0].mlp.fc1.weight.dtype == BF16
    assert predictor.model.downstream_head2.proj.weight.dtype == FP32
    f0, f1 = _frames()
    pred = predictor.predict_pair(f1, f0)
    assert pred.X_ii.dtype == FP32 and pred.X_ii.shape == (64, 96, 3) and torch.isfinite(pred.X_ji).all()
    assert (pred.C_jj > 1).all()


@needs_cuda
def test_cuda_default_runs_bf16_weights_and_leaves_tf32_as_found():
    torch.manual_seed(0)
    matmul = torch.backends.cuda.matmul
    before = matmul.allow_tf32
    predictor = Pow3rPredictor(Pow3R.from_definition(ONE_BLOCK_DEF), ModelConfig(name="pow3r"), CUDA)
    assert (predictor.dtype, predictor.weights_dtype) == (BF16, BF16)
    assert predictor.model.downstream_head1.proj.weight.dtype == FP32
    f0, f1 = _frames()
    pred = predictor.predict_pair(f1, f0)
    assert pred.X_ii.dtype == FP32 and pred.X_ii.device.type == "cuda" and torch.isfinite(pred.X_jj).all()
    assert matmul.allow_tf32 == before  # on only around the heads' GEMM


def test_tf32_is_scoped_to_its_block_and_nests():
    """The process-wide cuBLAS switch is on only inside the block (CUDA devices), restored by the last holder."""
    matmul = torch.backends.cuda.matmul
    before = matmul.allow_tf32
    try:
        matmul.allow_tf32 = False
        with tf32_matmuls(CPU):
            assert matmul.allow_tf32 is False  # the CPU has no TF32: nothing changes
        with tf32_matmuls(CUDA):
            assert matmul.allow_tf32 is True
            with tf32_matmuls(CUDA):
                assert matmul.allow_tf32 is True
            assert matmul.allow_tf32 is True  # the outer block still holds it
        assert matmul.allow_tf32 is False
        matmul.allow_tf32 = True  # a user's own global choice is what comes back
        with tf32_matmuls(CUDA):
            pass
        assert matmul.allow_tf32 is True
        matmul.allow_tf32 = False
        with pytest.raises(RuntimeError, match="inside"):
            with tf32_matmuls(CUDA):
                raise RuntimeError("inside")
        assert matmul.allow_tf32 is False  # restored on an error too
    finally:
        matmul.allow_tf32 = before


@pytest.mark.slow
@pytest.mark.parametrize("device", DEVICES)
def test_compiled_predictor_matches_eager(device):
    """model.compile: inductor's fused kernels give the eager outputs to float32 rounding.

    Slow-ish: on the CPU it compiles two graphs with the C++ compiler (about 20 s on a quiet 2-core machine, over
    a minute on a loaded one; seconds when torch's compile cache is warm). Both run fp32 (on CUDA too, where the
    default would be bf16), so that the tolerance is the one the reference fixture gives for fused kernels
    (rtol 1e-4, atol 1e-5 in pointmap units); measured 5e-7 on the CPU.
    """
    from torch._dynamo.utils import counters

    device = torch.device(device)
    torch.manual_seed(0)
    model = Pow3R.from_definition(ONE_BLOCK_DEF)
    twin = Pow3R(model.config)
    twin.load_state_dict(model.state_dict())
    fp32 = {"name": "pow3r", "precision": "fp32", "weights_dtype": "float32"}
    eager = Pow3rPredictor(model, ModelConfig(**fp32), device)
    compiled = Pow3rPredictor(twin.eval(), ModelConfig(**fp32, compile=True), device)
    assert compiled.model.compiled and not eager.model.compiled
    torch._dynamo.reset()
    counters.clear()
    f0, f1, f2 = _frames(3)
    # A keyframe's single-view pass F(I, I) (its tokens twice), then passes against it: all reuse the same graphs.
    for frame, keyframe in ((f0, f0), (f1, f0), (f2, f0)):
        want, got = eager.predict_pair(frame, keyframe), compiled.predict_pair(frame, keyframe)
        for key in ("X_ii", "C_ii", "X_ji", "C_ji", "X_jj", "C_jj"):
            torch.testing.assert_close(getattr(got, key), getattr(want, key), rtol=1e-4, atol=1e-5)
    assert counters["stats"]["unique_graphs"] == 2, dict(counters["stats"])  # encoder and decoders, once each
    assert not counters["graph_break"], dict(counters["graph_break"])  # one graph each: nothing runs eagerly
