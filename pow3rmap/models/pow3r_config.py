"""Pow3R configuration: parsing the checkpoint's ``definition`` string, reading the structure off
the state_dict, and cross-checking the two.

The official checkpoint carries a Python constructor call, e.g.
``Pow3R(mode='inject[0]_cls', head_type='linear_pts3d+conf;linear_pts3d+conf+pts3d2+conf2', ...)``.
It is parsed with `ast` and never evaluated: only a call of the name ``Pow3R`` with literal keyword
arguments from a known list is accepted.
"""

from __future__ import annotations

import ast
import re
from dataclasses import dataclass, fields, replace
from pathlib import Path

import torch

from ..errors import Pow3rmapError


class CheckpointError(Pow3rmapError):
    """A Pow3R checkpoint or definition that cannot be used: missing, unreadable, wrong layout,
    unsafe or unknown definition, or weights that do not fit the configuration."""


class NetworkInputError(Pow3rmapError):
    """Inputs of the Pow3R network that break its rules (image size, view shapes, prior shapes)."""


# The presumed definition string of Pow3R_ViTLarge_BaseDecoder_512_linear.pth (docs/network.md §Checkpoint: inferred,
# the file itself could not be read). Used for benchmarks and structure tests, never for loading.
RELEASE_DEFINITION = (
    "Pow3R(mode='inject[0]_cls', patch_embed_cls='ManyAR_PatchEmbed', img_size=(512, 512), "
    "head_type='linear_pts3d+conf;linear_pts3d+conf+pts3d2+conf2', pos_embed='RoPE100', "
    "enc_embed_dim=1024, enc_depth=24, enc_num_heads=16, dec_embed_dim=768, dec_depth=12, dec_num_heads=12)"
)

# Channels of each output tag of a linear head.
_TAG_CHANNELS = {"pts3d": 3, "conf": 1, "pts3d2": 3, "conf2": 1}
_HEAD1_TAGS = ("pts3d", "conf")
_HEAD2_TAGS = (("pts3d", "conf"), ("pts3d", "conf", "pts3d2", "conf2"))
_PATCH_EMBED_CLASSES = ("ManyAR_PatchEmbed", "PatchEmbedDust3R")


