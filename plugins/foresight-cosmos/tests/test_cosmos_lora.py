"""Spec test (5): LoRA via peft on the spec's targets: only adapters train, exact count, loss falls, save/load."""

from __future__ import annotations

import torch
from torch import nn

from foresight_cosmos.backbone import CosmosACBackbone
from foresight_cosmos.lora import DEFAULT_TARGETS, lora_parameter_count, save_lora

RANK = 4


def _build(**kw):
    torch.manual_seed(0)
    return CosmosACBackbone(
        action_dim=4, chunk_len=8, solver="euler", num_steps=3, lora_rank=RANK, lora_alpha=8.0, **kw
    )


def test_only_lora_parameters_train_and_their_count_is_r_times_in_plus_out():
    bb = _build()
    trainable = [n for n, p in bb.named_parameters() if p.requires_grad]
    assert trainable and all("lora_A" in n or "lora_B" in n for n in trainable)
    # Independent count: every Linear whose name ends with a target (self- and cross-attention q/k/v/out,
    # both MLP projections) in each of the 2 blocks gets r * (in + out).
    expected = 0
    for name, mod in bb.dit.named_modules():
        base = getattr(mod, "base_layer", None)
        if isinstance(base, nn.Linear) and any(name.endswith(t) for t in DEFAULT_TARGETS):
            expected += RANK * (base.in_features + base.out_features)
    assert expected == 2 * (8 * RANK * (32 + 32) + RANK * (32 + 64) * 2)  # 8 attention + 2 MLP linears per block
    assert lora_parameter_count(bb.dit) == expected
    groups = bb.parameter_groups()
    assert [g["name"] for g in groups] == ["lora"] and sum(p.numel() for _, p in groups[0]["params"]) == expected
    # The frozen VAE and every base weight take no gradient.
    assert not any(p.requires_grad for p in bb.encoder.parameters())


def test_loss_falls_on_a_fixed_batch_and_adapter_save_load_reproduces_outputs(tmp_path):
    bb = _build().train()
    g = torch.Generator().manual_seed(3)
    tokens, chunks = torch.randn(4, 2, 64, 16, generator=g), torch.randn(4, 2, 8, 4, generator=g)
    params = [p for grp in bb.parameter_groups() for _, p in grp["params"]]
    opt = torch.optim.Adam(params, lr=1e-2)
    losses = []
    for _ in range(8):
        out = bb.training_losses({"tokens": tokens, "chunks": chunks}, generator=torch.Generator().manual_seed(0))
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        losses.append(out["loss"].item())
    assert losses[-1] < 0.95 * losses[0], losses
    bb.eval()
    with torch.no_grad():
        ref = bb.predict(tokens, chunks)
    path = tmp_path / "adapter.safetensors"
    save_lora(bb.dit, path)
    fresh = _build(lora_checkpoint=str(path)).eval()  # same seed: same base weights, adapter from the file
    untrained = _build().eval()
    with torch.no_grad():
        assert torch.equal(fresh.predict(tokens, chunks), ref)
        assert (untrained.predict(tokens, chunks) - ref).abs().max() > 1e-5


def test_checkpoints_without_frozen_weights_keep_only_what_trains(tmp_path):
    # save_encoder: false leaves out the VAE and the frozen DiT base weights (rebuilt from the backbone's
    # own config, here the seed); loading checks their digests and re-inserts them.
    import pytest

    from foresight_pl.errors import CheckpointError
    from foresight_pl.predictor.module import ACPredictorModule

    module = ACPredictorModule(_build(train_action_mlps=True), save_encoder=False)
    with torch.no_grad():
        for _, p in module.backbone.parameter_groups()[0]["params"]:
            p.add_(0.01)  # stand-in for training: the adapters differ from their init
    ckpt = {"state_dict": {k: v.clone() for k, v in module.state_dict().items()}}
    module.on_save_checkpoint(ckpt)
    slim, digest = dict(ckpt["state_dict"]), ckpt["frozen_digest"]
    kept = set(slim)
    trainable = {f"backbone.{n}" for g in module.backbone.parameter_groups() for n, _ in g["params"]}
    assert trainable <= kept and "backbone.context" in kept
    assert not any(k.startswith("backbone.encoder.") for k in kept)
    assert kept - trainable == {"backbone.context"}  # no frozen DiT weight survives

    fresh = ACPredictorModule(_build(train_action_mlps=True), save_encoder=False)  # same seed: same frozen weights
    fresh.on_load_checkpoint(ckpt)  # fills ckpt["state_dict"] in place, as Lightning expects
    fresh.load_state_dict(ckpt["state_dict"], strict=True)
    tokens, chunks = torch.randn(1, 1, 64, 16), torch.randn(1, 1, 8, 4)
    with torch.no_grad():
        assert torch.equal(
            fresh.backbone.eval().predict(tokens, chunks), module.backbone.eval().predict(tokens, chunks)
        )
    path = tmp_path / "slim.ckpt"
    torch.save({"state_dict": slim, "frozen_digest": digest}, path)
    again = _build(train_action_mlps=True)
    again.load_trained_weights(str(path))  # the extraction path
    with torch.no_grad():
        assert torch.equal(again.eval().predict(tokens, chunks), module.backbone.predict(tokens, chunks))

    torch.manual_seed(1)  # other random base weights: the digest check refuses them
    other = ACPredictorModule(CosmosACBackbone(action_dim=4, chunk_len=8, lora_rank=RANK, lora_alpha=8.0,
                                               train_action_mlps=True), save_encoder=False)  # fmt: skip
    with pytest.raises(CheckpointError, match=r"frozen weights under \['dit.'\]"):
        other.on_load_checkpoint({"state_dict": dict(slim), "frozen_digest": digest})
