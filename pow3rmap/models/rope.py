"""2D rotary position embedding (RoPE2D) for patch tokens on an h×w grid.

Convention (docs/network.md §RoPE2D): a head vector of size Dh is split into two halves of d = Dh/2; the first
half is rotated by the token's row index, the second by its column index. Within a half
u = [u_a, u_b] (two blocks of d/2) the rotation is "rotate-half", not interleaved pairs:

    u' = [u_a·cos a − u_b·sin a,  u_b·cos a + u_a·sin a],   a_k = p·base^(−2k/d), k < d/2.

The cos/sin tables depend only on (h, w, Dh) and are cached per (h, w, Dh, device, dtype) in the
`RoPE2D` instance, so a model that sees one resolution builds them once.
"""

from __future__ import annotations

import torch


class RoPE2D:
    """Rotary tables and their application for a fixed frequency base (``RoPE100`` → base 100).

    Not an `nn.Module`: it holds no weights and nothing that belongs in a state_dict.
    """

    def __init__(self, base: float = 100.0):
        self.base = float(base)
        self._tables: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    def tables(self, h: int, w: int, head_dim: int, device: torch.device, dtype: torch.dtype):
        """cos and signed-sin tables for the row-major h×w grid.

        Returns:
            (cos, sin): each (h·w, 1, Dh), laid out to broadcast over token-major (B, N, heads, Dh)
            tensors. ``sin`` carries the sign of the rotation (−sin on the first block of each
            half, +sin on the second), so ``rotate(x) = x·cos + swap_blocks(x)·sin``.
        """
        key = (h, w, head_dim, device, dtype)
        hit = self._tables.get(key)
        if hit is None:
            hit = self._build(h, w, head_dim, device, dtype)
            self._tables[key] = hit
        return hit

    def _build(self, h: int, w: int, head_dim: int, device, dtype):
        if head_dim % 4:
            raise ValueError(f"RoPE2D needs a head dimension divisible by 4, got {head_dim}")
        d = head_dim // 2
        # fp32 throughout, cast at the end (the reference computes the tables in fp32 and casts them
        # to the token dtype; computing in fp64 would move the angles by an ulp).
        inv_freq = 1.0 / (self.base ** (torch.arange(0, d, 2, device=device, dtype=torch.float32) / d))
        rows = torch.arange(h, device=device, dtype=torch.float32).repeat_interleave(w)  # (N,)
        cols = torch.arange(w, device=device, dtype=torch.float32).repeat(h)  # (N,)
        cos_parts, sin_parts = [], []
        for pos in (rows, cols):
            angle = pos[:, None] * inv_freq[None, :]  # (N, d/2)
            c, s = angle.cos(), angle.sin()
            cos_parts += [c, c]
            sin_parts += [-s, s]
        cos = torch.cat(cos_parts, dim=-1)[:, None, :].to(dtype)  # (N, 1, Dh)
        sin = torch.cat(sin_parts, dim=-1)[:, None, :].to(dtype)
        return cos, sin

    @staticmethod
    def rotate(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        """Rotate token-major head vectors.

        Args:
            x: (B, N, heads, Dh), any strides.
            cos, sin: tables from `tables`, (N, 1, Dh).
            out: optional destination of x's shape (may be a strided view, e.g. part of a wider buffer).
        Returns:
            The rotated tensor (``out`` when given).
        """
        blocks = x.unflatten(-1, (2, 2, x.shape[-1] // 4))  # (..., half, block, Dh/4)
        # Swap the two blocks inside each half: [a, b | c, e] -> [b, a | e, c] (sin carries the signs).
        swapped = torch.cat([blocks[..., 1:, :], blocks[..., :1, :]], dim=-2).flatten(-3)
        # x·cos into the destination, then += swapped·sin in place (autograd-safe: mul does not save
        # its output); one temporary fewer than addcmul(x·cos, ...).
        if out is None:
            return (x * cos).addcmul_(swapped, sin)
        if torch.is_grad_enabled() or torch.compiler.is_compiling():
            # out= is neither differentiable nor traceable into a strided view; copy_ is both (and
            # the compiler fuses it away).
            return out.copy_((x * cos).addcmul_(swapped, sin))
        return torch.mul(x, cos, out=out).addcmul_(swapped, sin)
