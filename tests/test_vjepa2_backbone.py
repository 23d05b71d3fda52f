"""VJEPA2Backbone: presets and sizes, registration, shapes, token space, preprocessing, input errors."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from foresight_pl.backbones.vjepa2.ac_predictor import ACPredictor
from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone
from foresight_pl.backbones.vjepa2.encoder import VJEPA2Encoder
from foresight_pl.backbones.vjepa2.preprocess import IMAGENET_MEAN, IMAGENET_STD, preprocess_frames
from foresight_pl.errors import ConfigError, DataError
from foresight_pl.registry import BACKBONES

FIXTURE = Path(__file__).parent / "fixtures" / "vjepa2_tiny_reference.pt"


def n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize(
    ("preset", "expected"),
    [
        ("vit_large", 303_885_312),
        ("vit_huge", 631_648_000),
        ("vit_giant", 1_012_173_952),
        ("vit_giant_384", 1_012_173_952),
    ],
)
def test_encoder_sizes_on_meta_device(preset, expected):
    with torch.device("meta"):
        enc = VJEPA2Encoder.from_config(preset)
    assert n_params(enc) == expected
    # 484 tensors for ViT-g (spec §4.4): patch embed 2 + 12 per block + final norm 2.
    assert len(enc.state_dict()) == 2 + 12 * len(enc.blocks) + 2


def test_vit_giant_shapes_match_the_released_layout():
    with torch.device("meta"):
        enc = VJEPA2Encoder.from_config("vit_giant")
    sd = enc.state_dict()
    assert enc.num_heads == 22 and enc.head_dim == 64
    assert tuple(sd["patch_embed.proj.weight"].shape) == (1408, 3, 2, 16, 16)
    assert tuple(sd["blocks.39.attn.qkv.weight"].shape) == (4224, 1408)
    assert tuple(sd["blocks.39.mlp.fc1.weight"].shape) == (6144, 1408)


def test_ac_predictor_size_on_meta_device():
    with torch.device("meta"):
        pred = ACPredictor.from_config("ac_vitg", embed_dim=1408)
    assert n_params(pred) == 305_220_992
    assert len(pred.state_dict()) == 300
    assert tuple(pred.state_dict()["extrinsics_encoder.weight"].shape) == (1024, 6)


def test_registered_as_vjepa2_entry_point():
    assert "vjepa2" in BACKBONES.names()
    assert BACKBONES.get("vjepa2") is VJEPA2Backbone


def test_shapes_and_frozen_encoder():
    bb = VJEPA2Backbone.tiny_for_tests()
    assert (bb.feature_dim, bb.tokens_per_frame, bb.image_size) == (96, 16, (64, 64))
    assert all(not p.requires_grad for p in bb.encoder.parameters())
    bb.train()
    assert not bb.encoder.training and bb.predictor.training
    frames = torch.randint(0, 256, (2, 3, 64, 64, 3), dtype=torch.uint8)
    chunks = torch.randn(2, 3, bb.chunk_len, bb.action_dim)
    states = torch.randn(2, 3, bb.state_dim)
    tokens = bb.encode(frames)
    assert tokens.shape == (2, 3, 16, 96)
    # Token space = non-affine layer norm: zero mean, unit variance per token.
    assert tokens.mean(-1).abs().max() < 1e-5
    assert (tokens.var(-1, unbiased=False) - 1).abs().max() < 1e-3
    pred = bb.predict(tokens, chunks, states)
    assert pred.shape == tokens.shape and pred.mean(-1).abs().max() < 1e-5
    feats = bb.features(frames, chunks, states)
    assert set(feats) == {"hidden", "predicted"}
    torch.testing.assert_close(feats["hidden"], tokens[:, -1].mean(1))
    torch.testing.assert_close(feats["predicted"], pred[:, -1].mean(1))
    # The monitor path: encode one new frame at a time into a ring buffer, then features over the window.
    ring = torch.stack([bb.encode_frame(frames[:, i]) for i in range(3)], dim=1)
    torch.testing.assert_close(ring, tokens)
    feats2 = bb.features_from_tokens(ring, chunks, states)
    torch.testing.assert_close(feats2["predicted"], feats["predicted"])


@pytest.mark.parametrize(("dtype", "tol"), [(torch.float32, 1e-5), (torch.float64, 1e-10)])
def test_backbone_api_reproduces_the_fixture(dtype, tol):
    ref = torch.load(FIXTURE, weights_only=False)
    s = ref if dtype == torch.float32 else ref["fp64"]
    bb = VJEPA2Backbone(
        preset="tiny_ref",
        predictor_preset="tiny_ref",
        action_dim=7,
        chunk_len=1,
        action_token="sum",
        use_state=True,
        state_dim=7,
        context_len=4,
    )
    bb.encoder.load_state_dict(ref["encoder_state_dict"], strict=True)
    sd = {k: v for k, v in ref["predictor_state_dict"].items() if not k.startswith("extrinsics_encoder.")}
    bb.predictor.load_state_dict(sd, strict=True)
    bb.to(dtype)
    frames = s["video"].permute(0, 2, 1, 3, 4)  # (B, K, 3, H, W)
    tokens = bb.encode(frames)
    assert tokens.dtype == dtype
    expected = s["ac_encoded_frames_layernormed"].view(2, 4, 16, 192)
    assert (tokens - expected).abs().max() <= tol
    # "sum" over a 1-action chunk is the official 7-D action itself.
    pred = bb.predict(tokens, s["actions"][:, :, None], s["states"])
    expected_pred = F.layer_norm(s["predictor_output"], (192,)).view(2, 4, 16, 192)
    assert (pred - expected_pred).abs().max() <= tol
    out = bb.training_losses(tokens, s["actions"][:, :-1, None], s["states"], rollout_steps=2)
    assert (out["z_tf"].flatten(1, 2) - s["train_z_tf"]).abs().max() <= tol
    assert (out["z_ar"].flatten(1, 2) - s["train_z_ar"]).abs().max() <= tol
    assert abs(out["loss_tf"].item() - s["train_jloss"].item()) <= tol
    assert abs(out["loss_ar"].item() - s["train_sloss"].item()) <= tol
    feats = bb.features(frames, s["actions"][:, :, None], s["states"])
    assert (feats["predicted"] - expected_pred[:, -1].mean(1)).abs().max() <= tol


def test_action_tokens_flatten_and_sum():
    flat = VJEPA2Backbone(preset="tiny", predictor_preset="tiny", action_dim=2, chunk_len=3)
    summ = VJEPA2Backbone(
        preset="tiny", predictor_preset="tiny", action_dim=2, chunk_len=3, action_token="sum", exec_horizon=2
    )
    chunks = torch.arange(12.0).view(1, 2, 3, 2)
    assert flat.predictor.action_encoder.in_features == 6
    assert summ.predictor.action_encoder.in_features == 2
    torch.testing.assert_close(flat.action_vectors(chunks), chunks.flatten(-2))
    # Only the first exec_horizon=2 actions of each chunk are executed: [0,1]+[2,3], [6,7]+[8,9].
    torch.testing.assert_close(summ.action_vectors(chunks), torch.tensor([[[2.0, 4.0], [14.0, 16.0]]]))
    assert flat.predictor.state_encoder is None and flat.predictor.cond_tokens == 1


def test_preprocess_resize_crop_normalise():
    frames = torch.zeros(1, 2, 64, 96, 3, dtype=torch.uint8)
    frames[..., 16:80, 0] = 255  # the centre 64 columns red, the borders black
    out = preprocess_frames(frames, size=64)
    assert out.shape == (1, 2, 3, 64, 64)
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    expected = (torch.tensor([1.0, 0.0, 0.0]).view(3, 1, 1) - mean) / std
    torch.testing.assert_close(out[0, 0], expected.expand(3, 64, 64))
    # Hub eval transform: short side 64 -> int(64 * 256/224) = 73, then the centre 64x64.
    down = preprocess_frames(torch.full((1, 128, 128, 3), 128, dtype=torch.uint8), 64, crop_ratio=224 / 256)
    torch.testing.assert_close(down, ((128 / 255 - mean) / std).expand(1, 3, 64, 64))


def test_bad_inputs_raise_named_errors():
    bb = VJEPA2Backbone.tiny_for_tests()
    tokens = torch.randn(1, 2, 16, 96)
    with pytest.raises(DataError, match=r"chunk_len=3, action_dim=4"):
        bb.predict(tokens, torch.randn(1, 2, 5, 4), torch.randn(1, 2, 5))
    with pytest.raises(DataError, match=r"states \(B=1, K=2, state_dim=5\), found None"):
        bb.predict(tokens, torch.randn(1, 2, 3, 4), None)
    with pytest.raises(DataError, match=r"N=16, D=96"):
        bb.predict(torch.randn(1, 2, 9, 96), torch.randn(1, 2, 3, 4), torch.randn(1, 2, 5))
    with pytest.raises(DataError, match=r"3, 64, 64"):
        bb.encode(torch.randn(1, 2, 3, 32, 32))
    with pytest.raises(DataError, match="context_len=4"):
        bb.features_from_tokens(torch.randn(1, 5, 16, 96), torch.randn(1, 5, 3, 4), torch.randn(1, 5, 5))
    with pytest.raises(ConfigError, match="rollout_steps"):
        bb.training_losses(tokens, torch.randn(1, 1, 3, 4), torch.randn(1, 2, 5), rollout_steps=2)
    with pytest.raises(ConfigError, match="Unknown V-JEPA 2 encoder preset 'vit_gaint'"):
        VJEPA2Backbone(preset="vit_gaint")
    with pytest.raises(ConfigError, match="state_dim"):
        VJEPA2Backbone(use_state=True)
    with pytest.raises(ConfigError, match="action_token"):
        VJEPA2Backbone(action_token="mean")
    with pytest.raises(ConfigError, match=r"head dim 21\.3"):
        VJEPA2Backbone(predictor_width=64, predictor_heads=3)


def test_lightning_style_config_builds_the_backbone():
    # LightningCLI configs say backbone: {class_path: ..., init_args: {...}}; jsonargparse checks the types.
    from jsonargparse import ArgumentError, ArgumentParser

    from foresight_pl.backbones.base import Backbone

    parser = ArgumentParser(exit_on_error=False)
    parser.add_subclass_arguments(Backbone, "backbone")
    path = "foresight_pl.backbones.vjepa2.backbone.VJEPA2Backbone"
    cfg = parser.parse_object(
        {
            "backbone": {
                "class_path": path,
                "init_args": {
                    "preset": "tiny",
                    "action_dim": 7,
                    "chunk_len": 2,
                    "action_token": "sum",
                    "exec_horizon": 1,
                },
            }
        }
    )
    bb = parser.instantiate(cfg).backbone
    assert isinstance(bb, VJEPA2Backbone)
    assert (bb.action_dim, bb.chunk_len, bb.exec_horizon, bb.predictor.action_encoder.in_features) == (7, 2, 1, 7)
    desc = bb.describe()
    assert desc["class_path"] == path and desc["init_args"]["action_token"] == "sum"
    # The description rebuilds the same architecture.
    again = VJEPA2Backbone(**desc["init_args"])
    assert {k: v.shape for k, v in again.state_dict().items()} == {k: v.shape for k, v in bb.state_dict().items()}
    with pytest.raises(ArgumentError, match="action_token"):
        parser.parse_object({"backbone": {"class_path": path, "init_args": {"action_token": "mean"}}})


@pytest.mark.parametrize("width", [96, 128])
def test_copy_last_init_predicts_the_input_frame(width):
    torch.manual_seed(0)
    bb = VJEPA2Backbone(
        preset="tiny",
        predictor_width=width,
        predictor_heads=width // 32,
        use_state=True,
        state_dim=4,
        predictor_init="copy_last",
    )
    tokens = F.layer_norm(torch.randn(2, 5, bb.tokens_per_frame, bb.feature_dim), (bb.feature_dim,))
    chunks, states = torch.randn(2, 5, 8, 4), torch.randn(2, 5, 4)
    pred = bb.predict(tokens, chunks, states)
    # Output step t is frame t itself, whatever the actions and states: the copy-last-frame predictor.
    torch.testing.assert_close(pred, tokens, atol=2e-5, rtol=0)
    out = bb.training_losses(tokens, chunks, states, rollout_steps=2)
    err_copy = (tokens[:, :-1] - tokens[:, 1:]).abs().mean() + (tokens[:, :1] - tokens[:, 1:3]).abs().mean()
    assert out["loss"].item() == pytest.approx(err_copy.item(), abs=1e-5)
    # Only the branch outputs start at zero; the rest keeps the random init, so every block gets gradients.
    out["loss"].backward()
    for block in bb.predictor.predictor_blocks:
        assert block.attn.proj.weight.grad.abs().sum() > 0 and block.mlp.fc2.weight.grad.abs().sum() > 0
        assert block.attn.qkv.weight.std() > 0.01


def test_copy_last_init_errors():
    with pytest.raises(ConfigError, match="width 64 < encoder width 96"):
        VJEPA2Backbone(preset="tiny", predictor_init="copy_last")
    with pytest.raises(ConfigError, match="cannot be combined with predictor_checkpoint"):
        VJEPA2Backbone(
            preset="tiny",
            predictor_width=96,
            predictor_heads=3,
            predictor_init="copy_last",
            predictor_checkpoint="ac.pt",
        )
    with pytest.raises(ConfigError, match="'random' or 'copy_last', found 'identity'"):
        VJEPA2Backbone(preset="tiny", predictor_init="identity")
