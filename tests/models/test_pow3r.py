"""Pow3R network: parity with upstream (fixtures), structure of the real configuration, priors,
batching, portrait inputs, and one clear error per bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from pow3rmap.errors import Pow3rmapError
from pow3rmap.models.pow3r import CheckpointError, NetworkInputError, Pow3R, make_priors
from pow3rmap.testing import DEVICES, SHARED_FIXTURES

FIXTURES = SHARED_FIXTURES / "pow3r_reference"
needs_fixtures = pytest.mark.skipif(
    not (FIXTURES / "inputs.npz").exists(), reason=f"Pow3R reference fixtures not found at {FIXTURES}"
)

MODELS = ("tiny_inject0_cls", "tiny_inject0_05")
CASES = ("c0_none", "c1_K12", "c2_K12_D12", "c3_D1", "c4_K12_D2", "c5_K12_D12_RT", "c6_K12_D1empty", "c7_sym_K12_D12")
OUTPUTS = (("pred1", "pts3d"), ("pred1", "conf"), ("pred2", "pts3d_in_other_view"), ("pred2", "conf"),
           ("pred2", "pts3d2"), ("pred2", "conf2"))  # fmt: skip
TINY_DEF = (
    "Pow3R(mode='inject[0]_cls', patch_embed_cls='ManyAR_PatchEmbed', img_size=(512, 512), "
    "head_type='linear_pts3d+conf;linear_pts3d+conf+pts3d2+conf2', pos_embed='RoPE100', enc_embed_dim=64, "
    "enc_depth=4, enc_num_heads=4, dec_embed_dim=48, dec_depth=4, dec_num_heads=4)"
)


def assert_close(ours: torch.Tensor, ref: np.ndarray, what: str, rtol=1e-5, atol=1e-5):
    ours = ours.detach().cpu().numpy()
    assert ours.shape == ref.shape, f"{what}: shape {ours.shape} != {ref.shape}"
    err = np.abs(ours - ref).max()
    assert np.allclose(ours, ref, rtol=rtol, atol=atol), f"{what}: max abs error {err:.3g}"


# ------------------------------------------------------------------------------------------------
# Fixture helpers


@pytest.fixture(scope="module", autouse=True)
def single_thread():
    """The tiny models are latency-bound: one thread is faster and immune to OpenMP barrier stalls
    when other processes share the cores."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def inputs():
    return dict(np.load(FIXTURES / "inputs.npz"))


@pytest.fixture(scope="module")
def models():
    return {name: Pow3R.from_checkpoint(FIXTURES / f"{name}.pth") for name in MODELS}


@pytest.fixture(scope="module")
def references():
    return {name: dict(np.load(FIXTURES / f"{name}_outputs.npz")) for name in MODELS}


def case_views(inputs, case):
    """The two view dicts upstream was fed for a case (c7 built by stacking, as the README says)."""
    if case == "c7_sym_K12_D12":
        a, b = case_views(inputs, "c2_K12_D12")
        return tuple(
            {k: torch.cat([first[k], second[k]]) for k in first if k != "instance"} | {"instance": inst}
            for first, second, inst in ((a, b, ["0", "1"]), (b, a, ["1", "0"]))
        )
    views = ({"instance": ["0"]}, {"instance": ["1"]})
    for use in inputs[f"cases/{case}/uses"]:
        _, view, key = str(use).split("/")
        views[view == "view2"]["known_depth" if key == "known_depth_empty" else key] = torch.from_numpy(inputs[use])
    return views


class Recorder:
    """Forward hooks that keep the outputs of named submodules, in call order."""

    def __init__(self, model, names):
        self.out = {n: [] for n in names}
        mods = dict(model.named_modules())
        self.handles = [mods[n].register_forward_hook(self._hook(n)) for n in names]

    def _hook(self, name):
        return lambda mod, args, out: self.out[name].append(out.detach())

    def first_rows(self, name):
        """Outputs of all calls stacked along the batch: row 0 is view 1, row 1 view 2 (B=1)."""
        return torch.cat(self.out[name])

    def close(self):
        for h in self.handles:
            h.remove()


# ------------------------------------------------------------------------------------------------
# Parity with upstream


