"""Official-layout checkpoint files: key handling, strict loading, low-memory loading, named errors."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from foresight_pl.backbones.vjepa2.ac_predictor import ACPredictor
from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone
from foresight_pl.backbones.vjepa2.checkpoint import (
    clean_key,
    file_digest,
    load_encoder_checkpoint,
    load_predictor_checkpoint,
)
from foresight_pl.backbones.vjepa2.encoder import VJEPA2Encoder
from foresight_pl.errors import CheckpointError

FIXTURE = Path(__file__).parent / "fixtures" / "vjepa2_tiny_reference.pt"
OFFICIAL_KW = dict(
    preset="tiny_ref",
    predictor_preset="tiny_ref",
    action_dim=7,
    chunk_len=1,
    action_token="sum",
    use_state=True,
    state_dim=7,
    context_len=4,
)


@pytest.fixture(scope="module")
def ref() -> dict:
    return torch.load(FIXTURE, weights_only=False)


def official_layout(ref: dict) -> dict:
    """A file laid out like vitg.pt / vjepa2-ac-vitg.pt: DDP + wrapper prefixes, a stray pos_embed, extras."""
    enc = {"module.backbone." + k: v.clone() for k, v in ref["encoder_state_dict"].items()}
    enc["module.backbone.pos_embed"] = torch.randn(1, 16, 192)  # sin-cos table RoPE models ignore
    target = {"module.backbone." + k: v + 0.01 for k, v in ref["encoder_state_dict"].items()}
    pred = {"module." + k: v.clone() for k, v in ref["predictor_state_dict"].items()}
    opt = {"state": {0: {"step": torch.tensor(3.0), "exp_avg": torch.zeros(3)}}, "param_groups": [{"lr": 1e-4}]}
    return {
        "encoder": enc,
        "target_encoder": target,
        "predictor": pred,
        "opt": opt,
        "scaler": None,
        "epoch": 3,
        "loss": 0.25,
        "batch_size": 8,
        "world_size": 32,
        "lr": 4.25e-4,
    }


def save(obj: dict, path: Path) -> str:
    torch.save(obj, path)
    return str(path)


def test_clean_key_strips_every_prefix():
    assert clean_key("module.backbone.blocks.0.attn.qkv.weight") == "blocks.0.attn.qkv.weight"
    assert clean_key("module.predictor_blocks.3.norm1.bias") == "predictor_blocks.3.norm1.bias"


def test_official_layout_loads_strictly_and_reproduces_the_fixture(ref, tmp_path):
    path = save(official_layout(ref), tmp_path / "vjepa2-ac-vitg.pt")
    bb = VJEPA2Backbone(**OFFICIAL_KW, checkpoint=path, predictor_checkpoint=path)
    # Built on meta and filled by assign: nothing may be left on the meta device.
    assert not any(p.is_meta for p in bb.parameters())
    assert all(not p.requires_grad for p in bb.encoder.parameters())
    assert all(p.requires_grad for p in bb.predictor.parameters())
    assert bb.predictor.extrinsics_encoder is None  # the unused released layer is dropped by key handling
    tokens = bb.encode(ref["video"].permute(0, 2, 1, 3, 4))
    assert (tokens.flatten(1, 2) - ref["ac_encoded_frames_layernormed"]).abs().max() <= 1e-5
    pred = bb.predict(tokens, ref["actions"][:, :, None], ref["states"])
    expected = F.layer_norm(ref["predictor_output"], (192,))
    assert (pred.flatten(1, 2) - expected).abs().max() <= 1e-5


def test_target_encoder_key_selects_the_ema_weights(ref, tmp_path):
    path = save(official_layout(ref), tmp_path / "vitg.pt")
    bb = VJEPA2Backbone(**OFFICIAL_KW, checkpoint=path, checkpoint_key="target_encoder")
    w = ref["encoder_state_dict"]["blocks.0.attn.qkv.weight"] + 0.01
    torch.testing.assert_close(bb.encoder.blocks[0].attn.qkv.weight, w, rtol=0, atol=0)


def test_predictor_with_extrinsics_keeps_the_extrinsics_encoder(ref, tmp_path):
    ck = {"predictor": {"module." + k: v for k, v in ref["predictor_ext_state_dict"].items()}}
    path = save(ck, tmp_path / "ac_ext.pt")
    pred = ACPredictor.from_config("tiny_ref", embed_dim=192, grid_size=(4, 4), use_extrinsics=True)
    load_predictor_checkpoint(pred, path)
    with torch.no_grad():
        out = pred(ref["ac_encoded_frames_layernormed"], ref["actions"], ref["states"], ref["extrinsics"])
    assert (out - ref["predictor_ext_output"]).abs().max() <= 1e-5


def test_lightning_checkpoint_predictor_subtree(ref, tmp_path):
    sd = {"backbone.predictor." + k: v for k, v in ref["predictor_state_dict"].items()}
    sd["backbone.encoder.norm.weight"] = torch.ones(192)  # other sub-trees are not the predictor's
    path = save({"state_dict": sd, "epoch": 1, "global_step": 10}, tmp_path / "last.ckpt")
    bb = VJEPA2Backbone(**OFFICIAL_KW, predictor_checkpoint=path)
    w = ref["predictor_state_dict"]["predictor_proj.weight"]
    torch.testing.assert_close(bb.predictor.predictor_proj.weight, w, rtol=0, atol=0)


def test_missing_block_names_the_keys(ref, tmp_path):
    ck = official_layout(ref)
    ck["encoder"] = {k: v for k, v in ck["encoder"].items() if ".blocks.1." not in k}
    path = save(ck, tmp_path / "vitl.pt")
    with pytest.raises(CheckpointError) as err:
        VJEPA2Backbone(**OFFICIAL_KW, checkpoint=path)
    msg = str(err.value)
    assert "vitl.pt" in msg and "12 missing, 0 unexpected, 0 mis-shaped" in msg
    assert "blocks.1.norm1.weight" in msg and "(7 more)" in msg


def test_wrong_shape_names_key_and_shapes(ref, tmp_path):
    ck = official_layout(ref)
    ck["encoder"]["module.backbone.blocks.0.attn.qkv.weight"] = torch.zeros(576, 190)
    path = save(ck, tmp_path / "vith.pt")
    with pytest.raises(
        CheckpointError,
        match=r"1 mis-shaped.*blocks\.0\.attn\.qkv\.weight \(file \[576, 190\], "
        r"model \[576, 192\]\)",
    ):
        VJEPA2Backbone(**OFFICIAL_KW, checkpoint=path)


def test_wrong_preset_reports_mis_shaped_keys(ref, tmp_path):
    path = save(official_layout(ref), tmp_path / "vitg.pt")
    with pytest.raises(CheckpointError, match=r"28 mis-shaped.*patch_embed\.proj\.weight \(file \[192, 3, 2, 16, 16\]"):
        VJEPA2Backbone(preset="tiny", checkpoint=path)


def test_wrong_top_level_key_lists_what_was_found(ref, tmp_path):
    ck = official_layout(ref)
    ck["model"] = ck.pop("encoder")
    path = save(ck, tmp_path / "vitg-384.pt")
    with pytest.raises(CheckpointError, match=r"vitg-384\.pt.*no top-level key 'encoder'.*'model'"):
        VJEPA2Backbone(**OFFICIAL_KW, checkpoint=path)
    with pytest.raises(CheckpointError, match="must be one of"):
        VJEPA2Backbone(**OFFICIAL_KW, checkpoint=path, checkpoint_key="model")


def test_predictor_unexpected_and_missing_keys(ref, tmp_path):
    ck = official_layout(ref)
    ck["predictor"]["module.predictor_blocks.2.norm1.weight"] = torch.ones(128)  # a stale deeper build
    del ck["predictor"]["module.state_encoder.weight"]
    path = save(ck, tmp_path / "vjepa2-ac-vitg.pt")
    with pytest.raises(CheckpointError) as err:
        VJEPA2Backbone(**OFFICIAL_KW, predictor_checkpoint=path)
    msg = str(err.value)
    assert "1 missing, 1 unexpected" in msg
    assert "Missing: state_encoder.weight." in msg and "Unexpected: predictor_blocks.2.norm1.weight." in msg
    # A predictor built without the state token does not silently accept the state encoder either.
    path2 = save(official_layout(ref), tmp_path / "ac.pt")
    with pytest.raises(CheckpointError, match=r"Unexpected: state_encoder\.weight, state_encoder\.bias"):
        VJEPA2Backbone(**{**OFFICIAL_KW, "use_state": False}, predictor_checkpoint=path2)


def test_unreadable_and_absent_files(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        VJEPA2Backbone(checkpoint=str(tmp_path / "nope.pt"))
    bad = tmp_path / "garbage.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match=r"Cannot read checkpoint .*garbage\.pt"):
        VJEPA2Backbone(checkpoint=str(bad))
    listed = save({"encoder": [1, 2]}, tmp_path / "list.pt")
    with pytest.raises(CheckpointError, match="'encoder' is not a state dict"):
        VJEPA2Backbone(checkpoint=listed)


def test_file_digest_is_sha256(tmp_path):
    import hashlib

    f = tmp_path / "x.bin"
    f.write_bytes(b"abc" * 1000)
    assert file_digest(f) == hashlib.sha256(b"abc" * 1000).hexdigest()


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.mark.skipif(not Path("/proc/self/statm").exists(), reason="needs /proc to read the resident set size")
def test_loading_is_memory_mapped_not_copied(tmp_path):
    # ~60 MB of weights: building on meta + mmap + assign must not make the process hold a copy
    # (a plain torch.load + load_state_dict grows the RSS by the whole file, measured).
    with torch.device("meta"):
        meta = VJEPA2Encoder(embed_dim=384, depth=8, num_heads=6, mlp_hidden=1536)
    shapes = {k: v.shape for k, v in meta.state_dict().items()}
    path = save({"encoder": {k: torch.zeros(s) for k, s in shapes.items()}}, tmp_path / "big.pt")
    size = os.path.getsize(path)
    with torch.device("meta"):
        enc = VJEPA2Encoder(embed_dim=384, depth=8, num_heads=6, mlp_hidden=1536)
    before = _rss()
    load_encoder_checkpoint(enc, path)
    grown = _rss() - before
    assert size > 55e6 and not any(p.is_meta for p in enc.parameters())
    assert grown < 0.25 * size, f"loading a {size / 1e6:.0f} MB file grew the RSS by {grown / 1e6:.0f} MB"
    # Touching the weights faults the file's pages in: the parameters really are the mapped file.
    assert float(sum(p.sum() for p in enc.parameters())) == 0.0
