"""Spec tests (1), (2), (7): shapes of encode / predict / features, VAE causality, 16-D finite features, contract."""

from __future__ import annotations

import pytest
import torch

from foresight_pl.errors import ConfigError, DataError
from foresight_pl.registry import BACKBONES
from foresight_pl.testing import check_backbone_contract


def test_registered_under_cosmos_ac():
    from foresight_cosmos.backbone import CosmosACBackbone

    assert BACKBONES.get("cosmos_ac") is CosmosACBackbone


def test_shapes_of_encode_predict_features(tiny):
    raw = torch.randint(0, 256, (2, 3, 48, 56, 3), dtype=torch.uint8)  # other camera size: resized to 64x64
    chunks = torch.randn(2, 3, 8, 4)
    with torch.no_grad():
        frames = tiny.preprocess(raw)
        assert frames.shape == (2, 3, 3, 64, 64) and frames.min() >= -1 and frames.max() <= 1
        tokens = tiny.encode(frames)
        assert tokens.shape == (2, 3, 64, 16)  # 8x8 latent positions x 16 channels
        assert torch.equal(tiny.encode(raw), tokens)  # raw uint8 goes through preprocess
        pred = tiny.predict(tokens, chunks)
        assert pred.shape == (2, 3, 64, 16)
        feats = tiny.features(raw, chunks)
    for key in ("hidden", "predicted"):
        assert feats[key].shape == (2, 16) and torch.isfinite(feats[key]).all()
    # hidden = pooled latent of the last frame; predicted = pooled last-step prediction.
    torch.testing.assert_close(feats["hidden"], tokens[:, -1].mean(1))
    torch.testing.assert_close(feats["predicted"], pred[:, -1].mean(1), rtol=1e-5, atol=1e-6)


def test_vae_is_causal_one_frame_encode_equals_latent_zero(tiny):
    gen = torch.Generator().manual_seed(1)
    clip = torch.rand(2, 3, 9, 64, 64, generator=gen) * 2 - 1  # 1 + 4*2 frames -> 3 latent frames
    with torch.no_grad():
        full = tiny.encode_video(clip)
        alone = tiny.encode_video(clip[:, :, :1])
    assert full.shape == (2, 16, 3, 8, 8) and alone.shape == (2, 16, 1, 8, 8)
    assert (full[:, :, :1] - alone).abs().max().item() <= 1e-6
    # ... and the later latents do depend on the later frames (the check is not vacuous).
    clip2 = clip.clone()
    clip2[:, :, 5:] = -clip2[:, :, 5:]
    with torch.no_grad():
        full2 = tiny.encode_video(clip2)
    assert torch.equal(full2[:, :, 0], full[:, :, 0]) and (full2[:, :, 2] - full[:, :, 2]).abs().max() > 1e-4


def test_latent_normalisation_uses_the_wan_constants(tiny):
    mean = torch.tensor(tiny.encoder.config.latents_mean)
    assert mean.shape == (16,) and abs(mean[0].item() - (-0.7571)) < 1e-4  # Wan2.1 channel 0
    x = torch.rand(1, 3, 1, 64, 64) * 2 - 1
    with torch.no_grad():
        mu = tiny.encoder.encode(x).latent_dist.mean
        z = tiny.encode_video(x)
    std = torch.tensor(tiny.encoder.config.latents_std).view(1, -1, 1, 1, 1)
    torch.testing.assert_close(z, (mu - mean.view(1, -1, 1, 1, 1)) / std)


def test_backbone_contract_with_raw_and_preprocessed_frames(tiny):
    leaks = check_backbone_contract(tiny, steps=3)
    assert max(leaks.values()) <= 1e-5


def test_bad_inputs_name_what_was_expected(tiny):
    with pytest.raises(DataError, match=r"chunk_len, action_dim"):
        tiny.predict(torch.zeros(1, 2, 64, 16), torch.zeros(1, 2, 7, 4))
    with pytest.raises(DataError, match=r"N=64, D=16"):
        tiny.predict(torch.zeros(1, 2, 63, 16), torch.zeros(1, 2, 8, 4))
    from foresight_cosmos.backbone import CosmosACBackbone

    with pytest.raises(ConfigError, match="multiple of actions_per_latent"):
        CosmosACBackbone(action_dim=4, chunk_len=6)
    with pytest.raises(ConfigError, match="solver"):
        CosmosACBackbone(action_dim=4, chunk_len=8, solver="ddim")
