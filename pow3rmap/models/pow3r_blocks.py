"""Building blocks of the Pow3R network: attention with RoPE2D (and the CLS rule), MLPs, encoder and
decoder blocks, patch embedders and the linear heads.

Module and attribute names follow the official state_dict keys (docs/network.md §State dict), so checkpoints load
without remapping. Token tensors are token-major: (B, L, C) for features and (B, L, heads, Dh) for
head vectors, where L = N (+1 with a CLS token) and N = h·w patch tokens.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..device import tf32_matmuls
from .rope import RoPE2D

LN_EPS = 1e-6

# Extra head dimensions appended in CLS attention (see `rope_attention`). One is needed; the rest
# keep the head size a multiple of 8 (CUDA flash/efficient kernels need it; on CPU it costs nothing).
_CLS_PAD = 8


def layer_norm(dim: int) -> nn.LayerNorm:
    return nn.LayerNorm(dim, eps=LN_EPS)


def _sdpa(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float) -> torch.Tensor:
    """SDPA on token-major tensors: (B, Lq, H, D), (B, Lk, H, D), (B, Lk, H, Dv) -> (B, Lq, H, Dv)."""
    out = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2), scale=scale)
    return out.transpose(1, 2)


def rope_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    rope_q: tuple[torch.Tensor, torch.Tensor],
    rope_k: tuple[torch.Tensor, torch.Tensor],
    has_cls: bool,
) -> torch.Tensor:
    """softmax(q·kᵀ/√Dh)·v with RoPE2D on q and k and the CLS rule of docs/network.md §Attention with a CLS token.

    Args:
        q: (B, Lq, H, Dh); k, v: (B, Lk, H, Dh). With ``has_cls`` token 0 of q and of k is a CLS
            token and the rope tables cover tokens 1.. only.
        rope_q, rope_k: (cos, sin) tables of q's and k's patch grids, each (N, 1, Dh).
    Returns:
        (B, Lq, H, Dh).

    CLS rule: a logit is computed from rotated q and k only when neither token is CLS; every logit
    that involves a CLS token uses the un-rotated vectors. The softmax runs over all keys. This is
    reproduced exactly, without materialising the logits:
      * patch queries use an augmented head vector q̃ = [R·q, q·k_cls, 0…] against
        k̃ = [R·k, 0, 0…] for patch keys and k̃ = [0, 1, 0…] for the CLS key, so the CLS column of the
        logits is the un-rotated q·k_cls while everything else is R·q·R·k (one extra dimension,
        padded to a multiple of 8; v is zero-padded alike because fused kernels need equal sizes);
      * the CLS query is an ordinary un-rotated one-row attention over all keys.
    """
    scale = q.shape[-1] ** -0.5
    if not has_cls:
        return _sdpa(RoPE2D.rotate(q, *rope_q), RoPE2D.rotate(k, *rope_k), v, scale)

    B, Lk, H, D = k.shape
    Nq = q.shape[1] - 1
    q_cls, q_patch = q[:, :1], q[:, 1:]

    # Augmented buffers are filled in place: no zero-filled copies of whole tensors, no concatenation.
    q_aug = q.new_empty(B, Nq, H, D + _CLS_PAD)
    RoPE2D.rotate(q_patch, *rope_q, out=q_aug[..., :D])
    q_aug[..., D : D + 1] = (q_patch * k[:, :1]).sum(-1, keepdim=True)  # un-rotated q·k_cls (no out=: autocast)
    q_aug[..., D + 1 :] = 0
    k_aug = k.new_empty(B, Lk, H, D + _CLS_PAD)
    RoPE2D.rotate(k[:, 1:], *rope_k, out=k_aug[:, 1:, :, :D])
    k_aug[:, 1:, :, D:] = 0
    k_aug[:, 0] = 0
    k_aug[:, 0, :, D] = 1.0
    v_aug = v.new_empty(B, Lk, H, D + _CLS_PAD)
    v_aug[..., :D] = v
    v_aug[..., D:] = 0

    out = q.new_empty(B, Nq + 1, H, D)
    out[:, 1:] = _sdpa(q_aug, k_aug, v_aug, scale)[..., :D]
    out[:, :1] = _sdpa(q_cls, k, v, scale)  # the CLS query: nothing rotated
    return out


def add_into(fresh: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
    """fresh + other, written into ``fresh`` when autograd is off.

    ``fresh`` must be a tensor this block just computed (never the block's input, which the caller
    may still read: the two decoder streams read each other's previous tokens). Reusing its memory
    avoids one allocation per residual, and the faulting-in of its fresh pages, which costs noticeable
    time per residual at 512×384. With autograd on, or with mixed dtypes (where the sum
    would be promoted), it is an ordinary out-of-place add.
    """
    if torch.is_grad_enabled() or fresh.dtype != other.dtype:
        return fresh + other
    return fresh.add_(other)


class Mlp(nn.Module):
    """fc1 -> exact (erf) GELU -> fc2. (B, L, in) -> (B, L, out)."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        hidden = self.fc1(x)
        # In place when autograd is off: the 4×-wide hidden layer is the largest activation, and a
        # second copy of it makes glibc trim and re-fault ~1 GB of pages per pass.
        hidden = F.gelu(hidden) if torch.is_grad_enabled() else torch.ops.aten.gelu_(hidden)
        return self.fc2(hidden)


class SelfAttention(nn.Module):
    """Multi-head self-attention with a fused ``qkv`` projection. (B, L, C) -> (B, L, C)."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"width {dim} is not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, rope, has_cls: bool) -> torch.Tensor:
        B, L, C = x.shape
        q, k, v = self.qkv(x).unflatten(-1, (3, self.num_heads, C // self.num_heads)).unbind(2)
        out = rope_attention(q, k, v, rope, rope, has_cls)
        return self.proj(out.reshape(B, L, C))


class CrossAttention(nn.Module):
    """Multi-head attention of x's tokens over the memory y. (B, Lx, C), (B, Ly, C) -> (B, Lx, C)."""

    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"width {dim} is not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.projq = nn.Linear(dim, dim)
        self.projk = nn.Linear(dim, dim)
        self.projv = nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, y: torch.Tensor, rope_x, rope_y, has_cls: bool) -> torch.Tensor:
        B, Lx, C = x.shape
        heads = (self.num_heads, C // self.num_heads)
        q = self.projq(x).unflatten(-1, heads)
        k = self.projk(y).unflatten(-1, heads)
        v = self.projv(y).unflatten(-1, heads)
        out = rope_attention(q, k, v, rope_x, rope_y, has_cls)
        return self.proj(out.reshape(B, Lx, C))


class EncoderBlock(nn.Module):
    """Pre-norm ViT block; injection blocks add the rays/depth prior tokens after the attention.

    forward: x (B, N, E), rays/depth (B, N, E) or None -> (B, N, E).
    """

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, inject: bool):
        super().__init__()
        self.norm1 = layer_norm(dim)
        self.attn = SelfAttention(dim, num_heads)
        self.norm2 = layer_norm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dim)
        self.inject = inject
        if inject:
            self.rays_embed = Mlp(dim, dim, dim)
            self.depth_embed = Mlp(dim, dim, dim)

    def forward(self, x, rope, rays: torch.Tensor | None = None, depth: torch.Tensor | None = None):
        x = add_into(self.attn(self.norm1(x), rope, has_cls=False), x)
        if self.inject:
            if rays is not None:
                x = add_into(x, self.rays_embed(rays))
            if depth is not None:
                x = add_into(x, self.depth_embed(depth))
        return add_into(x, self.mlp(self.norm2(x)))


