"""Causal Transformer head with a key/value cache for streaming (paper appendix, "causal Transformer")."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from foresight_pl.detectors._checks import positive_int, probability
from foresight_pl.detectors.base import DetectorHead
from foresight_pl.errors import ConfigError


def sinusoidal_positions(positions: torch.Tensor, dim: int) -> torch.Tensor:
    """Fixed sin/cos encodings of integer positions: (T,) -> (T, dim); even columns sin, odd cos."""
    # Computed on the fly (no table), so any episode length works, online as offline.
    freqs = torch.exp(
        torch.arange(0, dim, 2, device=positions.device, dtype=torch.float32) * (-math.log(10000.0) / dim)
    )
    angles = positions.to(torch.float32)[:, None] * freqs[None, :]
    pe = torch.zeros(positions.shape[0], dim, device=positions.device, dtype=torch.float32)
    pe[:, 0::2] = torch.sin(angles)
    pe[:, 1::2] = torch.cos(angles[:, : dim // 2])
    return pe


@dataclass
class KVCache:
    """Per-layer keys/values of the calls seen so far, in buffers that grow by doubling.

    keys[l], values[l]: (B, heads, capacity, head_dim); only [:, :, :length] is filled. Doubling
    keeps appending amortised O(1), so a step costs the same at call 800 as at call 8 (apart from
    attention itself, which reads `length` keys).
    """

    keys: list[torch.Tensor]
    values: list[torch.Tensor]
    length: int

    @property
    def capacity(self) -> int:
        """Number of calls the buffers hold before they must grow."""
        return self.keys[0].shape[2]


class _CausalSelfAttention(nn.Module):
    """Multi-head self-attention with a causal mask, plus a one-step variant over a KV cache."""

    def __init__(self, dim: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.dropout = dropout

    def _split(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        # (B, T, 3*dim) -> three (B, heads, T, head_dim)
        b, t, _ = x.shape
        qkv = self.qkv(x).view(b, t, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        return qkv[0], qkv[1], qkv[2]

    def _merge(self, x: torch.Tensor) -> torch.Tensor:
        b, _, t, _ = x.shape
        return self.proj(x.transpose(1, 2).reshape(b, t, self.num_heads * self.head_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Causal attention over the whole sequence: (B, T, dim) -> (B, T, dim)."""
        q, k, v = self._split(x)
        p = self.dropout if self.training else 0.0
        return self._merge(F.scaled_dot_product_attention(q, k, v, dropout_p=p, is_causal=True))

    def step(self, x: torch.Tensor, cache: KVCache, layer: int) -> torch.Tensor:
        """Attend one new step to every cached one and itself: (B, 1, dim) -> (B, 1, dim); writes its k, v."""
        q, k, v = self._split(x)
        n = cache.length
        cache.keys[layer][:, :, n : n + 1] = k
        cache.values[layer][:, :, n : n + 1] = v
        p = self.dropout if self.training else 0.0
        out = F.scaled_dot_product_attention(
            q, cache.keys[layer][:, :, : n + 1], cache.values[layer][:, :, : n + 1], dropout_p=p
        )
        return self._merge(out)


