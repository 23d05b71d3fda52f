"""LeWM's modules (plain nn.Modules): the ViT frame encoder with the CLS embedding and its BatchNorm projector,
the action embedder, and the causal autoregressive predictor with AdaLN-zero action conditioning."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class ViTBlock(nn.Module):
    """Pre-norm transformer block (the Hugging Face ViT layout: separate q/k/v, LayerNorm eps 1e-12)."""

    def __init__(self, dim: int, heads: int, mlp_dim: int) -> None:
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim, eps=1e-12)
        self.q, self.k, self.v = nn.Linear(dim, dim), nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-12)
        self.fc1, self.fc2 = nn.Linear(dim, mlp_dim), nn.Linear(mlp_dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, L, D) -> (B, L, D)."""
        b, n, d = x.shape
        h = self.norm1(x)
        q, k, v = (f(h).view(b, n, self.heads, d // self.heads).transpose(1, 2) for f in (self.q, self.k, self.v))
        x = x + self.proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, d))
        return x + self.fc2(F.gelu(self.fc1(self.norm2(x))))


class ViT(nn.Module):
    """Patch embedding + CLS token + learned positions + blocks + final LayerNorm: (B, 3, H, W) -> (B, 1 + N, D)."""

    def __init__(self, *, img_size: int, patch_size: int, dim: int, depth: int, heads: int, mlp_dim: int) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.num_patches = (img_size // patch_size) ** 2
        self.patch_embed = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + self.num_patches, dim))
        nn.init.trunc_normal_(self.cls_token, std=0.02)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        self.blocks = nn.ModuleList(ViTBlock(dim, heads, mlp_dim) for _ in range(depth))
        self.norm = nn.LayerNorm(dim, eps=1e-12)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> (B, 1 + N, D); token 0 is the CLS token."""
        patches = self.patch_embed(x).flatten(2).transpose(1, 2)  # (B, N, D)
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), patches], dim=1) + self.pos_embed
        for block in self.blocks:
            x = block(x)
        return self.norm(x)


class BatchNormMLP(nn.Module):
    """Linear -> BatchNorm1d -> GELU -> Linear over the last dim: (..., D_in) -> (..., D_out).

    BatchNorm, not LayerNorm: the ViT already ends in a LayerNorm, which would keep SIGReg from shaping the latent.
    """

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int) -> None:
        super().__init__()
        self.fc1, self.bn, self.fc2 = (
            nn.Linear(in_dim, hidden_dim),
            nn.BatchNorm1d(hidden_dim),
            nn.Linear(hidden_dim, out_dim),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(..., D_in) -> (..., D_out); BatchNorm statistics over all leading positions."""
        lead = x.shape[:-1]
        h = self.bn(self.fc1(x.reshape(-1, x.shape[-1])))
        return self.fc2(F.gelu(h)).reshape(*lead, -1)


