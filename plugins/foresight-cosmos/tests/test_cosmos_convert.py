"""Spec test (4): the official AC checkpoint loads key for key (round trip through official names on a tiny model)."""

from __future__ import annotations

import pytest
import torch

from foresight_cosmos.backbone import CosmosACBackbone
from foresight_cosmos.convert import convert_state_dict, detect_variant
from foresight_pl.errors import CheckpointError

# Official names of one block, written from the official module tree (MiniTrainDIT), NOT from the rename
# table: diffusers name -> official name.
BLOCK = {
    "norm1.linear_1.weight": "adaln_modulation_self_attn.1.weight",
    "norm1.linear_2.weight": "adaln_modulation_self_attn.2.weight",
    "attn1.norm_q.weight": "self_attn.q_norm.weight",
    "attn1.norm_k.weight": "self_attn.k_norm.weight",
    "attn1.to_q.weight": "self_attn.q_proj.weight",
    "attn1.to_k.weight": "self_attn.k_proj.weight",
    "attn1.to_v.weight": "self_attn.v_proj.weight",
    "attn1.to_out.0.weight": "self_attn.output_proj.weight",
    "norm2.linear_1.weight": "adaln_modulation_cross_attn.1.weight",
    "norm2.linear_2.weight": "adaln_modulation_cross_attn.2.weight",
    "attn2.norm_q.weight": "cross_attn.q_norm.weight",
    "attn2.norm_k.weight": "cross_attn.k_norm.weight",
    "attn2.to_q.weight": "cross_attn.q_proj.weight",
    "attn2.to_k.weight": "cross_attn.k_proj.weight",
    "attn2.to_v.weight": "cross_attn.v_proj.weight",
    "attn2.to_out.0.weight": "cross_attn.output_proj.weight",
    "norm3.linear_1.weight": "adaln_modulation_mlp.1.weight",
    "norm3.linear_2.weight": "adaln_modulation_mlp.2.weight",
    "ff.net.0.proj.weight": "mlp.layer1.weight",
    "ff.net.2.weight": "mlp.layer2.weight",
}
TOP = {
    "patch_embed.proj.weight": "x_embedder.proj.1.weight",
    "time_embed.t_embedder.linear_1.weight": "t_embedder.1.linear_1.weight",
    "time_embed.t_embedder.linear_2.weight": "t_embedder.1.linear_2.weight",
    "time_embed.norm.weight": "t_embedding_norm.weight",
    "norm_out.linear_1.weight": "final_layer.adaln_modulation.1.weight",
    "norm_out.linear_2.weight": "final_layer.adaln_modulation.2.weight",
    "proj_out.weight": "final_layer.linear.weight",
    "crossattn_proj.0.weight": "crossattn_proj.0.weight",
    "crossattn_proj.0.bias": "crossattn_proj.0.bias",
    **{
        f"time_embed.action_embedder_B_{d}.fc{i}.{p}": f"action_embedder_B_{d}.fc{i}.{p}"
        for d in ("D", "3D")
        for i in (1, 2)
        for p in ("weight", "bias")
    },
}


