"""Numerical parity with the official V-JEPA 2 code on the shared tiny reference (specs/vjepa2.md §7).

The fixture was produced by facebookresearch/vjepa2 @ c2963a4; we load its state dicts key for key
(strict=True) and compare every output: fp32 within 1e-5, the fp64 recomputation within 1e-10.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from foresight_pl.backbones.vjepa2.ac_predictor import ACPredictor
from foresight_pl.backbones.vjepa2.encoder import VJEPA2Encoder
from foresight_pl.backbones.vjepa2.losses import ac_training_losses, normalize_tokens
from foresight_pl.backbones.vjepa2.rope import rotate_chunk, rotate_pairs

FIXTURE = Path(__file__).parent / "fixtures" / "vjepa2_tiny_reference.pt"
TOL = {torch.float32: 1e-5, torch.float64: 1e-10}
DTYPES = [torch.float32, torch.float64]


@pytest.fixture(scope="module")
def ref() -> dict:
    return torch.load(FIXTURE, weights_only=False)


def section(ref: dict, dtype: torch.dtype) -> dict:
    """The fp32 top level or the fp64 copy of inputs and outputs."""
    return ref if dtype == torch.float32 else ref["fp64"]


def cast(sd: dict, dtype: torch.dtype) -> dict:
    return {k: v.to(dtype) for k, v in sd.items()}


def maxdiff(a: torch.Tensor, b: torch.Tensor) -> float:
    assert a.shape == b.shape, (a.shape, b.shape)
    return (a - b).abs().max().item()


def build_encoder(ref: dict, dtype: torch.dtype) -> VJEPA2Encoder:
    kw = ref["config"]["encoder_kwargs"]
    enc = VJEPA2Encoder(
        embed_dim=kw["embed_dim"],
        depth=kw["depth"],
        num_heads=kw["num_heads"],
        mlp_hidden=int(kw["embed_dim"] * kw["mlp_ratio"]),
        img_size=kw["img_size"][0],
    ).to(dtype)
    result = enc.load_state_dict(cast(ref["encoder_state_dict"], dtype), strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    return enc.eval()


def build_predictor(ref: dict, dtype: torch.dtype, extrinsics: bool) -> ACPredictor:
    kw = ref["config"]["predictor_ext_kwargs" if extrinsics else "predictor_kwargs"]
    grid = kw["img_size"][0] // kw["patch_size"]
    pred = ACPredictor(
        embed_dim=kw["embed_dim"],
        predictor_embed_dim=kw["predictor_embed_dim"],
        depth=kw["depth"],
        num_heads=kw["num_heads"],
        mlp_ratio=kw["mlp_ratio"],
        action_dim=kw["action_embed_dim"],
        state_dim=kw["action_embed_dim"],
        extrinsics_dim=kw["action_embed_dim"] - 1,
        use_extrinsics=kw["use_extrinsics"],
        grid_size=(grid, grid),
    ).to(dtype)
    sd = ref["predictor_ext_state_dict" if extrinsics else "predictor_state_dict"]
    pred.load_state_dict(cast(sd, dtype), strict=True)
    return pred.eval()


@pytest.mark.parametrize("dtype", DTYPES)
def test_rope_unit_matches_official_rotate(ref, dtype):
    s = section(ref, dtype)
    out = rotate_chunk(s["rope_unit_x"], s["rope_unit_pos"])
    assert maxdiff(out, s["rope_unit_out"]) <= TOL[dtype]


def test_rope_negative_control_interleaved_layout_differs(ref):
    # The "corrected" interleaved frequency layout (V-JEPA 2.1) must NOT match: proves the test can fail.
    x, pos = ref["rope_unit_x"], ref["rope_unit_pos"]
    d = x.shape[-1]
    omega = 1.0 / 10000 ** (torch.arange(d // 2, dtype=x.dtype) / (d / 2))
    ang = (pos[:, None] * omega).repeat_interleave(2, dim=-1)
    wrong = x * ang.cos() + rotate_pairs(x) * ang.sin()
    assert maxdiff(wrong, ref["rope_unit_out"]) > 1e-3


@pytest.mark.parametrize("dtype", DTYPES)
def test_encoder_outputs(ref, dtype):
    s = section(ref, dtype)
    enc = build_encoder(ref, dtype)
    with torch.no_grad():
        assert maxdiff(enc(s["video"]), s["encoder_output"]) <= TOL[dtype]
        masked = enc(s["video"], masks=s["encoder_mask_keep_idx"])
        assert maxdiff(masked, s["encoder_output_masked"]) <= TOL[dtype]
        assert maxdiff(enc.forward_frames(s["image_input"]), s["encoder_output_image"]) <= TOL[dtype]


@pytest.mark.parametrize("dtype", DTYPES)
def test_ac_per_frame_encodings(ref, dtype):
    s = section(ref, dtype)
    enc = build_encoder(ref, dtype)
    video = s["video"]  # (B, 3, T, H, W)
    b, t = video.shape[0], video.shape[2]
    with torch.no_grad():
        frames = video.permute(0, 2, 1, 3, 4).flatten(0, 1)
        h = F.layer_norm(enc.forward_frames(frames), (enc.embed_dim,)).reshape(b, -1, enc.embed_dim)
    assert h.shape[1] == t * 16
    assert maxdiff(h, s["ac_encoded_frames_layernormed"]) <= TOL[dtype]


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("extrinsics", [False, True])
def test_predictor_outputs(ref, dtype, extrinsics):
    s = section(ref, dtype)
    pred = build_predictor(ref, dtype, extrinsics)
    h = s["ac_encoded_frames_layernormed"]
    with torch.no_grad():
        out = pred(h, s["actions"], s["states"], s["extrinsics"] if extrinsics else None)
        # The 4-D (B, T, N, D) layout gives the same numbers as the reference's flat (B, T*N, D).
        out4 = pred(
            h.view(h.shape[0], -1, 16, h.shape[-1]), s["actions"], s["states"], s["extrinsics"] if extrinsics else None
        )
    expected = s["predictor_ext_output" if extrinsics else "predictor_output"]
    assert maxdiff(out, expected) <= TOL[dtype]
    assert maxdiff(out4.flatten(1, 2), expected) <= TOL[dtype]


def test_extrinsics_change_the_output(ref):
    # Negative control: the extrinsics token is really used (else both fixture outputs could match by luck).
    s = section(ref, torch.float32)
    pred = build_predictor(ref, torch.float32, True)
    with torch.no_grad():
        a = pred(s["ac_encoded_frames_layernormed"], s["actions"], s["states"], s["extrinsics"])
        b = pred(s["ac_encoded_frames_layernormed"], s["actions"], s["states"], s["extrinsics"] * 0)
    assert maxdiff(a, b) > 1e-3


@pytest.mark.parametrize("dtype", DTYPES)
def test_training_tensors_and_losses(ref, dtype):
    s = section(ref, dtype)
    pred = build_predictor(ref, dtype, False)
    b = s["video"].shape[0]
    h = s["ac_encoded_frames_layernormed"].view(b, -1, 16, 192)

    def step(z, a, st, e):
        return normalize_tokens(pred(z, a, st, e))

    with torch.no_grad():
        out = ac_training_losses(step, h, s["actions"][:, :-1], s["states"], rollout_steps=2)
    assert maxdiff(out["z_tf"].flatten(1, 2), s["train_z_tf"]) <= TOL[dtype]
    assert maxdiff(out["z_ar"].flatten(1, 2), s["train_z_ar"]) <= TOL[dtype]
    # The reference names them jloss (teacher forcing) and sloss (rollout).
    assert abs(out["loss_tf"].item() - s["train_jloss"].item()) <= TOL[dtype]
    assert abs(out["loss_ar"].item() - s["train_sloss"].item()) <= TOL[dtype]
    assert abs(out["loss"].item() - (s["train_jloss"] + s["train_sloss"]).item()) <= 2 * TOL[dtype]
    assert out["loss_ar_steps"].mean().item() == pytest.approx(out["loss_ar"].item(), abs=TOL[dtype])
