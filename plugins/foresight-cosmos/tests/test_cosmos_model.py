"""Spec test (3): the action patch on diffusers' Cosmos DiT (zero actions = plain diffusers, 5-D = 1-D timestep)."""

from __future__ import annotations

import torch
from diffusers import CosmosTransformer3DModel

from foresight_cosmos.action import ActionCosmosEmbedding
from foresight_cosmos.model import build_dit, zero_action_output_
from foresight_cosmos.presets import dit_preset

T, H, W = 3, 8, 8


def _inputs(n=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 16, T, H, W, generator=g)
    ctx = torch.randn(n, 1, 64, generator=g)
    cond = torch.zeros(n, 1, T, H, W)
    cond[:, :, 0] = 1
    return x, ctx, cond, torch.zeros(1, 1, H, W)


def _patched_and_plain(variant="chunk"):
    torch.manual_seed(0)
    dit = build_dit(dit_preset("tiny"), action_in=16, variant=variant)
    plain = CosmosTransformer3DModel(**dit_preset("tiny"))
    missing, unexpected = plain.load_state_dict(dit.state_dict(), strict=False)
    return dit, plain, missing, unexpected


def test_patched_time_embedding_keeps_diffusers_keys_and_adds_eight_action_keys():
    dit, _plain, missing, unexpected = _patched_and_plain()
    assert isinstance(dit.time_embed, ActionCosmosEmbedding)
    assert missing == []
    assert sorted(unexpected) == sorted(
        f"time_embed.action_embedder_B_{d}.fc{i}.{p}" for d in ("D", "3D") for i in (1, 2) for p in ("weight", "bias")
    )
    # The official sizes: fc1 (4D, in), fc2 (D) and (3D) for D = 32.
    emb = dit.time_embed
    assert emb.action_embedder_B_D.fc1.weight.shape == (128, 16) and emb.action_embedder_B_3D.fc2.weight.shape == (
        96,
        128,
    )


def test_zero_action_output_equals_plain_diffusers_and_actions_change_it():
    dit, plain, _, _ = _patched_and_plain()
    zero_action_output_(dit)
    x, ctx, cond, pad = _inputs()
    sigma = torch.tensor([0.3, 0.8])
    rows = torch.randn(2, 2, 16)
    with torch.no_grad():
        ref = plain(x, sigma, ctx, condition_mask=cond, padding_mask=pad, return_dict=False)[0]
        t5 = sigma.view(2, 1, 1, 1, 1).expand(2, 1, T, 1, 1)
        with dit.time_embed.conditioned(rows, T):
            out = dit(x, t5, ctx, condition_mask=cond, padding_mask=pad, return_dict=False)[0]
        # 5-D shared sigma path == 1-D path (no actions set: plain embedding).
        out1 = dit(x, sigma, ctx, condition_mask=cond, padding_mask=pad, return_dict=False)[0]
    assert (out - ref).abs().max().item() <= 1e-6
    assert (out1 - ref).abs().max().item() <= 1e-6
    torch.nn.init.normal_(dit.time_embed.action_embedder_B_D.fc2.weight, std=0.5)
    with torch.no_grad(), dit.time_embed.conditioned(rows, T):
        moved = dit(x, t5, ctx, condition_mask=cond, padding_mask=pad, return_dict=False)[0]
    assert (moved - ref).abs().max().item() > 1e-3


def test_chunk_variant_gives_latent_zero_no_action_and_global_broadcasts():
    dit, _, _, _ = _patched_and_plain("chunk")
    rows = torch.randn(2, 2, 16)
    e_d, e_3d = dit.time_embed.action_embeddings(rows, T)
    assert e_d.shape == (2, T, 32) and e_3d.shape == (2, T, 96)
    assert torch.equal(e_d[:, 0], torch.zeros(2, 32)) and torch.equal(e_3d[:, 0], torch.zeros(2, 96))
    torch.testing.assert_close(e_d[:, 1:], dit.time_embed.action_embedder_B_D(rows))
    glob, _, _, _ = _patched_and_plain("global")
    g_d, _ = glob.time_embed.action_embeddings(torch.randn(2, 1, 16), T)
    assert torch.equal(g_d[:, 0], g_d[:, 2]) and g_d[:, 0].abs().sum() > 0


def test_per_frame_embedding_order_is_sample_major():
    # Sample 1's actions must only move sample 1's output (b-major flattening matches the DiT's view).
    dit, _, _, _ = _patched_and_plain()
    x, ctx, cond, pad = _inputs()
    t5 = torch.full((2, 1, T, 1, 1), 0.5)
    rows = torch.randn(2, 2, 16)
    rows2 = rows.clone()
    rows2[1] += 1.0
    with torch.no_grad():
        with dit.time_embed.conditioned(rows, T):
            a = dit(x, t5, ctx, condition_mask=cond, padding_mask=pad, return_dict=False)[0]
        with dit.time_embed.conditioned(rows2, T):
            b = dit(x, t5, ctx, condition_mask=cond, padding_mask=pad, return_dict=False)[0]
    assert torch.equal(a[0], b[0]) and (a[1] - b[1]).abs().max() > 1e-4