class DecoderBlock(nn.Module):
    """Pre-norm decoder block: self-attention, cross-attention to the other view, (pose injection), MLP.

    forward: x (B, Lx, D) this view, y (B, Ly, D) the other view's previous tokens,
    pose (B, 1, D) or None -> (B, Lx, D). With a CLS token the pose term goes to token 0 only,
    otherwise it is broadcast to every token.
    """

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, norm_mem: bool, inject: bool):
        super().__init__()
        self.norm1 = layer_norm(dim)
        self.attn = SelfAttention(dim, num_heads)
        self.cross_attn = CrossAttention(dim, num_heads)
        self.norm2 = layer_norm(dim)
        self.norm3 = layer_norm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio), dim)
        self.norm_y = layer_norm(dim) if norm_mem else nn.Identity()
        self.inject = inject
        if inject:
            self.pose_embed = Mlp(dim, dim, dim)

    def forward(self, x, y, rope_x, rope_y, has_cls: bool, pose: torch.Tensor | None = None):
        x = add_into(self.attn(self.norm1(x), rope_x, has_cls), x)  # x (the input) is left untouched
        x = add_into(x, self.cross_attn(self.norm2(x), self.norm_y(y), rope_x, rope_y, has_cls))
        if self.inject and pose is not None:
            p = self.pose_embed(pose)  # (B, 1, D)
            x = torch.cat([x[:, :1] + p, x[:, 1:]], dim=1) if has_cls else add_into(x, p)
        return add_into(x, self.mlp(self.norm3(x)))