def _official_from(diffusers_sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    out = {}
    for key, value in diffusers_sd.items():
        if key.startswith("transformer_blocks."):
            _, idx, rest = key.split(".", 2)
            out[f"net.blocks.{idx}.{BLOCK[rest]}"] = value.to(torch.bfloat16)
        else:
            out[f"net.{TOP[key]}"] = value.to(torch.bfloat16)
    # Weightless entries the official files carry.
    out["net.pos_embedder.seq"] = torch.arange(16.0)
    out["net.accum_video_sample_counter"] = torch.tensor(3)
    out["net.blocks.0.self_attn.q_proj._extra_state"] = torch.zeros(0)
    return out


def _source(variant="chunk"):
    torch.manual_seed(0)
    bb = CosmosACBackbone(action_dim=4, chunk_len=8, solver="euler", num_steps=2, finetune="none", variant=variant)
    torch.nn.init.normal_(bb.dit.time_embed.action_embedder_B_D.fc2.weight, std=0.2)
    return bb.eval()


def test_rename_table_covers_every_diffusers_key_exactly():
    torch.manual_seed(0)
    from foresight_cosmos.model import build_dit
    from foresight_cosmos.presets import dit_preset

    dit = build_dit(dit_preset("tiny"), action_in=16, variant="chunk")
    sd = {k: v.bfloat16() for k, v in dit.state_dict().items()}
    converted = convert_state_dict(_official_from(sd))
    assert sorted(converted) == sorted(sd)  # junk dropped, every key hit exactly once
    assert all(torch.equal(converted[k], sd[k]) for k in sd)


def test_official_checkpoint_file_loads_into_the_backbone_and_reproduces_outputs(tmp_path):
    src = _source()
    from foresight_cosmos.model import build_dit
    from foresight_cosmos.presets import dit_preset

    # Rebuild a full DiT (with its crossattn_proj) holding the source's weights, as the official file would.
    torch.manual_seed(0)
    full = build_dit(dit_preset("tiny"), action_in=16, variant="chunk")
    full.load_state_dict({**full.state_dict(), **src.dit.state_dict()})
    from foresight_cosmos.context import projected_context

    src.context.copy_(projected_context(full.crossattn_proj, 64, 32, None))  # the source now uses full's projection
    path = tmp_path / "ac_ema_bf16.pt"
    torch.save({k: v.float() for k, v in _official_from(full.state_dict()).items()}, path)
    torch.manual_seed(0)  # same random VAE as the source (the DiT is built on the meta device: no RNG draws)
    loaded = CosmosACBackbone(
        action_dim=4, chunk_len=8, solver="euler", num_steps=2, finetune="none", variant="auto", checkpoint=str(path)
    ).eval()
    assert loaded.variant == "chunk"
    tokens, chunks = torch.randn(2, 2, 64, 16), torch.randn(2, 2, 8, 4)
    with torch.no_grad():
        a, b = src.predict(tokens, chunks), loaded.predict(tokens, chunks)
    # bf16 round trip of the weights: close, not equal.
    assert (a - b).abs().max().item() < 5e-2
    torch.testing.assert_close(loaded.context, src.context, rtol=2e-2, atol=2e-2)
    assert (a - src.predict(tokens, chunks + 1.0)).abs().max() > 1e-3  # the comparison is not vacuous


def test_variant_detection_from_fc1_width():
    w = "net.action_embedder_B_D.fc1.weight"
    assert detect_variant({w: torch.zeros(8192, 28)}, action_dim=7, chunk_len=12, per_latent=4) == "chunk"
    assert detect_variant({w: torch.zeros(8192, 84)}, action_dim=7, chunk_len=12, per_latent=4) == "global"
    with pytest.raises(CheckpointError, match="fc1 takes 30 inputs"):
        detect_variant({w: torch.zeros(8192, 30)}, action_dim=7, chunk_len=12, per_latent=4)
    with pytest.raises(CheckpointError, match="not an action-conditioned"):
        detect_variant({}, action_dim=7, chunk_len=12, per_latent=4)


def test_unknown_and_mismatched_keys_are_errors(tmp_path):
    with pytest.raises(CheckpointError, match="match no rule"):
        convert_state_dict({"net.some_new_module.weight": torch.zeros(1)})
    src = _source()
    sd = _official_from(
        src.dit.state_dict()
        | {"crossattn_proj.0.weight": torch.zeros(32, 64), "crossattn_proj.0.bias": torch.zeros(32)}
    )
    del sd["net.blocks.1.mlp.layer2.weight"]
    path = tmp_path / "broken.pt"
    torch.save(sd, path)
    with pytest.raises(CheckpointError, match=r"1 missing.*transformer_blocks\.1\.ff\.net\.2\.weight"):
        CosmosACBackbone(action_dim=4, chunk_len=8, finetune="none", checkpoint=str(path))
