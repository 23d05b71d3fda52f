"""The V-JEPA 2 video ViT encoder (spec §1): tubelet patch embedding, 3D RoPE blocks, final LayerNorm."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from foresight_pl.backbones.vjepa2.layers import Block, LayerNorm, init_vjepa_weights, run_blocks
from foresight_pl.backbones.vjepa2.presets import EncoderConfig, encoder_preset
from foresight_pl.backbones.vjepa2.rope import grid_positions, rope_tables, table_dtype


class PatchEmbed3D(nn.Module):
    """Conv3d tubelet embedding, kernel = stride = (t, p, p): (B, 3, T_in, H, W) -> (B, T*Hp*Wp, D), grid."""

    def __init__(self, embed_dim: int, patch_size: int = 16, tubelet_size: int = 2, in_chans: int = 3) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.tubelet_size = tubelet_size
        kernel = (tubelet_size, patch_size, patch_size)
        self.proj = nn.Conv3d(in_chans, embed_dim, kernel_size=kernel, stride=kernel)
        self._image_weight: tuple[tuple, torch.Tensor] | None = None  # (weight identity, summed kernel)

    def _check(self, t_in: int, h: int, w: int) -> None:
        p, tub = self.patch_size, self.tubelet_size
        if t_in % tub or h % p or w % p:
            raise ValueError(
                f"video of {t_in} frames at {h}x{w} does not tile into {tub}-frame tubelets of {p}x{p} patches"
            )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, tuple[int, int, int]]:
        """(B, 3, T_in, H, W) -> tokens (B, N, D) in time-major, row-major order, and the (T, Hp, Wp) grid.

        A stride = kernel Conv3d is a matmul over flattened patches; written as one (it is several times
        faster than the CPU conv kernel and equal to it up to float summation order).
        """
        if x.ndim != 5:
            raise ValueError(f"expected a video tensor (B, 3, T, H, W), found shape {tuple(x.shape)}")
        t_in, h, w = x.shape[2:]
        self._check(t_in, h, w)
        p, tub = self.patch_size, self.tubelet_size
        grid = (t_in // tub, h // p, w // p)
        # One row per tubelet patch, its values in the weight's [D, C, kt, p, p] order.
        patches = rearrange(x, "b c (t kt) (hp p) (wp q) -> b (t hp wp) (c kt p q)", kt=tub, p=p, q=p)
        weight = self.proj.weight.reshape(self.proj.out_channels, -1)
        return F.linear(patches, weight, self.proj.bias), grid

    def forward_image(self, x: torch.Tensor) -> torch.Tensor:
        """An image as a duplicated tubelet (spec §1.8): (B, 3, H, W) -> (B, Hp*Wp, D).

        Both tubelet frames are the same image, so the kernel's two time slices are summed once and the
        patch embedding costs half (equal to embedding the duplicated video up to summation order).
        """
        h, w = x.shape[2:]
        self._check(self.tubelet_size, h, w)
        p = self.patch_size
        patches = rearrange(x, "b c (hp p) (wp q) -> b (hp wp) (c p q)", p=p, q=p)
        return F.linear(patches, self._summed_kernel(), self.proj.bias)

    def _summed_kernel(self) -> torch.Tensor:
        # Cached while the weight tensor is unchanged (same storage, version counter, dtype, device).
        w = self.proj.weight
        ident = (w.data_ptr(), w._version, w.dtype, w.device, w.requires_grad and torch.is_grad_enabled())
        if self._image_weight is None or self._image_weight[0] != ident or ident[-1]:
            self._image_weight = (ident, w.sum(dim=2).reshape(w.shape[0], -1))
        return self._image_weight[1]


class VJEPA2Encoder(nn.Module):
    """V-JEPA 2 ViT: (B, 3, T_in, H, W) [+ kept token indices (B, M)] -> (B, N or M, D) after the final norm."""

    def __init__(
        self,
        embed_dim: int = 1024,
        depth: int = 24,
        num_heads: int = 16,
        mlp_hidden: int = 4096,
        patch_size: int = 16,
        tubelet_size: int = 2,
        img_size: int = 256,
        activation_checkpointing: bool = False,
        init_std: float = 0.02,
    ) -> None:
        super().__init__()
        self.embed_dim = embed_dim
        self.num_heads = num_heads
        self.head_dim = embed_dim // num_heads
        self.patch_size = patch_size
        self.tubelet_size = tubelet_size
        # Only a default for callers; RoPE positions come from the actual input size (spec §1.2).
        self.img_size = img_size
        self.activation_checkpointing = activation_checkpointing
        self.patch_embed = PatchEmbed3D(embed_dim, patch_size, tubelet_size)
        self.blocks = nn.ModuleList(Block(embed_dim, num_heads, mlp_hidden) for _ in range(depth))
        self.norm = LayerNorm(embed_dim)
        if not any(p.is_meta for p in self.parameters()):
            init_vjepa_weights(self, self.blocks, std=init_std)

    @classmethod
    def from_config(cls, config: EncoderConfig | str, **overrides) -> VJEPA2Encoder:
        """Build from a preset name or an EncoderConfig; keyword overrides win."""
        cfg = encoder_preset(config) if isinstance(config, str) else config
        kwargs = dict(
            embed_dim=cfg.embed_dim,
            depth=cfg.depth,
            num_heads=cfg.num_heads,
            mlp_hidden=cfg.mlp_hidden,
            patch_size=cfg.patch_size,
            tubelet_size=cfg.tubelet_size,
            img_size=cfg.img_size,
        )
        kwargs.update(overrides)
        return cls(**kwargs)

    def forward(self, x: torch.Tensor, masks: torch.Tensor | list[torch.Tensor] | None = None) -> torch.Tensor:
        """Video (B, 3, T_in, H, W), optional kept indices (B, M) or a list of them -> (B', N or M, D).

        With a list of masks the masked batches are concatenated along the batch (B' = len(masks) * B),
        as the reference encoder does.
        """
        tokens, grid = self.patch_embed(x)
        positions = grid_positions(*grid, device=x.device)
        cos, sin = rope_tables(positions, self.head_dim, table_dtype(tokens.dtype))  # (N, hd)
        if masks is None:
            return self._run(tokens, cos[None, None], sin[None, None])
        mask_list = masks if isinstance(masks, (list, tuple)) else [masks]
        outs = []
        for idx in mask_list:
            if idx.ndim != 2 or idx.shape[0] != tokens.shape[0]:
                raise ValueError(f"kept indices must be (B={tokens.shape[0]}, M), found {tuple(idx.shape)}")
            kept = torch.gather(tokens, 1, idx[..., None].expand(-1, -1, tokens.shape[-1]))
            # Kept tokens keep their original positions (spec §1.6).
            outs.append(self._run(kept, cos[idx][:, None], sin[idx][:, None]))
        return torch.cat(outs, dim=0)

    def _run(self, tokens: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        use_ckpt = self.activation_checkpointing and self.training
        return self.norm(run_blocks(self.blocks, tokens, cos, sin, None, use_ckpt))

    def forward_frames(self, frames: torch.Tensor) -> torch.Tensor:
        """Each image as its own duplicated 2-frame tubelet (spec §1.8): (B, 3, H, W) -> (B, Hp*Wp, D)."""
        if frames.ndim != 4:
            raise ValueError(f"expected images (B, 3, H, W), found shape {tuple(frames.shape)}")
        tokens = self.patch_embed.forward_image(frames)
        hp, wp = frames.shape[-2] // self.patch_size, frames.shape[-1] // self.patch_size
        positions = grid_positions(1, hp, wp, device=frames.device)
        cos, sin = rope_tables(positions, self.head_dim, table_dtype(tokens.dtype))
        return self._run(tokens, cos[None, None], sin[None, None])
