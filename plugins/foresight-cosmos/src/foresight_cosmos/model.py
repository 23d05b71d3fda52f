"""Build the AC DiT (diffusers' Cosmos DiT with the action MLPs patched in) and the Wan2.1 VAE.

The patch lives in one function (`build_dit`) so that a diffusers release that changes `CosmosEmbedding`
breaks one test (tests/test_cosmos_model.py), not the plugin silently.
"""

from __future__ import annotations

from typing import Any

import torch
from diffusers import AutoencoderKLWan, CosmosTransformer3DModel

from foresight_cosmos.action import ActionCosmosEmbedding, Variant


def action_in_features(variant: Variant, action_dim: int, chunk_len: int, per_latent: int) -> int:
    """Input width of fc1: per_latent*A (chunk variant, 28 for the release) or Hc*A (global, 84)."""
    return per_latent * action_dim if variant == "chunk" else chunk_len * action_dim


def build_dit(dit_kwargs: dict[str, Any], *, action_in: int, variant: Variant) -> CosmosTransformer3DModel:
    """diffusers CosmosTransformer3DModel whose `time_embed` is an ActionCosmosEmbedding (action MLPs added)."""
    dit = CosmosTransformer3DModel(**dit_kwargs)
    old = dit.time_embed
    hidden = dit_kwargs["num_attention_heads"] * dit_kwargs["attention_head_dim"]
    new = ActionCosmosEmbedding(hidden, hidden, action_in, variant)
    # Keep the diffusers children (and their initial values) so the patched model equals the plain one
    # when the action embedding is zero.
    new.time_proj, new.t_embedder, new.norm = old.time_proj, old.t_embedder, old.norm
    dit.time_embed = new
    return dit


def zero_action_output_(dit: CosmosTransformer3DModel) -> None:
    """Zero both action MLPs' last layer: the AC DiT then computes exactly the base Video2World DiT."""
    emb = dit.time_embed
    for mlp in (emb.action_embedder_B_D, emb.action_embedder_B_3D):
        torch.nn.init.zeros_(mlp.fc2.weight)
        torch.nn.init.zeros_(mlp.fc2.bias)


def build_vae(vae_kwargs: dict[str, Any]) -> AutoencoderKLWan:
    """diffusers AutoencoderKLWan (default arguments = the Wan2.1 VAE)."""
    return AutoencoderKLWan(**vae_kwargs)


def load_vae(path: str, config_dir: str | None = None) -> AutoencoderKLWan:
    """A Wan2.1 VAE from a diffusers-format directory, or an original `Wan2.1_VAE.pth` / `tokenizer.pth` file.

    A single file is converted by diffusers' `from_single_file`; offline it needs `config_dir`, a local
    diffusers VAE config directory (e.g. the `vae` folder of Wan-AI/Wan2.1-T2V-1.3B-Diffusers).
    """
    from pathlib import Path

    from foresight_pl.errors import CheckpointError

    p = Path(path)
    if p.is_dir():
        return AutoencoderKLWan.from_pretrained(str(p), local_files_only=True)
    if not p.is_file():
        raise CheckpointError(f"VAE checkpoint {path} does not exist (expected a diffusers directory or a .pth file)")
    kwargs = {"config": config_dir, "local_files_only": True} if config_dir else {}
    return AutoencoderKLWan.from_single_file(str(p), **kwargs)
