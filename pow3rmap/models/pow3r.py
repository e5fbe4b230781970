"""The Pow3R two-view network (Jang et al., CVPR 2025), implemented from the paper and our own notes
(``docs/network.md``); it loads the official checkpoints unchanged.

A ViT encoder embeds each image (with optional ray and depth priors injected in some blocks), two
cross-attending decoders exchange information between the views (with an optional relative-pose
prior), and linear heads produce dense pointmaps:

    pred1, pred2 = model(view1, view2)
    pred1['pts3d']                (B, H, W, 3)  X¹¹: view 1's points, camera 1's frame
    pred1['conf']                 (B, H, W)     its confidence (> 1)
    pred2['pts3d_in_other_view']  (B, H, W, 3)  X²¹: view 2's points, camera 1's frame
    pred2['conf']                 (B, H, W)
    pred2['pts3d2']               (B, H, W, 3)  X²²: view 2's points, camera 2's frame
    pred2['conf2']                (B, H, W)

The scale is arbitrary (priors are normalised). The network runs in the images' true orientation:
a portrait image is passed as (B, 3, H, W) with H > W, and its outputs come back (B, H, W, ·).
(Upstream's ``landscape_only`` storage of transposed portrait tensors is not used.)

The official weights are under NAVER's non-commercial licence; this code contains none of theirs.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from .pow3r_blocks import DecoderBlock, EncoderBlock, LinearHead, Mlp, PatchEmbed, PriorPatchEmbed, layer_norm
from .pow3r_checkpoint import load_strict, read_checkpoint
from .pow3r_config import (
    RELEASE_DEFINITION,
    CheckpointError,
    NetworkInputError,
    Pow3RConfig,
    config_from_checkpoint,
    config_from_definition,
)
from .pow3r_priors import make_priors
from .rope import RoPE2D

__all__ = ["RELEASE_DEFINITION", "CheckpointError", "NetworkInputError", "Pow3R", "Pow3RConfig", "make_priors"]

_PRIOR_CHANNELS = {"known_rays": 3, "known_depth": 2}


class Pow3R(nn.Module):
    """Pow3R with optional intrinsics, depth and relative-pose priors. See the module docstring.

    Build it with `from_checkpoint` (official file) or `from_definition` (fresh weights).
    Parameter names equal the official state_dict keys.
    """

    def __init__(self, config: Pow3RConfig | None = None):
        super().__init__()
        cfg = (config or Pow3RConfig()).validate()
        self.config = cfg
        E, D, p = cfg.enc_embed_dim, cfg.dec_embed_dim, cfg.patch_size
        if cfg.cls_token:
            self.cls_token1 = nn.Parameter(torch.zeros(D))
            self.cls_token2 = nn.Parameter(torch.zeros(D))
        self.patch_embed = PatchEmbed(p, E)
        enc_inject, dec_inject = set(cfg.enc_inject_blocks), set(cfg.dec_inject_blocks)
        self.enc_blocks = nn.ModuleList(
            EncoderBlock(E, cfg.enc_num_heads, cfg.mlp_ratio, i in enc_inject) for i in range(cfg.enc_depth)
        )
        self.enc_norm = layer_norm(E)
        self.decoder_embed = nn.Linear(E, D)

        def decoder() -> nn.ModuleList:
            return nn.ModuleList(
                DecoderBlock(D, cfg.dec_num_heads, cfg.mlp_ratio, cfg.norm_im2_in_dec, i in dec_inject)
                for i in range(cfg.dec_depth)
            )

        self.dec_blocks = decoder()
        self.dec_norm = layer_norm(D)
        self.patch_embed_rays = PriorPatchEmbed(p, 3, E)
        self.patch_embed_depth = PriorPatchEmbed(p, 2, E)
        self.pose_embed = Mlp(12, 4 * D, D)
        self.dec_blocks2 = decoder()
        self.downstream_head1 = LinearHead(D, cfg.head1_channels, p)
        self.downstream_head2 = LinearHead(D, cfg.head2_channels, p)
        self.rope = RoPE2D(cfg.rope_base)
        self.reset_parameters()

    # --------------------------------------------------------------------------------------------
    # Construction

    @classmethod
    def from_definition(cls, definition: str, device: str | torch.device = "cpu") -> "Pow3R":
        """The network a definition string describes, with freshly initialised weights (eval mode).

        Raises:
            CheckpointError: the definition is not a literal ``Pow3R(...)`` call of known arguments.
        """
        cfg = config_from_definition(definition)
        with torch.device(device):
            model = cls(cfg)
        return model.eval()

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str | torch.device = "cpu",
                        weights_dtype: torch.dtype = torch.float32) -> "Pow3R":
        """Load an official checkpoint strictly, in eval mode, on ``device``, its weights stored in
        ``weights_dtype`` (`cast_weights`: the heads stay float32).

        The configuration comes from the file: its ``definition`` (parsed with `ast`, never
        evaluated) cross-checked against the state_dict's keys and shapes.

        Raises:
            CheckpointError: any problem with the file, naming it and the broken rule.
        """
        definition, weights = read_checkpoint(path)
        cfg = config_from_checkpoint(definition, weights, source=path)
        with torch.device("meta"):  # no random init and no second copy of 2.2 GB
            model = cls(cfg)
        load_strict(model, weights, source=path)
        # Cast before the move: a bf16 model sends half the bytes and never holds fp32 weights on the device.
        return model.cast_weights(weights_dtype).to(device).eval()

    # Submodules whose weights stay float32 whatever `cast_weights` is given: upstream runs the heads in fp32
    # with autocast off (the confidence is exp of their output), and they are 0.4 % of the weights.
    FP32_MODULES = ("downstream_head1", "downstream_head2")

    @torch.no_grad()
    def cast_weights(self, dtype: torch.dtype) -> "Pow3R":
        """Store every parameter in ``dtype`` except those of `FP32_MODULES`, which stay float32; returns self.

        With reduced weights the encoder and decoders compute in ``dtype`` (`encode` feeds its inputs in the
        weights' dtype), under autocast or not; the heads promote their input to float32. Casting back up does
        not restore the bits a cast down dropped.
        """
        if not dtype.is_floating_point:
            raise ValueError(f"weights must be floating point, got {dtype}")
        for name, param in self.named_parameters():
            target = torch.float32 if name.split(".", 1)[0] in self.FP32_MODULES else dtype
            if param.dtype != target:
                param.data = param.data.to(target)
        return self

    def compile_network(self, **options) -> "Pow3R":
        """`torch.compile` the encoder and the decoders of this instance (the tensor work of `encode` and
        `decode`, which `forward` and the SLAM predictor call); returns self. The heads stay eager: fp32, one
        GEMM each.

        Shapes are static (``dynamic=False``): each image size and batch compiles once, into kernels
        specialised for it (a SLAM run feeds one size). ``options`` go to `torch.compile` (``mode``,
        ``backend``, …). The first call of each compiles, which needs a C++ compiler on the CPU and Triton
        on CUDA. Calling it again changes nothing.
        """
        if "_encoder" not in self.__dict__:  # compiled wrappers live on the instance, shadowing the methods
            options = {"dynamic": False, **options}
            self._encoder = torch.compile(self._encoder, **options)
            self._decoders = torch.compile(self._decoders, **options)
        return self

    @property
    def compiled(self) -> bool:
        """Whether `compile_network` was applied to this instance."""
        return "_encoder" in self.__dict__

    @torch.no_grad()
    def reset_parameters(self) -> None:
        """Fresh weights: Xavier-uniform matrices (the patch kernel as a matrix), zero biases,
        unit LayerNorms, zero CLS tokens (the upstream scheme)."""
        for m in self.modules():
            if isinstance(m, (nn.Linear, nn.Conv2d)):
                nn.init.xavier_uniform_(m.weight.view(m.weight.shape[0], -1))
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.LayerNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        if self.config.cls_token:
            nn.init.zeros_(self.cls_token1)
            nn.init.zeros_(self.cls_token2)

    # --------------------------------------------------------------------------------------------
    # Forward

    def forward(self, view1: Mapping, view2: Mapping):
        """Two views -> (pred1, pred2); see the module docstring for the keys.

        Args:
            view1, view2: dicts with ``img`` (B, 3, H, W) in [-1, 1] (H, W multiples of the patch
                size, equal for both views), optional ``true_shape`` (B, 2) = (H, W), and the
                optional priors ``known_rays`` (B, 3, H, W), ``known_depth`` (B, 2, H, W),
                ``known_pose`` (B, 4, 4) (see `make_priors`). Other keys are ignored.
        Raises:
            NetworkInputError: inputs that break these rules.
        """
        grid = self._check_views(view1, view2)
        feat1, feat2 = self._encode_views(view1, view2)
        dec1, dec2 = self.decode(feat1, feat2, grid, view1.get("known_pose"), view2.get("known_pose"))
        return self.heads(dec1, dec2, grid)

    def encode(self, img, rays=None, depth=None) -> torch.Tensor:
        """Encoder of one image batch: (B, 3, H, W) [+ rays (B, 3, H, W), depth (B, 2, H, W)] -> (B, N, E).

        Depends on nothing but that view, so a SLAM keyframe can be encoded once and reused.
        """
        h, w = img.shape[-2] // self.config.patch_size, img.shape[-1] // self.config.patch_size
        rope = self._rope(h, w, self.config.enc_embed_dim // self.config.enc_num_heads, img.device)
        return self._encoder(img, rays, depth, rope)

    def decode(self, feat1, feat2, grid: tuple[int, int], pose1=None, pose2=None):
        """Both decoders: encoder tokens (B, N, E) ×2 [+ poses (B, 4, 4)] -> final tokens (B, N, D) ×2.

        The outputs are after ``dec_norm``, with the CLS tokens removed (what the heads receive).
        """
        rope = self._rope(*grid, self.config.dec_embed_dim // self.config.dec_num_heads, feat1.device)
        if feat2 is feat1 and self.compiled:
            # The single-view pass F(I, I) gives one tensor twice; compiled code specialises on such aliasing
            # and would compile a second graph for the distinct tokens of every other pass.
            feat2 = feat2.clone()
        return self._decoders(feat1, feat2, rope, pose1, pose2)

    # The tensor work of `encode` and `decode`, which `compile_network` compiles. The RoPE tables are looked up
    # (and cached) outside: a compiled function that fills a Python cache is recompiled once the cache changes.

    def _encoder(self, img, rays, depth, rope) -> torch.Tensor:
        dtype = self.patch_embed.proj.weight.dtype
        x = self.patch_embed(img.to(dtype))
        rays_tok = None if rays is None else self.patch_embed_rays(rays.to(dtype))
        depth_tok = None if depth is None else self.patch_embed_depth(depth.to(dtype))
        for block in self.enc_blocks:
            x = block(x, rope, rays_tok, depth_tok)
        return self.enc_norm(x)

    def _decoders(self, feat1, feat2, rope, pose1, pose2):
        cfg = self.config
        f1, f2 = self.decoder_embed(feat1), self.decoder_embed(feat2)
        p1, p2 = self._pose_token(pose1), self._pose_token(pose2)
        if cfg.cls_token:
            B = f1.shape[0]
            f1 = torch.cat([self.cls_token1.to(f1.dtype).expand(B, 1, -1), f1], dim=1)
            f2 = torch.cat([self.cls_token2.to(f2.dtype).expand(B, 1, -1), f2], dim=1)
        for block1, block2 in zip(self.dec_blocks, self.dec_blocks2):
            # Both streams advance from the previous outputs of both (parallel update).
            f1, f2 = block1(f1, f2, rope, rope, cfg.cls_token, p1), block2(f2, f1, rope, rope, cfg.cls_token, p2)
        if cfg.cls_token:
            f1, f2 = f1[:, 1:], f2[:, 1:]
        return self.dec_norm(f1), self.dec_norm(f2)

    def heads(self, dec1, dec2, grid: tuple[int, int]):
        """Final decoder tokens (B, N, D) ×2 -> (pred1, pred2) dicts of fp32 maps."""
        pred1 = _split_outputs(self.downstream_head1(dec1, grid), self.config.head1)
        pred2 = _split_outputs(self.downstream_head2(dec2, grid), self.config.head2)
        pred2["pts3d_in_other_view"] = pred2.pop("pts3d")  # X²¹, listed last as upstream does
        return pred1, pred2

    # --------------------------------------------------------------------------------------------
    # Helpers

    def _encode_views(self, view1, view2):
        priors1 = [view1.get(k) for k in ("known_rays", "known_depth")]
        priors2 = [view2.get(k) for k in ("known_rays", "known_depth")]
        if [p is None for p in priors1] == [p is None for p in priors2]:
            # Same priors present: one encoder pass over both images (bigger GEMMs, fewer launches).
            B = view1["img"].shape[0]
            cat = [None if a is None else torch.cat([a, b]) for a, b in zip(priors1, priors2)]
            feats = self.encode(torch.cat([view1["img"], view2["img"]]), *cat)
            return feats[:B], feats[B:]
        return self.encode(view1["img"], *priors1), self.encode(view2["img"], *priors2)

    def _pose_token(self, pose):
        """(B, 4, 4) -> (B, 1, D): the shared pose MLP on the top 3 rows, row-major [r00 r01 r02 t0 …]."""
        if pose is None:
            return None
        vec12 = pose[:, :3, :].reshape(pose.shape[0], 1, 12)
        return self.pose_embed(vec12.to(self.pose_embed.fc1.weight.dtype))

    def _rope(self, h: int, w: int, head_dim: int, device):
        # The tables must be in the dtype q and k will have: the autocast dtype when autocast is on.
        if torch.is_autocast_enabled(device.type):
            dtype = torch.get_autocast_dtype(device.type)
        else:
            dtype = self.patch_embed.proj.weight.dtype
        return self.rope.tables(h, w, head_dim, device, dtype)

    def _check_views(self, view1, view2) -> tuple[int, int]:
        """Validate both views; return the token grid (h, w)."""
        p = self.config.patch_size
        param = self.patch_embed.proj.weight
        shapes = []
        for name, view in (("view1", view1), ("view2", view2)):
            if not isinstance(view, Mapping) or "img" not in view:
                raise NetworkInputError(f"{name} must be a dict with an 'img' tensor")
            img = view["img"]
            if not isinstance(img, torch.Tensor) or img.ndim != 4 or img.shape[1] != 3 or not img.is_floating_point():
                what = tuple(img.shape) if isinstance(img, torch.Tensor) else type(img).__name__
                raise NetworkInputError(f"{name}['img'] must be a float tensor (B, 3, H, W), got {what}")
            if img.device != param.device and param.device.type != "meta":
                raise NetworkInputError(f"{name}['img'] is on {img.device} but the model is on {param.device}")
            B, _, H, W = img.shape
            if H % p or W % p or H == 0 or W == 0:
                raise NetworkInputError(f"{name}: image sides must be positive multiples of {p}, got H×W = {H}×{W}")
            for key, channels in _PRIOR_CHANNELS.items():
                t = view.get(key)
                if t is not None and (not isinstance(t, torch.Tensor) or tuple(t.shape) != (B, channels, H, W)):
                    got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
                    raise NetworkInputError(f"{name}['{key}'] must be ({B}, {channels}, {H}, {W}), got {got}")
            pose = view.get("known_pose")
            if pose is not None and (not isinstance(pose, torch.Tensor) or tuple(pose.shape) != (B, 4, 4)):
                got = tuple(pose.shape) if isinstance(pose, torch.Tensor) else type(pose).__name__
                raise NetworkInputError(f"{name}['known_pose'] must be ({B}, 4, 4), got {got}")
            _check_true_shape(name, view.get("true_shape"), B, H, W)
            shapes.append((B, H, W))
        if shapes[0] != shapes[1]:
            (b1, h1, w1), (b2, h2, w2) = shapes
            raise NetworkInputError(
                "both views must have the same batch and image size: "
                f"view1 is {b1}×{h1}×{w1}, view2 is {b2}×{h2}×{w2}"
            )
        return shapes[0][1] // p, shapes[0][2] // p


def _check_true_shape(name: str, true_shape, B: int, H: int, W: int) -> None:
    if true_shape is None:
        return
    rows = true_shape.tolist() if hasattr(true_shape, "tolist") else list(true_shape)
    rows = [list(map(int, r)) for r in rows] if rows and isinstance(rows[0], (list, tuple)) else [list(map(int, rows))]
    if len(rows) not in (1, B) or any(r != [H, W] for r in rows):
        hint = ""
        if any(r == [W, H] for r in rows) and H != W:
            hint = (
                " (it looks transposed: pass portrait images in their true orientation, (B, 3, H, W) with H > W, "
                "not upstream's landscape storage)"
            )
        raise NetworkInputError(f"{name}['true_shape'] must be (H, W) = ({H}, {W}) for every image, got {rows}{hint}")


def _split_outputs(maps: torch.Tensor, tags: tuple[str, ...]) -> dict[str, torch.Tensor]:
    """(B, H, W, C) head output -> {tag: map}; points stay raw, confidences are 1 + exp(x)."""
    out, c = {}, 0
    for tag in tags:
        if tag.startswith("conf"):
            out[tag] = 1.0 + maps[..., c].exp()
            c += 1
        else:
            out[tag] = maps[..., c : c + 3]
            c += 3
    return out
