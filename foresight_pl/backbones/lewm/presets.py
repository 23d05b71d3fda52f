"""LeWM sizes: the official ViT-tiny world model, the CPU size of configs/predictor/lewm_cpu.yaml, a test size."""

from __future__ import annotations

from dataclasses import dataclass

from foresight_pl.errors import ConfigError


@dataclass(frozen=True)
class LeWMSize:
    """Every size of a LeWM model (encoder ViT, projectors, predictor)."""

    img_size: int
    patch_size: int
    width: int  # ViT width; also the embedding width D (projector output), as in the official model
    depth: int
    heads: int
    mlp_dim: int
    projector_hidden: int  # hidden width of the projector and of pred_proj (Linear -> BatchNorm1d -> GELU -> Linear)
    predictor_depth: int
    predictor_heads: int
    predictor_dim_head: int
    predictor_mlp_dim: int


PRESETS: dict[str, LeWMSize] = {
    # Official defaults (spec §1): ViT-tiny at 224 px, patch 14, predictor 6 x (16 heads x 64), MLP 2048.
    "vit_tiny": LeWMSize(224, 14, 192, 12, 3, 768, 2048, 6, 16, 64, 2048),
    # CPU size (configs/predictor/lewm_cpu.yaml): 64 px, patch 8 (64 patches), width 96, 4 + 3 layers.
    "cpu": LeWMSize(64, 8, 96, 4, 3, 384, 384, 3, 4, 24, 384),
    # Tests: 32 px, patch 8 (16 patches), width 32, 1 + 1 layers.
    "tiny": LeWMSize(32, 8, 32, 1, 2, 64, 64, 1, 2, 16, 64),
}


def lewm_preset(name: str) -> LeWMSize:
    """The named size; ConfigError listing the known ones otherwise."""
    if name not in PRESETS:
        raise ConfigError(f"unknown LeWM preset {name!r}; expected one of {sorted(PRESETS)}")
    return PRESETS[name]
