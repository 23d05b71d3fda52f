"""Transformer pieces shared by the V-JEPA 2 encoder and the AC predictor (spec §1.4, §3.6).

Parameter names follow the official state dicts (`norm1`, `attn.qkv`, `attn.proj`, `norm2`, `mlp.fc1`,
`mlp.fc2`) so checkpoints load key for key.
"""

from __future__ import annotations

import math
from functools import partial

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn
from torch.utils.checkpoint import checkpoint

from foresight_pl.backbones.vjepa2.rope import apply_rope

# Every LayerNorm of V-JEPA 2 has eps 1e-6 and affine parameters (spec §6.8).
LayerNorm = partial(nn.LayerNorm, eps=1e-6)


class MLP(nn.Module):
    """fc1 -> exact (erf) GELU -> fc2: (B, N, D) -> (B, N, D)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()  # exact erf GELU; tanh-approximate breaks parity (spec §6.9)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, D) -> (B, N, D)."""
        return self.fc2(self.act(self.fc1(x)))


class RoPEAttention(nn.Module):
    """Multi-head self-attention with 3D RoPE on q and k and SDPA: (B, N, D) -> (B, N, D)."""

    def __init__(self, dim: int, num_heads: int, qkv_bias: bool = True) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"width {dim} is not divisible by {num_heads} heads")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)

    def forward(
        self,
        x: torch.Tensor,
        cos: torch.Tensor,
        sin: torch.Tensor,
        attn_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """x (B, N, D), tables broadcastable to (B, 1, N, hd), mask (N, N) bool or None -> (B, N, D)."""
        # Rows of Wqkv are [q | k | v], each split into heads of hd rows (spec §1.4).
        qkv = rearrange(self.qkv(x), "b n (three h hd) -> three b h n hd", three=3, h=self.num_heads)
        # q and k are rotated in one call (fewer kernel launches); v is not rotated.
        qk = apply_rope(qkv[:2], cos, sin)
        q, k = qk.unbind(0)
        v = qkv[2]
        if q.dtype != v.dtype:  # under autocast the Linear output dtype wins
            q, k = q.to(v.dtype), k.to(v.dtype)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        return self.proj(rearrange(out, "b h n hd -> b n (h hd)"))


class Block(nn.Module):
    """Pre-norm transformer block: x + attn(LN(x)), then x + mlp(LN(x)): (B, N, D) -> (B, N, D)."""

    def __init__(self, dim: int, num_heads: int, mlp_hidden: int, qkv_bias: bool = True) -> None:
        super().__init__()
        self.norm1 = LayerNorm(dim)
        self.attn = RoPEAttention(dim, num_heads, qkv_bias=qkv_bias)
        self.norm2 = LayerNorm(dim)
        self.mlp = MLP(dim, mlp_hidden)

    def forward(
        self,
        x: torch.Tensor,
        cos: torch.Tensor,
        sin: torch.Tensor,
        attn_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """(B, N, D) -> (B, N, D)."""
        x = x + self.attn(self.norm1(x), cos, sin, attn_mask)
        return x + self.mlp(self.norm2(x))


def run_blocks(
    blocks: nn.ModuleList,
    x: torch.Tensor,
    cos: torch.Tensor,
    sin: torch.Tensor,
    attn_mask: torch.Tensor | None = None,
    use_checkpointing: bool = False,
) -> torch.Tensor:
    """Apply the blocks in order, recomputing activations in backward when checkpointing: (B, N, D) -> same."""
    for blk in blocks:
        if use_checkpointing and torch.is_grad_enabled():
            x = checkpoint(blk, x, cos, sin, attn_mask, use_reentrant=False)
        else:
            x = blk(x, cos, sin, attn_mask)
    return x


@torch.no_grad()
def init_vjepa_weights(module: nn.Module, blocks: nn.ModuleList, std: float = 0.02) -> None:
    """Official from-scratch init (spec §3.7): trunc-normal Linear/Conv, zero biases, LN (1, 0), depth rescale."""
    for m in module.modules():
        if isinstance(m, (nn.Linear, nn.Conv3d, nn.Conv2d)):
            nn.init.trunc_normal_(m.weight, std=std, a=-2.0, b=2.0)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
    for layer_id, blk in enumerate(blocks, start=1):
        blk.attn.proj.weight.div_(math.sqrt(2.0 * layer_id))
        blk.mlp.fc2.weight.div_(math.sqrt(2.0 * layer_id))