@needs_fixtures
@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("name", MODELS)
def test_outputs_match_upstream(models, references, inputs, name, case):
    model, ref = models[name], references[name]
    with torch.no_grad():
        pred1, pred2 = model(*case_views(inputs, case))
    assert list(pred2) == ["conf", "pts3d2", "conf2", "pts3d_in_other_view"]  # upstream's dict order
    for group, key in OUTPUTS:
        out = (pred1 if group == "pred1" else pred2)[key]
        assert out.dtype == torch.float32
        assert_close(out, ref[f"{case}/{group}/{key}"], f"{name}/{case}/{group}/{key}")
    assert (pred1["conf"] > 1).all() and (pred2["conf2"] > 1).all()


@needs_fixtures
@pytest.mark.parametrize("case", CASES[:7])
@pytest.mark.parametrize("name", MODELS)
def test_intermediates_match_upstream(models, references, inputs, name, case):
    """Localises a mismatch: patch/prior embeddings, encoder output, decoder block 0, final tokens."""
    model, ref = models[name], references[name]
    cls = model.config.cls_token
    names = ["patch_embed", "patch_embed_rays", "patch_embed_depth", "pose_embed", "enc_norm",
             "dec_blocks.0", "dec_blocks2.0", "dec_norm"]  # fmt: skip
    rec = Recorder(model, names)
    try:
        with torch.no_grad():
            model(*case_views(inputs, case))
    finally:
        rec.close()
    dbg = f"{case}/debug"
    h, w = 64 // 16, 96 // 16
    grid = np.stack(np.meshgrid(np.arange(h), np.arange(w), indexing="ij"), -1).reshape(1, h * w, 2)
    np.testing.assert_array_equal(ref[f"{dbg}/pos1"], grid)  # our RoPE assumes row-major (row, col)
    np.testing.assert_array_equal(ref[f"{dbg}/pos2"], grid)
    assert_close(rec.first_rows("patch_embed")[:1], ref[f"{dbg}/patch_embed1"], "patch_embed1")
    for ours, theirs in (("patch_embed_rays", "rays_emb1"), ("patch_embed_depth", "depth_emb1")):
        if f"{dbg}/{theirs}" in ref:
            assert_close(rec.first_rows(ours)[:1], ref[f"{dbg}/{theirs}"], theirs)
    if f"{dbg}/pose_emb1" in ref:
        assert_close(rec.out["pose_embed"][0].reshape(1, -1), ref[f"{dbg}/pose_emb1"], "pose_emb1")
    enc = rec.first_rows("enc_norm")
    assert_close(enc[:1], ref[f"{dbg}/enc_feat1"], "enc_feat1")
    assert_close(enc[1:], ref[f"{dbg}/enc_feat2"], "enc_feat2")
    for i, block in ((1, "dec_blocks.0"), (2, "dec_blocks2.0")):
        out = rec.out[block][0][:, int(cls) :]
        assert_close(out, ref[f"{dbg}/dec_block0_out{i}"], f"dec_block0_out{i}")
    dec_last = rec.first_rows("dec_norm")
    assert_close(dec_last[:1], ref[f"{dbg}/dec_last1"], "dec_last1")
    assert_close(dec_last[1:], ref[f"{dbg}/dec_last2"], "dec_last2")


# ------------------------------------------------------------------------------------------------
# Priors


@needs_fixtures
def test_make_priors_matches_upstream_helpers(inputs):
    rel = np.linalg.inv(inputs["raw/cam1_to_world"].astype(np.float64)) @ inputs["raw/cam2_to_world"]
    for i in (1, 2):
        priors = make_priors(depth=inputs[f"raw/depth{i}"], K=inputs[f"raw/K{i}"], rel_pose=rel, shape=(64, 96))
        for key in ("known_rays", "known_depth", "known_pose"):
            ref = inputs[f"model_in/view{i}/{key}"]
            assert priors[key].dtype == torch.float32
            assert_close(priors[key], ref, f"view{i}/{key}", rtol=0, atol=2e-7)
    empty = make_priors(depth=np.zeros((64, 96), np.float32))["known_depth"]
    assert_close(empty, inputs["model_in/view1/known_depth_empty"], "known_depth_empty", rtol=0, atol=0)
    assert set(make_priors(K=inputs["raw/K1"], shape=(64, 96))) == {"known_rays"}
    assert make_priors() == {}