class _PreNormBlock(nn.Module):
    """x + Attn(LN(x)), then x + FF(LN(x)) — the pre-norm TransformerEncoder layer (ReLU feed-forward)."""

    def __init__(self, dim: int, num_heads: int, ff_dim: int, dropout: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = _CausalSelfAttention(dim, num_heads, dropout)
        self.drop1 = nn.Dropout(dropout)
        self.norm2 = nn.LayerNorm(dim)
        self.ff = nn.Sequential(nn.Linear(dim, ff_dim), nn.ReLU(), nn.Dropout(dropout), nn.Linear(ff_dim, dim))
        self.drop2 = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, T, dim) -> (B, T, dim)."""
        x = x + self.drop1(self.attn(self.norm1(x)))
        return x + self.drop2(self.ff(self.norm2(x)))

    def step(self, x: torch.Tensor, cache: KVCache, layer: int) -> torch.Tensor:
        """One new step over the cache: (B, 1, dim) -> (B, 1, dim)."""
        x = x + self.drop1(self.attn.step(self.norm1(x), cache, layer))
        return x + self.drop2(self.ff(self.norm2(x)))


class TransformerHead(DetectorHead):
    """Linear(D → hidden) + sinusoidal positions → pre-norm causal blocks → LayerNorm → Linear(1).

    (B, T, D) -> (B, T). Positions are the call index within the episode (0-based). The causal
    mask alone keeps real steps independent of right padding, so no key-padding mask is needed
    (and no query ever has every key masked, which would give NaN).
    """

    name = "transformer"

    def __init__(
        self,
        input_dim: int,
        hidden_dim: int = 256,
        num_layers: int = 2,
        num_heads: int = 4,
        ff_dim: int = 1024,
        dropout: float = 0.1,
    ) -> None:
        super().__init__()
        self.input_dim = positive_int(self.name, "input_dim", input_dim)
        self.hidden_dim = positive_int(self.name, "hidden_dim", hidden_dim)
        self.num_layers = positive_int(self.name, "num_layers", num_layers)
        self.num_heads = positive_int(self.name, "num_heads", num_heads)
        self.ff_dim = positive_int(self.name, "ff_dim", ff_dim)
        self.dropout = probability(self.name, "dropout", dropout)
        if self.hidden_dim % self.num_heads:
            raise ConfigError(
                f"detector head 'transformer': hidden_dim must be divisible by num_heads, "
                f"found hidden_dim={hidden_dim}, num_heads={num_heads}"
            )
        self.input_proj = nn.Linear(self.input_dim, self.hidden_dim)
        self.input_dropout = nn.Dropout(self.dropout)
        self.blocks = nn.ModuleList(
            _PreNormBlock(self.hidden_dim, self.num_heads, self.ff_dim, self.dropout) for _ in range(self.num_layers)
        )
        # Pre-norm stacks leave the residual stream unnormalised; a final LayerNorm feeds the output.
        self.final_norm = nn.LayerNorm(self.hidden_dim)
        self.out = nn.Linear(self.hidden_dim, 1)

    def _embed(self, x: torch.Tensor, start: int) -> torch.Tensor:
        # (B, T, D) -> (B, T, hidden): u_t = W z_t + p_t
        positions = torch.arange(start, start + x.shape[1], device=x.device)
        pe = sinusoidal_positions(positions, self.hidden_dim).to(x.dtype)
        return self.input_dropout(self.input_proj(x) + pe[None])

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Per-step failure logits: (B, T, D), mask (B, T) bool -> (B, T)."""
        self.check_input(x, mask)
        h = self._embed(x, 0)
        for block in self.blocks:
            h = block(h)
        return self.out(self.final_norm(h)).squeeze(-1)

    def init_state(
        self,
        batch_size: int,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
        capacity: int = 64,
    ) -> KVCache:
        """An empty KV cache with room for `capacity` calls (it grows by doubling)."""
        ref = self.out.weight
        shape = (batch_size, self.num_heads, capacity, self.hidden_dim // self.num_heads)
        kw = {"device": device or ref.device, "dtype": dtype or ref.dtype}
        return KVCache(
            keys=[torch.zeros(shape, **kw) for _ in self.blocks],
            values=[torch.zeros(shape, **kw) for _ in self.blocks],
            length=0,
        )

    @staticmethod
    def _grown(cache: KVCache) -> KVCache:
        # New, twice larger buffers; the old cache object keeps its own (still valid) buffers.
        def grow(t: torch.Tensor) -> torch.Tensor:
            bigger = t.new_zeros(t.shape[0], t.shape[1], 2 * t.shape[2], t.shape[3])
            bigger[:, :, : t.shape[2]] = t
            return bigger

        return KVCache([grow(k) for k in cache.keys], [grow(v) for v in cache.values], cache.length)

    def step(self, x_t: torch.Tensor, state: KVCache) -> tuple[torch.Tensor, KVCache]:
        """One call: (B, D), KV cache of t calls -> logits (B,), KV cache of t + 1 calls."""
        self.check_step_input(x_t)
        cache = self._grown(state) if state.length >= state.capacity else state
        h = self._embed(x_t[:, None, :], cache.length)
        for layer, block in enumerate(self.blocks):
            h = block.step(h, cache, layer)
        logit = self.out(self.final_norm(h))[:, 0, 0]
        return logit, KVCache(cache.keys, cache.values, cache.length + 1)