class PatchEmbed(nn.Module):
    """Image patch embedding: Conv2d(3, E, p, stride p). (B, 3, H, W) -> (B, N, E), row-major tokens."""

    def __init__(self, patch_size: int, dim: int, in_chans: int = 3):
        super().__init__()
        self.proj = nn.Conv2d(in_chans, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        return self.proj(img).flatten(2).transpose(1, 2)


class _PatchTokens(nn.Module):
    """(B, C, h, w) -> (B, h·w, C), contiguous; parameterless, it keeps the MLP at index 2 of ``proj``.

    Contiguous tokens matter: a permuted 4D input makes matmul broadcast the weight into a batched
    copy (hundreds of MB) instead of running one GEMM.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.flatten(2).transpose(1, 2).contiguous()


class PriorPatchEmbed(nn.Module):
    """MLP patch embedding of a dense prior (rays: 3 channels, depth: 2).

    Pixel-unshuffle by p (channel c·p² + i·p + j for row offset i, column offset j), then an MLP
    C·p² -> 4E -> E per patch. The ``proj`` Sequential reproduces the official key names
    (``proj.2.fc1.weight`` …). forward: (B, C, H, W) -> (B, N, E).
    """

    def __init__(self, patch_size: int, in_chans: int, dim: int):
        super().__init__()
        self.proj = nn.Sequential(
            nn.PixelUnshuffle(patch_size), _PatchTokens(), Mlp(in_chans * patch_size**2, 4 * dim, dim)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x)


class LinearHead(nn.Module):
    """Per-token Linear D -> C·p², pixel-shuffled to a dense (B, H, W, C) map, computed in fp32.

    Autocast is switched off and the input and weights are promoted to fp32: the confidence uses
    exp, which overflows in fp16. On CUDA the GEMM may run on TF32 tensor cores (`tf32_matmuls`): its
    inputs rounded to a 10-bit mantissa, float32 accumulation and range.
    """

    def __init__(self, dim: int, channels: int, patch_size: int):
        super().__init__()
        self.channels = channels
        self.patch_size = patch_size
        self.proj = nn.Linear(dim, channels * patch_size**2)

    def forward(self, tokens: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
        """tokens (B, N, D), grid (h, w) -> (B, h·p, w·p, C) float32."""
        h, w = grid
        p, C = self.patch_size, self.channels
        with torch.autocast(device_type=tokens.device.type, enabled=False), tf32_matmuls(tokens.device):
            y = F.linear(tokens.float(), self.proj.weight.float(), self.proj.bias.float())  # (B, N, C·p²)
        # Feature c·p² + i·p + j of token (r, q) is channel c of pixel (r·p + i, q·p + j).
        y = y.view(-1, h, w, C, p, p).permute(0, 1, 4, 2, 5, 3)  # (B, h, i, w, j, C)
        return y.reshape(-1, h * p, w * p, C)