@dataclass(frozen=True)
class Pow3RConfig:
    """Everything that shapes the network. Defaults are the release 512-linear configuration.

    ``inject_fractions`` are upstream's layer fractions: encoder block i is an injection block iff
    i / enc_depth equals one of them exactly (same for the decoders with dec_depth).
    """

    enc_embed_dim: int = 1024
    enc_depth: int = 24
    enc_num_heads: int = 16
    dec_embed_dim: int = 768
    dec_depth: int = 12
    dec_num_heads: int = 12
    patch_size: int = 16
    mlp_ratio: float = 4.0
    norm_im2_in_dec: bool = True
    rope_base: float = 100.0
    cls_token: bool = True
    inject_fractions: tuple[float, ...] = (0.0,)
    head1: tuple[str, ...] = _HEAD1_TAGS
    head2: tuple[str, ...] = _HEAD2_TAGS[1]

    @property
    def enc_inject_blocks(self) -> tuple[int, ...]:
        return _blocks_at(self.inject_fractions, self.enc_depth, "encoder")

    @property
    def dec_inject_blocks(self) -> tuple[int, ...]:
        return _blocks_at(self.inject_fractions, self.dec_depth, "decoder")

    @property
    def head1_channels(self) -> int:
        return sum(_TAG_CHANNELS[t] for t in self.head1)

    @property
    def head2_channels(self) -> int:
        return sum(_TAG_CHANNELS[t] for t in self.head2)

    def validate(self, source: str | Path | None = None) -> "Pow3RConfig":
        """Raise CheckpointError if the numbers cannot make a network; returns self."""
        for name in ("enc_embed_dim", "enc_depth", "enc_num_heads", "dec_embed_dim", "dec_depth", "dec_num_heads"):
            if getattr(self, name) < 1:
                raise CheckpointError(f"{name}={getattr(self, name)} must be a positive integer", source)
        for width, heads, which in (
            (self.enc_embed_dim, self.enc_num_heads, "enc"),
            (self.dec_embed_dim, self.dec_num_heads, "dec"),
        ):
            if width % heads or (width // heads) % 4:
                raise CheckpointError(
                    f"{which}_embed_dim={width} with {which}_num_heads={heads}: the head size must be an integer "
                    "divisible by 4 (RoPE2D rotates two halves of two blocks)",
                    source,
                )
        if self.patch_size < 1:
            raise CheckpointError(f"patch_size={self.patch_size} must be a positive integer", source)
        try:
            self.enc_inject_blocks, self.dec_inject_blocks
        except ValueError as e:
            raise CheckpointError(str(e), source) from None
        return self


def _blocks_at(fractions: tuple[float, ...], depth: int, where: str) -> tuple[int, ...]:
    blocks = []
    for f in fractions:
        hit = [i for i in range(depth) if i / depth == f]
        if len(hit) != 1:
            raise ValueError(f"mode inject fraction {f} does not fall on a {where} block (depth {depth})")
        blocks.append(hit[0])
    return tuple(sorted(set(blocks)))


# ------------------------------------------------------------------------------------------------
# The definition string


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _is_img_size(v) -> bool:
    return _is_int(v) or (isinstance(v, tuple) and len(v) == 2 and all(_is_int(x) for x in v))


# Accepted constructor arguments and the type rule of their literal value. Arguments marked as
# informational change no key or shape and nothing in our true-orientation computation.
_ARG_RULES = {
    "mode": (lambda v: isinstance(v, str), "a string such as 'inject[0]_cls'"),
    "head_type": (lambda v: isinstance(v, str), "a string such as 'linear_pts3d+conf;linear_pts3d+conf+pts3d2+conf2'"),
    "pos_embed": (lambda v: isinstance(v, str), "a string such as 'RoPE100'"),
    "patch_embed_cls": (lambda v: v in _PATCH_EMBED_CLASSES, f"one of {_PATCH_EMBED_CLASSES}"),
    "img_size": (_is_img_size, "an int or a pair of ints"),  # informational: RoPE has no table
    "enc_embed_dim": (_is_int, "an int"),
    "enc_depth": (_is_int, "an int"),
    "enc_num_heads": (_is_int, "an int"),
    "dec_embed_dim": (_is_int, "an int"),
    "dec_depth": (_is_int, "an int"),
    "dec_num_heads": (_is_int, "an int"),
    "patch_size": (_is_int, "an int"),
    "mlp_ratio": (_is_number, "a number"),
    "norm_im2_in_dec": (lambda v: isinstance(v, bool), "True or False"),
    "landscape_only": (lambda v: isinstance(v, bool), "True or False"),  # informational (docs/network.md §Orientation)
    "freeze": (lambda v: isinstance(v, str), "a string"),  # training only
    "mask_ratio": (_is_number, "a number"),  # pretraining only
}


def parse_definition(definition: str, source: str | Path | None = None) -> dict:
    """Parse ``"Pow3R(k=literal, ...)"`` into its keyword arguments, without evaluating anything.

    Raises:
        CheckpointError: not a string, not a single call of ``Pow3R``, positional or ``**`` arguments,
            a value that is not a literal, an unknown argument, or a value of the wrong type.
    """
    if not isinstance(definition, str):
        raise CheckpointError(f"the definition must be a string, got {type(definition).__name__}", source)
    rule = "the definition must be a single call Pow3R(name=literal, ...)"
    try:
        tree = ast.parse(definition.strip(), mode="eval")
    except SyntaxError as e:
        raise CheckpointError(f"{rule}; it is not valid Python ({e.msg}): {definition[:120]!r}", source) from None
    call = tree.body
    if not (isinstance(call, ast.Call) and isinstance(call.func, ast.Name) and call.func.id == "Pow3R"):
        raise CheckpointError(f"{rule}; got {definition[:120]!r}", source)
    if call.args:
        raise CheckpointError(f"{rule}; positional arguments are not accepted: {definition[:120]!r}", source)
    kwargs: dict = {}
    for kw in call.keywords:
        if kw.arg is None:
            raise CheckpointError(f"{rule}; '**' arguments are not accepted", source)
        try:
            kwargs[kw.arg] = ast.literal_eval(kw.value)
        except (ValueError, TypeError, SyntaxError, MemoryError, RecursionError):
            value = ast.unparse(kw.value)[:80]
            raise CheckpointError(f"{rule}; argument {kw.arg} is not a literal: {value}", source) from None
    unknown = sorted(set(kwargs) - set(_ARG_RULES))
    if unknown:
        raise CheckpointError(
            f"unknown Pow3R argument(s) {', '.join(unknown)} in the definition; known: {', '.join(sorted(_ARG_RULES))}",
            source,
        )
    for name, value in kwargs.items():
        ok, expected = _ARG_RULES[name]
        if not ok(value):
            raise CheckpointError(f"definition argument {name}={value!r} must be {expected}", source)
    return kwargs


def _parse_mode(mode: str, source) -> tuple[tuple[float, ...], bool]:
    """'inject[0,0.5]_cls' -> ((0.0, 0.5), True)."""
    m = re.fullmatch(r"inject\[([^\]]*)\]((?:_[A-Za-z0-9]+)*)", mode)
    if m is None:
        raise CheckpointError(
            f"mode={mode!r} is not supported: only 'inject[f, ...]' with an optional '_cls' suffix is implemented "
            "(the 'embed' mode fails upstream too)",
            source,
        )
    try:
        fractions = ast.literal_eval(f"[{m.group(1)}]")
    except (ValueError, SyntaxError):
        fractions = None
    if not fractions or not all(_is_number(f) for f in fractions):
        raise CheckpointError(f"mode={mode!r}: the inject list must hold layer fractions, e.g. inject[0]", source)
    flags = [f for f in m.group(2).split("_") if f]
    for flag in flags:
        if flag == "ln":
            raise CheckpointError(f"mode={mode!r}: the '_ln' variant (extra LayerNorms) is not supported", source)
        if flag != "cls":
            raise CheckpointError(f"mode={mode!r}: unknown mode flag '_{flag}'", source)
    return tuple(float(f) for f in fractions), "cls" in flags


def _parse_head_type(head_type: str, source) -> tuple[tuple[str, ...], tuple[str, ...]]:
    parts = head_type.split(";")
    rule = (
        "head_type must be 'linear_<tags>;linear_<tags>' with tags pts3d+conf (head 1) and "
        "pts3d+conf[+pts3d2+conf2] (head 2)"
    )
    if len(parts) != 2 or not all(p.startswith("linear_") for p in parts):
        raise CheckpointError(f"{rule}; got {head_type!r} (only linear heads are implemented)", source)
    head1, head2 = (tuple(p[len("linear_") :].split("+")) for p in parts)
    if head1 != _HEAD1_TAGS or head2 not in _HEAD2_TAGS:
        raise CheckpointError(f"{rule}; got {head_type!r}", source)
    return head1, head2


def _parse_pos_embed(pos_embed: str, source) -> float:
    m = re.fullmatch(r"RoPE(\d+(?:\.\d*)?)", pos_embed)
    if m is None:
        raise CheckpointError(f"pos_embed={pos_embed!r} is not supported (only RoPE<base>, e.g. 'RoPE100')", source)
    return float(m.group(1))


_DIRECT_FIELDS = (
    "enc_embed_dim",
    "enc_depth",
    "enc_num_heads",
    "dec_embed_dim",
    "dec_depth",
    "dec_num_heads",
    "patch_size",
    "mlp_ratio",
    "norm_im2_in_dec",
)


def config_overrides(kwargs: dict, source=None) -> dict:
    """Map parsed constructor arguments onto `Pow3RConfig` field values (only those given)."""
    out = {k: kwargs[k] for k in _DIRECT_FIELDS if k in kwargs}
    if "mlp_ratio" in out:
        out["mlp_ratio"] = float(out["mlp_ratio"])
    if "mode" in kwargs:
        out["inject_fractions"], out["cls_token"] = _parse_mode(kwargs["mode"], source)
    if "head_type" in kwargs:
        out["head1"], out["head2"] = _parse_head_type(kwargs["head_type"], source)
    if "pos_embed" in kwargs:
        out["rope_base"] = _parse_pos_embed(kwargs["pos_embed"], source)
    return out


def config_from_definition(definition: str, source=None) -> Pow3RConfig:
    """The configuration a definition string describes; arguments it omits take release defaults."""
    return replace(Pow3RConfig(), **config_overrides(parse_definition(definition, source), source)).validate(source)


# ------------------------------------------------------------------------------------------------
# The state_dict


def _block_indices(keys, prefix: str, sub: str = "") -> set[int]:
    pat = re.compile(rf"{re.escape(prefix)}\.(\d+)\.{re.escape(sub)}")
    return {int(m.group(1)) for k in keys if (m := pat.match(k))}


def facts_from_weights(weights: dict, source=None) -> dict:
    """What the state_dict's keys and shapes say about the configuration (only what it shows).

    Keys of the result are `Pow3RConfig` field names, plus ``enc_inject_blocks``,
    ``dec_inject_blocks``, ``head1_channels`` and ``head2_channels``.
    """
    keys = list(weights)
    ln_keys = [k for k in keys if k.split(".")[0] in ("patch_ln", "dec1_pre_ln", "dec2_pre_ln")]
    if ln_keys:
        raise CheckpointError(
            f"the weights hold '_ln' mode tensors ({', '.join(ln_keys[:3])}); that variant is not supported", source
        )

    def shape(key):
        t = weights.get(key)
        return tuple(t.shape) if isinstance(t, torch.Tensor) else None

    facts: dict = {"cls_token": "cls_token1" in weights or "cls_token2" in weights}
    if (s := shape("patch_embed.proj.weight")) is not None and len(s) == 4:
        facts["enc_embed_dim"], facts["patch_size"] = s[0], s[-1]
    if (s := shape("decoder_embed.weight")) is not None and len(s) == 2:
        facts["dec_embed_dim"] = s[0]
    if (s := shape("enc_blocks.0.mlp.fc1.weight")) is not None and len(s) == 2 and s[1]:
        facts["mlp_ratio"] = s[0] / s[1]
    if enc := _block_indices(keys, "enc_blocks"):
        facts["enc_depth"] = max(enc) + 1
    if dec := _block_indices(keys, "dec_blocks"):
        facts["dec_depth"] = max(dec) + 1
    if enc:
        facts["enc_inject_blocks"] = tuple(sorted(_block_indices(keys, "enc_blocks", "rays_embed.")))
    if dec:
        facts["dec_inject_blocks"] = tuple(sorted(_block_indices(keys, "dec_blocks", "pose_embed.")))
        inject2 = tuple(sorted(_block_indices(keys, "dec_blocks2", "pose_embed.")))
        if inject2 != facts["dec_inject_blocks"]:
            raise CheckpointError(
                f"the two decoders inject the pose in different blocks: dec_blocks {facts['dec_inject_blocks']}, "
                f"dec_blocks2 {inject2}",
                source,
            )
        facts["norm_im2_in_dec"] = any(k.startswith("dec_blocks.0.norm_y.") for k in keys)
    p = facts.get("patch_size")
    for i in (1, 2):
        s = shape(f"downstream_head{i}.proj.weight")
        if p and s is not None and len(s) == 2 and s[0] % (p * p) == 0:
            facts[f"head{i}_channels"] = s[0] // (p * p)
    return facts


def config_from_checkpoint(definition: str, weights: dict, source=None) -> Pow3RConfig:
    """Configuration from the definition and the weights, which must agree.

    What the definition gives explicitly is checked against what the weights show; what it omits
    is taken from the weights (falling back to the release defaults for what neither says, i.e. the
    number of heads).

    Raises:
        CheckpointError: a disagreement, naming the field and both values.
    """
    given = config_overrides(parse_definition(definition, source), source)
    facts = facts_from_weights(weights, source)
    field_names = {f.name for f in fields(Pow3RConfig)}
    from_weights = {k: v for k, v in facts.items() if k in field_names and k not in given}
    cfg = replace(Pow3RConfig(), **{**from_weights, **given})
    if "mode" not in given and "inject_fractions" not in given and "enc_inject_blocks" in facts:
        # No mode in the definition: take the injection layers from the weights.
        depth = cfg.enc_depth
        cfg = replace(cfg, inject_fractions=tuple(i / depth for i in facts["enc_inject_blocks"]))
    cfg.validate(source)

    derived = {f: getattr(cfg, f) for f in field_names} | {
        "enc_inject_blocks": cfg.enc_inject_blocks,
        "dec_inject_blocks": cfg.dec_inject_blocks,
        "head1_channels": cfg.head1_channels,
        "head2_channels": cfg.head2_channels,
    }
    for name, seen in facts.items():
        want = derived[name]
        if seen != want:
            raise CheckpointError(
                f"the definition and the weights disagree on {name}: definition {want!r}, weights {seen!r}", source
            )
    return cfg