def test_make_priors_depth_hygiene_and_errors():
    depth = torch.tensor([[[2.0, float("nan")], [float("inf"), -1.0]]])  # (1, 2, 2): one valid pixel
    prior = make_priors(depth=depth)["known_depth"]
    assert prior.tolist() == [[[[1.0, 0.0], [0.0, 0.0]], [[1.0, 0.0], [0.0, 0.0]]]]
    with pytest.raises(NetworkInputError, match="shape=\\(H, W\\)"):
        make_priors(K=np.eye(3))
    with pytest.raises(NetworkInputError, match="3×3"):
        make_priors(K=np.eye(4), shape=(16, 16))
    with pytest.raises(NetworkInputError, match="depth has shape"):
        make_priors(depth=np.ones((16, 32)), shape=(32, 16))


@needs_fixtures
def test_end_to_end_from_raw_arrays(models, references, inputs):
    """Priors rebuilt by make_priors from raw/* give upstream's outputs (case c5: everything)."""
    rel = np.linalg.inv(inputs["raw/cam1_to_world"].astype(np.float64)) @ inputs["raw/cam2_to_world"]
    views = [
        {"img": torch.from_numpy(inputs[f"raw/img{i}"]), "true_shape": torch.tensor([[64, 96]])}
        | make_priors(depth=inputs[f"raw/depth{i}"], K=inputs[f"raw/K{i}"], rel_pose=rel)
        for i in (1, 2)
    ]
    for name in MODELS:
        with torch.no_grad():
            pred1, pred2 = models[name](*views)
        for group, key in OUTPUTS:
            out = (pred1 if group == "pred1" else pred2)[key]
            assert_close(out, references[name][f"c5_K12_D12_RT/{group}/{key}"], f"{name}/raw/{group}/{key}")


# ------------------------------------------------------------------------------------------------
# Structure of the real configuration


@needs_fixtures
def test_real_config_structure_matches_release_state_dict():
    spec = json.loads((FIXTURES / "real_512_linear_state_dict.json").read_text())
    primary = {e["key"]: (tuple(e["shape"]), e["dtype"]) for e in spec["primary"]["state_dict"]}
    variants = {"primary": (spec["primary"]["definition"], primary, spec["primary"]["n_params"])}
    for name, var in spec["variants"].items():
        keys = {k: v for k, v in primary.items() if k not in var["keys_missing_vs_primary"]}
        keys |= {e["key"]: (tuple(e["shape"]), e["dtype"]) for e in var["keys_extra_vs_primary"]}
        variants[name] = (var["definition"], keys, var["n_params"])
    for name, (definition, expected, n_params) in variants.items():
        model = Pow3R.from_definition(definition, device="meta")  # no memory, no init time
        ours = {k: (tuple(t.shape), str(t.dtype).removeprefix("torch.")) for k, t in model.state_dict().items()}
        assert sorted(set(ours) ^ set(expected)) == [], f"{name}: key sets differ"
        assert ours == expected, f"{name}: shapes or dtypes differ"
        assert sum(t.numel() for t in model.state_dict().values()) == n_params, name
    assert list(Pow3R.from_definition(spec["primary"]["definition"], device="meta").state_dict()) == list(primary)


# ------------------------------------------------------------------------------------------------
# Batching, orientation, precision


@needs_fixtures
def test_batch_of_two_equals_two_single_pairs(models, inputs):
    model = models["tiny_inject0_cls"]
    a, b = case_views(inputs, "c5_K12_D12_RT")
    batched = [{k: torch.cat([v, v]) if isinstance(v, torch.Tensor) else v for k, v in view.items()} for view in (a, b)]
    for view in batched:  # make row 1 a different pair: no pose prior cannot be mixed, so flip the images
        view["img"] = torch.cat([view["img"][:1], view["img"][1:].flip(-1)])
    with torch.no_grad():
        p1, p2 = model(*batched)
        singles = [model(*[{k: (v[r : r + 1] if isinstance(v, torch.Tensor) else v) for k, v in view.items()}
                           for view in batched]) for r in (0, 1)]  # fmt: skip
    for r, (q1, q2) in enumerate(singles):
        for key in q1:
            torch.testing.assert_close(p1[key][r : r + 1], q1[key], rtol=1e-5, atol=1e-6)
        for key in q2:
            torch.testing.assert_close(p2[key][r : r + 1], q2[key], rtol=1e-5, atol=1e-6)


