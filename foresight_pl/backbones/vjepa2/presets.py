"""Named architectures of the V-JEPA 2 encoder and the AC predictor (spec §1.1, §3.1, §7)."""

from __future__ import annotations

from dataclasses import dataclass

from foresight_pl.errors import ConfigError


@dataclass(frozen=True)
class EncoderConfig:
    """Shape of a V-JEPA 2 video ViT: width, depth, heads, MLP hidden size, patch, tubelet, default image size."""

    embed_dim: int
    depth: int
    num_heads: int
    mlp_hidden: int
    img_size: int = 256
    patch_size: int = 16
    tubelet_size: int = 2
    checkpoint_file: str | None = None  # official file name, for the docs and error messages

    @property
    def head_dim(self) -> int:
        """Width of one attention head."""
        return self.embed_dim // self.num_heads


@dataclass(frozen=True)
class PredictorConfig:
    """Shape of an AC predictor: width P, depth, heads, MLP ratio."""

    embed_dim: int
    depth: int
    num_heads: int
    mlp_ratio: float = 4.0

    @property
    def mlp_hidden(self) -> int:
        """MLP hidden size int(P * mlp_ratio), as the reference code rounds it."""
        return int(self.embed_dim * self.mlp_ratio)


ENCODER_PRESETS: dict[str, EncoderConfig] = {
    # Released checkpoints (spec §1.1). vit_giant is the 22-head "vit_giant_xformers" the hub maps to.
    "vit_large": EncoderConfig(1024, 24, 16, 4096, checkpoint_file="vitl.pt"),
    "vit_huge": EncoderConfig(1280, 32, 16, 5120, checkpoint_file="vith.pt"),
    "vit_giant": EncoderConfig(1408, 40, 22, int(1408 * 48 / 11), checkpoint_file="vitg.pt"),
    "vit_giant_384": EncoderConfig(1408, 40, 22, int(1408 * 48 / 11), img_size=384, checkpoint_file="vitg-384.pt"),
    # ViT-B sized (no released V-JEPA 2 weights): the mid-size preset for benchmarks.
    "vit_base": EncoderConfig(768, 12, 12, 3072),
    # Tests and the CPU demo at 64x64 frames: 16 tokens per frame; hd 32 -> RoPE chunks 10/10/10 + 2 unrotated.
    "tiny": EncoderConfig(96, 2, 3, 384, img_size=64),
    # The shared numerical fixture's encoder (spec §7): hd 64 as in ViT-g, chunks 20/20/20 + 4.
    "tiny_ref": EncoderConfig(192, 2, 3, 768, img_size=64),
}

PREDICTOR_PRESETS: dict[str, PredictorConfig] = {
    # The released V-JEPA 2-AC predictor (spec §3.1): 24 x 16 heads x 1024, 305,220,992 params with ViT-g.
    "ac_vitg": PredictorConfig(1024, 24, 16),
    # The old hub default (384 wide, 6 deep, 12 heads), a mid-size choice for small data sets.
    "small": PredictorConfig(384, 6, 12),
    # ViT-B sized, for benchmarks.
    "vit_base": PredictorConfig(768, 12, 12),
    # Tests and the CPU demo: hd 32 -> RoPE chunks 10/10/10 + 2 unrotated.
    "tiny": PredictorConfig(64, 2, 2),
    # The shared numerical fixture's predictor (spec §7).
    "tiny_ref": PredictorConfig(128, 2, 2),
}


def encoder_preset(name: str) -> EncoderConfig:
    """Look up an encoder preset by name, with the valid names in the error."""
    try:
        return ENCODER_PRESETS[name]
    except KeyError:
        raise ConfigError(
            f"Unknown V-JEPA 2 encoder preset {name!r}; expected one of {sorted(ENCODER_PRESETS)}."
        ) from None


def predictor_preset(name: str) -> PredictorConfig:
    """Look up a predictor preset by name, with the valid names in the error."""
    try:
        return PREDICTOR_PRESETS[name]
    except KeyError:
        raise ConfigError(
            f"Unknown V-JEPA 2-AC predictor preset {name!r}; expected one of {sorted(PREDICTOR_PRESETS)}."
        ) from None