class LeWMEncoder(nn.Module):
    """Frame -> embedding: the ViT's CLS token through the BatchNorm projector: (B, 3, H, W) -> (B, D)."""

    def __init__(self, vit: ViT, projector: BatchNormMLP) -> None:
        super().__init__()
        self.vit, self.projector = vit, projector

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> (B, D)."""
        return self.projector(self.vit(x)[:, 0])


class ActionEmbedder(nn.Module):
    """One embedding per call from its flattened chunk: Conv1d(kernel 1) -> Linear(4·D) -> SiLU -> Linear(D).

    (B, T, Hc·A) -> (B, T, D).
    """

    def __init__(self, in_dim: int, dim: int, smoothed_dim: int | None = None, mlp_scale: int = 4) -> None:
        super().__init__()
        smoothed = smoothed_dim or in_dim
        self.conv = nn.Conv1d(in_dim, smoothed, kernel_size=1)
        self.fc1, self.fc2 = nn.Linear(smoothed, mlp_scale * dim), nn.Linear(mlp_scale * dim, dim)

    def forward(self, a: torch.Tensor) -> torch.Tensor:
        """(B, T, Hc·A) -> (B, T, D)."""
        h = self.conv(a.transpose(1, 2)).transpose(1, 2)
        return self.fc2(F.silu(self.fc1(h)))


class AdaLNBlock(nn.Module):
    """Causal transformer block over calls, modulated by the action embedding (AdaLN-zero).

    SiLU -> Linear(D -> 6D) gives shift/scale/gate for the attention and the MLP branch; that Linear starts at
    zero, so an untrained block is the identity.
    """

    def __init__(self, dim: int, heads: int, dim_head: int, mlp_dim: int, dropout: float) -> None:
        super().__init__()
        inner = heads * dim_head
        self.heads, self.dropout = heads, dropout
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn_norm = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * inner, bias=False)
        self.attn_out = nn.Linear(inner, dim)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.mlp_norm = nn.LayerNorm(dim)
        self.fc1, self.fc2 = nn.Linear(dim, mlp_dim), nn.Linear(mlp_dim, dim)
        self.modulation = nn.Linear(dim, 6 * dim)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)

    def _attention(self, x: torch.Tensor) -> torch.Tensor:
        b, t, _ = x.shape
        q, k, v = self.qkv(self.attn_norm(x)).view(b, t, 3, self.heads, -1).permute(2, 0, 3, 1, 4)
        drop = self.dropout if self.training else 0.0
        out = F.scaled_dot_product_attention(q, k, v, dropout_p=drop, is_causal=True)
        return F.dropout(self.attn_out(out.transpose(1, 2).reshape(b, t, -1)), drop, self.training)

    def _mlp(self, x: torch.Tensor) -> torch.Tensor:
        drop = self.dropout if self.training else 0.0
        h = F.dropout(F.gelu(self.fc1(self.mlp_norm(x))), drop, self.training)
        return F.dropout(self.fc2(h), drop, self.training)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """(B, T, D), condition (B, T, D) -> (B, T, D); step t sees steps <= t only."""
        shift1, scale1, gate1, shift2, scale2, gate2 = self.modulation(F.silu(c)).chunk(6, dim=-1)
        x = x + gate1 * self._attention(self.norm1(x) * (1 + scale1) + shift1)
        return x + gate2 * self._mlp(self.norm2(x) * (1 + scale2) + shift2)


class ARPredictor(nn.Module):
    """Learned positions over the window, AdaLN-zero blocks, final LayerNorm: (B, T, E), (B, T, E) -> (B, T, E).

    Output step t is the predicted embedding after chunk t (of frame t + 1), from steps <= t.
    """

    def __init__(
        self, *, num_frames: int, dim: int, width: int, depth: int, heads: int, dim_head: int, mlp_dim: int,
        dropout: float = 0.1,
    ) -> None:  # fmt: skip
        super().__init__()
        self.num_frames = num_frames
        self.pos_embed = nn.Parameter(torch.randn(1, num_frames, dim))
        # Projections in and out only when the predictor is wider or narrower than the embedding (official rule).
        self.input_proj = nn.Linear(dim, width) if width != dim else nn.Identity()
        self.cond_proj = nn.Linear(dim, width) if width != dim else nn.Identity()
        self.output_proj = nn.Linear(width, dim) if width != dim else nn.Identity()
        self.blocks = nn.ModuleList(AdaLNBlock(width, heads, dim_head, mlp_dim, dropout) for _ in range(depth))
        self.norm = nn.LayerNorm(width)

    def forward(self, emb: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """(B, T, E) embeddings, (B, T, E) action embeddings -> (B, T, E), T <= num_frames."""
        x = self.input_proj(emb + self.pos_embed[:, : emb.shape[1]])
        c = self.cond_proj(act)
        for block in self.blocks:
            x = block(x, c)
        return self.output_proj(self.norm(x))
