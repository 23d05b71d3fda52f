"""Further configurations against the official modules (cc-vjepa2, a test-only oracle), plus bf16 and
activation checkpointing. The oracle is only imported here; our code never uses it."""

from __future__ import annotations

from functools import partial

import pytest
import torch
from torch import nn

from foresight_pl.backbones.vjepa2.ac_predictor import ACPredictor
from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone
from foresight_pl.backbones.vjepa2.encoder import VJEPA2Encoder

official_vit = pytest.importorskip("vjepa2.models.vision_transformer", reason="cc-vjepa2 (dev extra) is the oracle")
official_ac = pytest.importorskip("vjepa2.models.ac_predictor")

LN6 = partial(nn.LayerNorm, eps=1e-6)


def perturb(module: nn.Module, seed: int) -> None:
    """Make biases and norms non-trivial (as the fixture does), so every parameter matters."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            if "norm" in name and name.endswith("weight"):
                p.copy_(1 + 0.1 * torch.randn(p.shape, generator=gen))
            else:
                p.add_(0.02 * torch.randn(p.shape, generator=gen))


@pytest.mark.parametrize(
    ("dim", "heads", "frames", "height", "width"),
    [
        (160, 2, 6, 48, 80),  # hd 80 as ViT-H: RoPE chunks 26/26/26 + 2, non-square 3x5 grid, 3 tubelets
        (96, 2, 4, 32, 64),  # hd 48: chunks 16/16/16, no unrotated tail
    ],
)
def test_encoder_matches_official_on_random_configs(dim, heads, frames, height, width):
    torch.manual_seed(0)
    theirs = official_vit.VisionTransformer(
        img_size=(height, width),
        patch_size=16,
        num_frames=frames,
        tubelet_size=2,
        embed_dim=dim,
        depth=2,
        num_heads=heads,
        mlp_ratio=4.0,
        qkv_bias=True,
        norm_layer=LN6,
        use_sdpa=True,
        use_rope=True,
    ).eval()
    perturb(theirs, 1)
    ours = VJEPA2Encoder(embed_dim=dim, depth=2, num_heads=heads, mlp_hidden=4 * dim).eval()
    ours.load_state_dict(theirs.state_dict(), strict=True)
    gen = torch.Generator().manual_seed(2)
    video = torch.randn(2, 3, frames, height, width, generator=gen)
    n = (frames // 2) * (height // 16) * (width // 16)
    keep = torch.stack([torch.randperm(n, generator=gen)[: n // 3].sort().values for _ in range(2)])
    with torch.no_grad():
        assert (ours(video) - theirs(video)).abs().max() <= 1e-5
        assert (ours(video, masks=keep) - theirs(video, masks=[keep])).abs().max() <= 1e-5


@pytest.mark.parametrize("use_extrinsics", [False, True])
def test_predictor_matches_official_on_a_random_config(use_extrinsics):
    # 3x3 grid (48 px), 5 steps, width 96 with 2 heads (hd 48), 3 blocks, 5-D actions (extrinsics 4-D).
    torch.manual_seed(3)
    theirs = official_ac.VisionTransformerPredictorAC(
        img_size=(48, 48),
        patch_size=16,
        num_frames=16,
        tubelet_size=2,
        embed_dim=80,
        predictor_embed_dim=96,
        depth=3,
        num_heads=2,
        mlp_ratio=4.0,
        qkv_bias=True,
        norm_layer=LN6,
        is_frame_causal=True,
        use_rope=True,
        action_embed_dim=5,
        use_extrinsics=use_extrinsics,
    ).eval()
    perturb(theirs, 4)
    ours = ACPredictor(
        embed_dim=80,
        predictor_embed_dim=96,
        depth=3,
        num_heads=2,
        action_dim=5,
        state_dim=5,
        extrinsics_dim=4,
        use_extrinsics=use_extrinsics,
        grid_size=(3, 3),
    ).eval()
    ours.load_state_dict(theirs.state_dict(), strict=True)
    gen = torch.Generator().manual_seed(5)
    b, t = 2, 5
    x = torch.nn.functional.layer_norm(torch.randn(b, t * 9, 80, generator=gen), (80,))
    a, s = 0.1 * torch.randn(b, t, 5, generator=gen), 0.5 * torch.randn(b, t, 5, generator=gen)
    e = 0.5 * torch.randn(b, t, 4, generator=gen)
    with torch.no_grad():
        diff = (ours(x, a, s, e) - theirs(x, a, s, e)).abs().max()
    assert diff <= 1e-5


def test_predictor_runs_past_the_reference_mask_capacity():
    # The reference slices a mask built for num_frames // 2 steps; ours builds it for any length.
    pred = ACPredictor(
        embed_dim=32,
        predictor_embed_dim=32,
        depth=1,
        num_heads=1,
        action_dim=2,
        state_dim=None,
        extrinsics_dim=None,
        grid_size=(1, 1),
    ).eval()
    x = torch.randn(1, 40, 1, 32)
    with torch.no_grad():
        full = pred(x, torch.randn(1, 40, 2))
        assert full.shape == (1, 40, 1, 32)


def test_bf16_autocast_is_close_to_fp32():
    torch.manual_seed(0)
    bb = VJEPA2Backbone.tiny_for_tests().eval()
    frames = torch.randint(0, 256, (2, 3, 64, 64, 3), dtype=torch.uint8)
    chunks, states = torch.randn(2, 3, 3, 4), torch.randn(2, 3, 5)
    with torch.no_grad():
        tok32 = bb.encode(frames)
        pred32 = bb.predict(tok32, chunks, states)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            tok16 = bb.encode(frames)
            pred16 = bb.predict(tok16, chunks, states)
    assert torch.isfinite(tok16).all() and torch.isfinite(pred16).all()
    # Layer-normed tokens are O(1): bf16 (8-bit mantissa) through 2 blocks stays within a few 1e-2.
    assert (tok16.float() - tok32).abs().mean() < 2e-2
    assert (pred16.float() - pred32).abs().mean() < 5e-2
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = bb.training_losses(tok32, chunks, states)
    out["loss"].backward()
    assert all(torch.isfinite(p.grad).all() for p in bb.predictor.parameters() if p.grad is not None)


def test_activation_checkpointing_gives_the_same_gradients():
    torch.manual_seed(0)
    plain = VJEPA2Backbone.tiny_for_tests()
    ckpt = VJEPA2Backbone(
        preset="tiny",
        predictor_preset="tiny",
        action_dim=4,
        chunk_len=3,
        use_state=True,
        state_dim=5,
        context_len=4,
        activation_checkpointing=True,
    )
    ckpt.load_state_dict(plain.state_dict())
    tokens = plain.encode(torch.randint(0, 256, (2, 4, 64, 64, 3), dtype=torch.uint8))
    chunks, states = torch.randn(2, 3, 3, 4), torch.randn(2, 4, 5)
    grads = []
    for bb in (plain, ckpt):
        bb.train()
        bb.training_losses(tokens, chunks, states)["loss"].backward()
        grads.append({n: p.grad.clone() for n, p in bb.predictor.named_parameters()})
    for name, g in grads[0].items():
        torch.testing.assert_close(grads[1][name], g, rtol=1e-5, atol=1e-7, msg=name)
