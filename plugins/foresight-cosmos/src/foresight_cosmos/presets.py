"""Named DiT / VAE sizes: the released 2B model and the tiny random CPU configuration (specs/cosmos.md §2, §3.6)."""

from __future__ import annotations

from typing import Any

from foresight_pl.errors import ConfigError

# diffusers `CosmosTransformer3DModel` keyword arguments. `in_channels` counts the latent channels (16)
# plus the condition-mask channel; the padding mask adds one more inside the model (18 * 4 = 72 inputs).
DIT_PRESETS: dict[str, dict[str, Any]] = {
    # Cosmos-Predict2.5-2B (= the diffusers conversion type "Cosmos-2.5-Predict-Base-2B"): 2,059,174,912
    # parameters before the action MLPs.
    "2b": dict(
        in_channels=17,
        out_channels=16,
        num_attention_heads=16,
        attention_head_dim=128,
        num_layers=28,
        mlp_ratio=4.0,
        text_embed_dim=1024,
        adaln_lora_dim=256,
        max_size=(128, 240, 240),
        patch_size=(1, 2, 2),
        rope_scale=(1.0, 3.0, 3.0),
        concat_padding_mask=True,
        extra_pos_embed_type=None,
        use_crossattn_projection=True,
        crossattn_proj_in_channels=100352,
        encoder_hidden_states_channels=1024,
    ),
    # 42k parameters: every code path of the 2B model at CPU-test cost. text_embed_dim must equal
    # encoder_hidden_states_channels; a head dim >= 8 keeps diffusers' 3-D RoPE split valid.
    "tiny": dict(
        in_channels=17,
        out_channels=16,
        num_attention_heads=2,
        attention_head_dim=16,
        num_layers=2,
        mlp_ratio=2.0,
        text_embed_dim=32,
        adaln_lora_dim=8,
        max_size=(16, 64, 64),
        patch_size=(1, 2, 2),
        rope_scale=(1.0, 3.0, 3.0),
        concat_padding_mask=True,
        extra_pos_embed_type=None,
        use_crossattn_projection=True,
        crossattn_proj_in_channels=64,
        encoder_hidden_states_channels=32,
    ),
}

# diffusers `AutoencoderKLWan` keyword arguments. The default constructor is the Wan2.1 VAE (4x temporal,
# 8x spatial, 16 latent channels, the Wan per-channel latent mean/std); "tiny" is diffusers' own test size.
VAE_PRESETS: dict[str, dict[str, Any]] = {
    "wan2.1": {},
    "tiny": dict(
        base_dim=3, z_dim=16, dim_mult=[1, 1, 1, 1], num_res_blocks=1, temperal_downsample=[False, True, True]
    ),
}

# The official action convention for Bridge (spec §1.1): xyz and rpy deltas x 20, gripper state x 1.
OFFICIAL_ACTION_SCALE = [20.0] * 6 + [1.0]


def dit_preset(name: str) -> dict[str, Any]:
    """Keyword arguments of the DiT preset `name` (a copy)."""
    if name not in DIT_PRESETS:
        raise ConfigError(f"unknown Cosmos DiT preset {name!r}; expected one of {sorted(DIT_PRESETS)}")
    return dict(DIT_PRESETS[name])


def vae_preset(name: str) -> dict[str, Any]:
    """Keyword arguments of the VAE preset `name` (a copy)."""
    if name not in VAE_PRESETS:
        raise ConfigError(f"unknown Cosmos VAE preset {name!r}; expected one of {sorted(VAE_PRESETS)}")
    return dict(VAE_PRESETS[name])