def _transposed_state_dict(model: Pow3R) -> dict:
    """Weights of the same network acting on transposed images (rows <-> columns).

    Patch kernels and head outputs swap their (i, j) pixel offsets; q/k features swap their row and
    column halves so that RoPE rotates each by the other axis's index. If the implementation uses
    H, W, rows and columns consistently, this model on transposed inputs gives transposed outputs.
    """
    cfg, p = model.config, model.config.patch_size
    sd = {k: v.clone() for k, v in model.state_dict().items()}

    def swap_halves(t, heads, n_proj):  # rows laid out (n_proj, heads, 2 halves, d)
        shape = t.shape
        v = t.reshape(n_proj, heads, 2, -1, *shape[1:])
        return v.flip(2).reshape(shape)

    for k in list(sd):
        t = sd[k]
        if k == "patch_embed.proj.weight":
            sd[k] = t.transpose(2, 3).contiguous()
        elif k.startswith("patch_embed_") and k.endswith("proj.2.fc1.weight"):
            sd[k] = t.reshape(t.shape[0], -1, p, p).transpose(2, 3).reshape(t.shape)
        elif k.startswith("downstream_head"):
            sd[k] = t.reshape(-1, p, p, *t.shape[1:]).transpose(1, 2).reshape(t.shape)
        elif ".attn.qkv." in k:
            heads = cfg.enc_num_heads if k.startswith("enc_") else cfg.dec_num_heads
            qk = swap_halves(t[: 2 * t.shape[0] // 3], heads, 2)
            sd[k] = torch.cat([qk, t[2 * t.shape[0] // 3 :]])
        elif ".cross_attn.projq." in k or ".cross_attn.projk." in k:
            sd[k] = swap_halves(t, cfg.dec_num_heads, 1)
    return sd


@needs_fixtures
@pytest.mark.parametrize("name", MODELS)
def test_portrait_input_is_the_transposed_problem(models, inputs, name):
    model = models[name]
    views = case_views(inputs, "c5_K12_D12_RT")
    portrait = [
        {k: (v.transpose(-1, -2) if k in ("img", "known_rays", "known_depth") else v) for k, v in view.items()}
        | {"true_shape": torch.tensor([[96, 64]])}
        for view in views
    ]
    twin = Pow3R(model.config)
    twin.load_state_dict(_transposed_state_dict(model))
    with torch.no_grad():
        ref1, ref2 = model(*views)
        p1, p2 = twin.eval()(*portrait)
    assert p1["pts3d"].shape == (1, 96, 64, 3) and p2["conf2"].shape == (1, 96, 64)
    for ref, out in ((ref1, p1), (ref2, p2)):
        for key in ref:
            torch.testing.assert_close(out[key].transpose(1, 2), ref[key], rtol=1e-4, atol=1e-5)


def test_bf16_autocast_keeps_heads_in_fp32():
    torch.manual_seed(0)
    model = Pow3R.from_definition(TINY_DEF)
    views = [{"img": torch.rand(1, 3, 32, 48) * 2 - 1} | make_priors(depth=torch.rand(32, 48) + 0.5) for _ in range(2)]
    with torch.no_grad():
        ref1, ref2 = model(*views)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low1, low2 = model(*views)
    for ref, low in ((ref1, low1), (ref2, low2)):
        for key in ref:
            assert low[key].dtype == torch.float32 and torch.isfinite(low[key]).all()
            rel = (low[key] - ref[key]).abs().max() / ref[key].abs().max()
            assert rel < 0.1, f"{key}: bf16 relative error {rel:.3g}"


# bf16 weights against the fp32 upstream reference. bf16 keeps an 8-bit significand: each rounding is a relative
# error of at most u = 2^-8 = 3.9e-3. On the way to a head the tiny models round about 4 times per block (the
# residual stream after each add, the inputs of the matmuls) in 4 encoder and 4 decoder blocks; 32 independent
# roundings add up like a random walk, sqrt(32)·u = 2.2e-2 relative. Hence: each pointmap within 2e-2 of its norm
# (RMS over the map) and its worst element within 3e-2 of the map's largest value; measured 1.2e-2 and 1.7e-2.
# The confidence is 1 + exp(x): its relative error is at most |Δx|, and with |x| <= 4 here 2e-2 relative of x
# is 8e-2 of the confidence (measured 4.1e-2). fp32 weights and autocast stay at 1e-5 (the tests above).
BF16_POINTS_RMS, BF16_POINTS_MAX, BF16_CONF = 2e-2, 3e-2, 8e-2


@needs_fixtures
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", MODELS)
def test_bf16_weights_match_upstream_at_bf16_tolerance(inputs, references, name, device):
    """The CUDA default (weights cast to bf16 at load, bf16 autocast, fp32 heads), every case; on the CPU too."""
    model = Pow3R.from_checkpoint(FIXTURES / f"{name}.pth", device=device, weights_dtype=torch.bfloat16)
    ref = references[name]
    for case in CASES:
        views = [{k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in view.items()}
                 for view in case_views(inputs, case)]
        with torch.no_grad(), torch.autocast(torch.device(device).type, dtype=torch.bfloat16):
            pred1, pred2 = model(*views)
        for group, key in OUTPUTS:
            out = (pred1 if group == "pred1" else pred2)[key]
            assert out.dtype == torch.float32, f"{case}/{key}: heads must return fp32"
            out, r = out.double().cpu().numpy(), ref[f"{case}/{group}/{key}"].astype(np.float64)
            what = f"{name}/{case}/{group}/{key}"
            if key.startswith("conf"):
                rel = (np.abs(out - r) / r).max()
                assert rel <= BF16_CONF, f"{what}: confidence relative error {rel:.3g} > {BF16_CONF}"
            else:
                rms = np.linalg.norm(out - r) / np.linalg.norm(r)
                worst = np.abs(out - r).max() / np.abs(r).max()
                assert rms <= BF16_POINTS_RMS, f"{what}: relative RMS error {rms:.3g} > {BF16_POINTS_RMS}"
                assert worst <= BF16_POINTS_MAX, f"{what}: worst element {worst:.3g} of max|ref| > {BF16_POINTS_MAX}"


@needs_fixtures
def test_cast_weights_keeps_the_heads_fp32_and_halves_the_rest():
    fp32 = Pow3R.from_checkpoint(FIXTURES / "tiny_inject0_cls.pth")
    low = Pow3R.from_checkpoint(FIXTURES / "tiny_inject0_cls.pth", weights_dtype=torch.bfloat16)
    for name, param in low.named_parameters():
        head = name.startswith(("downstream_head1.", "downstream_head2."))
        assert param.dtype == (torch.float32 if head else torch.bfloat16), name
        if head:  # never cast down and back: bit-identical to the file
            assert torch.equal(param, dict(fp32.named_parameters())[name]), name
    assert low.cls_token1.dtype == torch.bfloat16  # a direct parameter of the model, not of a child module
    head_bytes = sum(p.numel() * 4 for n, p in fp32.named_parameters() if n.startswith("downstream_head"))
    total = sum(p.numel() * p.element_size() for p in fp32.parameters())
    assert sum(p.numel() * p.element_size() for p in low.parameters()) == (total - head_bytes) // 2 + head_bytes
    assert low.cast_weights(torch.float32).enc_blocks[0].attn.qkv.weight.dtype == torch.float32
    with pytest.raises(ValueError, match="floating point"):
        low.cast_weights(torch.int8)


def test_rope_tables_are_cached_per_resolution():
    model = Pow3R.from_definition(TINY_DEF)
    a = model.rope.tables(4, 6, 16, torch.device("cpu"), torch.float32)
    assert model.rope.tables(4, 6, 16, torch.device("cpu"), torch.float32) is a
    assert model.rope.tables(6, 4, 16, torch.device("cpu"), torch.float32) is not a
    assert model.rope.tables(4, 6, 16, torch.device("cpu"), torch.bfloat16)[0].dtype == torch.bfloat16


# ------------------------------------------------------------------------------------------------
# Bad checkpoints: always a CheckpointError naming the file and the rule


@pytest.fixture()
def tiny_ckpt():
    if not (FIXTURES / "tiny_inject0_cls.pth").exists():
        pytest.skip(f"Pow3R reference fixtures not found at {FIXTURES}")
    return torch.load(FIXTURES / "tiny_inject0_cls.pth", map_location="cpu", weights_only=True)


def _save(tmp_path, obj, name="bad.pth"):
    path = tmp_path / name
    torch.save(obj, path)
    return path


def test_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match="not found") as e:
        Pow3R.from_checkpoint(tmp_path / "nope.pth")
    assert "nope.pth" in str(e.value)


def test_files_that_are_not_checkpoints(tmp_path):
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"this is not a torch file\x00\x01" * 10)
    with pytest.raises(CheckpointError, match="cannot be read as a PyTorch checkpoint") as e:
        Pow3R.from_checkpoint(garbage)
    assert "garbage.pth" in str(e.value)
    with pytest.raises(CheckpointError, match="not a Pow3R checkpoint"):
        Pow3R.from_checkpoint(_save(tmp_path, torch.zeros(3)))
    with pytest.raises(CheckpointError, match="not a Pow3R checkpoint"):
        Pow3R.from_checkpoint(_save(tmp_path, {"state_dict": {}}))
    with pytest.raises(CheckpointError, match="'weights' must be a state_dict"):
        Pow3R.from_checkpoint(_save(tmp_path, {"definition": TINY_DEF, "weights": [1, 2]}))
    with pytest.raises(CheckpointError, match="'definition' must be a string"):
        Pow3R.from_checkpoint(_save(tmp_path, {"definition": 3, "weights": {}}))
    with pytest.raises(CheckpointError, match="'weights' is an empty state_dict"):
        Pow3R.from_checkpoint(_save(tmp_path, {"definition": TINY_DEF, "weights": {}}))


@pytest.mark.parametrize(
    "definition, rule",
    [
        ("os.system('x')", "single call Pow3R"),
        ("Foo()", "single call Pow3R"),
        ("__import__('os').system('x')", "single call Pow3R"),
        ("Pow3R(1)", "positional"),
        ("Pow3R(**kw)", "'\\*\\*' arguments"),
        ("Pow3R(enc_depth=__import__('os'))", "not a literal"),
        ("Pow3R(mode=open('marker', 'w'))", "not a literal"),
        ("Pow3R(", "not valid Python"),
        ("Pow3R(foo=1, enc_depth=4)", "unknown Pow3R argument\\(s\\) foo"),
        ("Pow3R(enc_depth='4')", "enc_depth='4' must be an int"),
        ("Pow3R(mode='embed')", "mode='embed' is not supported"),
        ("Pow3R(mode='inject[0]_ln')", "'_ln' variant"),
        ("Pow3R(head_type='dpt_pts3d+conf;dpt_pts3d+conf')", "only linear heads"),
        ("Pow3R(pos_embed='cosine')", "only RoPE"),
    ],
)
def test_bad_definitions(tmp_path, monkeypatch, definition, rule):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(CheckpointError, match=rule):
        Pow3R.from_definition(definition)
    path = _save(tmp_path, {"definition": definition, "weights": {"x": torch.zeros(1)}, "epoch": 0})
    with pytest.raises(CheckpointError, match=rule) as e:
        Pow3R.from_checkpoint(path)
    assert str(path) in str(e.value)
    assert not (tmp_path / "marker").exists()  # nothing was evaluated


def test_missing_and_unexpected_keys(tmp_path, tiny_ckpt):
    weights = dict(tiny_ckpt["weights"])
    del weights["enc_blocks.1.mlp.fc1.weight"], weights["dec_blocks2.3.norm_y.bias"]
    rule = "2 missing key\\(s\\): enc_blocks.1.mlp.fc1.weight, dec_blocks2.3.norm_y"
    with pytest.raises(CheckpointError, match=rule):
        Pow3R.from_checkpoint(_save(tmp_path, tiny_ckpt | {"weights": weights}))
    weights = dict(tiny_ckpt["weights"]) | {f"extra.{i}.weight": torch.zeros(1) for i in range(7)}
    with pytest.raises(CheckpointError, match="7 unexpected key\\(s\\): extra.0.weight, .*\\(2 more\\)"):
        Pow3R.from_checkpoint(_save(tmp_path, tiny_ckpt | {"weights": weights}))


def test_shape_mismatch(tmp_path, tiny_ckpt):
    weights = dict(tiny_ckpt["weights"]) | {"enc_blocks.2.mlp.fc1.bias": torch.zeros(255)}
    with pytest.raises(CheckpointError, match="enc_blocks.2.mlp.fc1.bias \\(255,\\) in the file, \\(256,\\) expected"):
        Pow3R.from_checkpoint(_save(tmp_path, tiny_ckpt | {"weights": weights}))


def test_definition_and_weights_must_agree(tmp_path, tiny_ckpt):
    for change, rule in (
        (("enc_depth=4", "enc_depth=5"), "disagree on enc_depth: definition 5, weights 4"),
        (("inject[0]_cls", "inject[0]"), "disagree on cls_token"),
        (("inject[0]_cls", "inject[0,0.5]_cls"), "disagree on enc_inject_blocks"),
        (("+pts3d2+conf2", ""), "disagree on head2_channels: definition 4, weights 8"),
        (("dec_embed_dim=48", "dec_embed_dim=96"), "disagree on dec_embed_dim"),
    ):
        definition = tiny_ckpt["definition"].replace(*change)
        with pytest.raises(CheckpointError, match=rule):
            Pow3R.from_checkpoint(_save(tmp_path, tiny_ckpt | {"definition": definition}))


def test_definition_may_omit_what_the_weights_show(tmp_path, tiny_ckpt):
    definition = "Pow3R(enc_num_heads=4, dec_num_heads=4)"
    model = Pow3R.from_checkpoint(_save(tmp_path, tiny_ckpt | {"definition": definition}))
    assert (model.config.enc_depth, model.config.dec_embed_dim, model.config.cls_token) == (4, 48, True)
    assert model.config.enc_inject_blocks == (0,) and model.config.dec_inject_blocks == (0,)


def test_training_layout_fallback(tmp_path, tiny_ckpt):
    import argparse

    weights = {k.replace("downstream_head", "_downstream_head"): v for k, v in tiny_ckpt["weights"].items()}
    path = _save(tmp_path, {"args": argparse.Namespace(model=tiny_ckpt["definition"]), "model": weights})
    model = Pow3R.from_checkpoint(path)
    torch.testing.assert_close(model.downstream_head2.proj.bias, tiny_ckpt["weights"]["downstream_head2.proj.bias"])


# ------------------------------------------------------------------------------------------------
# Bad network inputs


@pytest.fixture(scope="module")
def tiny_model():
    return Pow3R.from_definition(TINY_DEF)


def _view(h=32, w=48, b=1, **extra):
    return {"img": torch.zeros(b, 3, h, w), "true_shape": torch.tensor([[h, w]] * b)} | extra


@pytest.mark.parametrize(
    "view1, view2, rule",
    [
        (_view(30, 48), _view(30, 48), "multiples of 16, got H×W = 30×48"),
        (_view(32, 48), _view(48, 32), "same batch and image size: view1 is 1×32×48, view2 is 1×48×32"),
        (_view(b=2), _view(b=1), "same batch and image size"),
        (_view(known_depth=torch.zeros(1, 1, 32, 48)), _view(), "known_depth'\\] must be \\(1, 2, 32, 48\\)"),
        (_view(), _view(known_rays=torch.zeros(1, 3, 48, 32)), "view2\\['known_rays'\\] must be"),
        (_view(known_pose=torch.eye(4)), _view(), "known_pose'\\] must be \\(1, 4, 4\\)"),
        (_view() | {"true_shape": torch.tensor([[48, 32]])}, _view(), "looks transposed"),
        ({"img": torch.zeros(1, 3, 32, 48, dtype=torch.uint8)}, _view(), "must be a float tensor"),
        ({"image": torch.zeros(1, 3, 32, 48)}, _view(), "view1 must be a dict with an 'img'"),
    ],
)
def test_bad_network_inputs(tiny_model, view1, view2, rule):
    with pytest.raises(NetworkInputError, match=rule) as e:
        tiny_model(view1, view2)
    assert isinstance(e.value, Pow3rmapError)


def test_from_definition_runs_and_priors_are_optional_per_view(tiny_model):
    with torch.no_grad():
        p1, p2 = tiny_model(_view(known_depth=torch.zeros(1, 2, 32, 48)), _view(known_pose=torch.eye(4)[None]))
    assert p1["pts3d"].shape == (1, 32, 48, 3) and p2["pts3d2"].shape == (1, 32, 48, 3)
    assert torch.isfinite(p2["pts3d_in_other_view"]).all()


def test_backward_works_with_autograd_on(tiny_model):
    """The inference-only in-place shortcuts (residuals, GELU) must switch off under autograd."""
    model = Pow3R(tiny_model.config)
    model.load_state_dict(tiny_model.state_dict())
    p1, p2 = model(_view(known_rays=torch.rand(1, 3, 32, 48)), _view(known_pose=torch.eye(4)[None]))
    (p1["pts3d"].sum() + p2["conf2"].log().sum()).backward()
    assert model.cls_token1.grad is not None and torch.isfinite(model.enc_blocks[0].rays_embed.fc1.weight.grad).all()
