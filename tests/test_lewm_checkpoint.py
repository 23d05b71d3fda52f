"""Official LeWM `*_weights.ckpt` files load by the rename table; pickled `*_object.ckpt` files are refused.

The fixture is built here from the published layout (key names and shapes of the official modules, spec §2):
the encoder is a real Hugging Face `ViTModel` state dict, so the ViT is checked numerically against it.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from foresight_pl.backbones.lewm import LeWMBackbone
from foresight_pl.errors import CheckpointError

transformers = pytest.importorskip("transformers")

D, DEPTH, HEADS, MLP, PATCH, IMG = 32, 1, 2, 64, 8, 32  # the `tiny` preset
P_DEPTH, P_HEADS, P_HEAD_DIM, P_MLP, HIDDEN, CTX, A_IN, SMOOTH = 1, 2, 16, 64, 64, 3, 12, 10


def _hf_vit() -> torch.nn.Module:
    cfg = transformers.ViTConfig(
        hidden_size=D,
        num_hidden_layers=DEPTH,
        num_attention_heads=HEADS,
        intermediate_size=MLP,
        image_size=IMG,
        patch_size=PATCH,
        hidden_act="gelu",
        layer_norm_eps=1e-12,
    )
    torch.manual_seed(3)
    return transformers.ViTModel(cfg, add_pooling_layer=True).eval()


def _official_state(vit: torch.nn.Module) -> dict[str, torch.Tensor]:
    """A LeWM Lightning state dict in the official naming (model.* + SIGReg's buffers), random tensors."""
    g = torch.Generator().manual_seed(7)

    def r(*shape):
        return torch.randn(*shape, generator=g) * 0.2

    s = {f"model.encoder.{k}": v.clone() for k, v in vit.state_dict().items()}  # includes pooler.dense.*
    for m in ("projector", "pred_proj"):
        s |= {
            f"model.{m}.net.0.weight": r(HIDDEN, D),
            f"model.{m}.net.0.bias": r(HIDDEN),
            f"model.{m}.net.1.weight": 1 + r(HIDDEN),
            f"model.{m}.net.1.bias": r(HIDDEN),
            f"model.{m}.net.1.running_mean": r(HIDDEN),
            f"model.{m}.net.1.running_var": 1 + r(HIDDEN).abs(),
            f"model.{m}.net.1.num_batches_tracked": torch.tensor(5),
            f"model.{m}.net.3.weight": r(D, HIDDEN),
            f"model.{m}.net.3.bias": r(D),
        }
    s |= {
        "model.action_encoder.patch_embed.weight": r(SMOOTH, A_IN, 1),
        "model.action_encoder.patch_embed.bias": r(SMOOTH),
        "model.action_encoder.embed.0.weight": r(4 * D, SMOOTH),
        "model.action_encoder.embed.0.bias": r(4 * D),
        "model.action_encoder.embed.2.weight": r(D, 4 * D),
        "model.action_encoder.embed.2.bias": r(D),
    }
    s |= {
        "model.predictor.pos_embedding": r(1, CTX, D),
        "model.predictor.transformer.norm.weight": 1 + r(D),
        "model.predictor.transformer.norm.bias": r(D),
    }
    inner = P_HEADS * P_HEAD_DIM
    for i in range(P_DEPTH):
        p = f"model.predictor.transformer.layers.{i}"
        s |= {
            f"{p}.attn.norm.weight": 1 + r(D),
            f"{p}.attn.norm.bias": r(D),
            f"{p}.attn.to_qkv.weight": r(3 * inner, D),
            f"{p}.attn.to_out.0.weight": r(D, inner),
            f"{p}.attn.to_out.0.bias": r(D),
            f"{p}.mlp.net.0.weight": 1 + r(D),
            f"{p}.mlp.net.0.bias": r(D),
            f"{p}.mlp.net.1.weight": r(P_MLP, D),
            f"{p}.mlp.net.1.bias": r(P_MLP),
            f"{p}.mlp.net.4.weight": r(D, P_MLP),
            f"{p}.mlp.net.4.bias": r(D),
            f"{p}.adaLN_modulation.1.weight": r(6 * D, D),
            f"{p}.adaLN_modulation.1.bias": r(6 * D),
        }
    s |= {"sigreg.t": torch.linspace(0, 3, 17), "sigreg.phi": torch.ones(17), "sigreg.weights": torch.ones(17)}
    return s


def _backbone(**kw) -> LeWMBackbone:
    return LeWMBackbone(preset="tiny", action_dim=4, chunk_len=3, context_len=CTX, **kw)


def test_official_weights_load_and_match_the_hugging_face_vit(tmp_path):
    vit = _hf_vit()
    state = _official_state(vit)
    path = tmp_path / "lewm_weights.ckpt"
    torch.save({"state_dict": state, "epoch": 3}, path)
    bb = _backbone(checkpoint=str(path)).eval()
    x = torch.randn(2, 3, IMG, IMG)
    with torch.no_grad():
        cls_hf = vit(pixel_values=x).last_hidden_state[:, 0]
        assert torch.allclose(bb.encoder.vit(x)[:, 0], cls_hf, atol=1e-5)
        # The projector by hand from the file's tensors: Linear -> BatchNorm1d (eval) -> GELU -> Linear.
        h = F.batch_norm(
            cls_hf @ state["model.projector.net.0.weight"].T + state["model.projector.net.0.bias"],
            state["model.projector.net.1.running_mean"],
            state["model.projector.net.1.running_var"],
            state["model.projector.net.1.weight"],
            state["model.projector.net.1.bias"],
            False,
        )
        emb = F.gelu(h) @ state["model.projector.net.3.weight"].T + state["model.projector.net.3.bias"]
        assert torch.allclose(bb.encode(x[:, None])[:, 0, 0], emb, atol=1e-5)
    own = bb.state_dict()
    p = "model.predictor.transformer.layers.0"
    for ours, theirs in (
        ("predictor.blocks.0.qkv.weight", f"{p}.attn.to_qkv.weight"),
        ("predictor.blocks.0.modulation.bias", f"{p}.adaLN_modulation.1.bias"),
        ("predictor.blocks.0.fc2.weight", f"{p}.mlp.net.4.weight"),
        ("predictor.pos_embed", "model.predictor.pos_embedding"),
        ("action_encoder.conv.weight", "model.action_encoder.patch_embed.weight"),
        ("pred_proj.bn.running_var", "model.pred_proj.net.1.running_var"),
    ):
        assert torch.equal(own[ours], state[theirs]), ours
    # The Hugging Face 4 naming of the published weights.pt (encoder.layer.i.attention.attention.query, ...)
    # and a bare state dict (no Lightning wrapper) load to the same model.
    old = {}
    for k, v in state.items():
        for new, was in (
            ("model.encoder.layers.", "model.encoder.encoder.layer."),
            ("attention.q_proj", "attention.attention.query"),
            ("attention.k_proj", "attention.attention.key"),
            ("attention.v_proj", "attention.attention.value"),
            ("attention.o_proj", "attention.output.dense"),
            ("mlp.fc1", "intermediate.dense"),
            ("mlp.fc2", "output.dense"),
        ):
            k = k.replace(new, was)
        old[k] = v
    assert "model.encoder.encoder.layer.0.output.dense.weight" in old
    torch.save(old, tmp_path / "old_weights.ckpt")
    again = _backbone(checkpoint=str(tmp_path / "old_weights.ckpt")).state_dict()
    assert all(torch.equal(again[k], v) for k, v in own.items())
    torch.save(state, tmp_path / "bare_weights.ckpt")
    assert torch.equal(
        _backbone(checkpoint=str(tmp_path / "bare_weights.ckpt")).state_dict()["predictor.pos_embed"],
        state["model.predictor.pos_embedding"],
    )


def test_mismatched_or_unknown_keys_fail_naming_them(tmp_path):
    state = _official_state(_hf_vit())
    path = tmp_path / "a_weights.ckpt"
    torch.save({"state_dict": state}, path)
    with pytest.raises(CheckpointError, match=r"predictor\.pos_embed"):
        LeWMBackbone(
            preset="tiny", action_dim=4, chunk_len=3, context_len=4, checkpoint=str(path)
        )  # (1, 4, D) != (1, 3, D)
    torch.save({"state_dict": {**state, "model.extra.weight": torch.zeros(1)}}, path)
    with pytest.raises(CheckpointError, match=r"model\.extra\.weight"):
        _backbone(checkpoint=str(path))


def test_pickled_object_checkpoints_are_refused_in_one_line(tmp_path, capsys):
    obj = tmp_path / "lewm_object.ckpt"
    torch.save(_backbone(), obj)  # a pickled module, as the official *_object.ckpt
    with pytest.raises(CheckpointError, match="weights_only") as err:
        _backbone(checkpoint=str(obj))
    assert "\n" not in str(err.value)
    renamed = tmp_path / "renamed.ckpt"  # the same file under another name: refused by its content
    renamed.write_bytes(obj.read_bytes())
    with pytest.raises(CheckpointError, match="pickled Python objects"):
        _backbone(checkpoint=str(renamed))
