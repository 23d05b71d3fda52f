"""Pure parts of the AC predictor training: LR schedule, parameter groups, reference loss, windows."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone
from foresight_pl.errors import ConfigError
from foresight_pl.io.digest import state_dict_digest
from foresight_pl.predictor.datamodule import clip_starts, collate_clips, split_round_robin
from foresight_pl.predictor.losses import copy_last_losses, predictor_losses
from foresight_pl.predictor.module import ACPredictorModule
from foresight_pl.predictor.schedule import warmup_cosine_factor, weight_decay_groups


def test_schedule_hand_values():
    kw = dict(warmup_steps=10, total_steps=110, start_factor=0.125, final_factor=0.0)
    assert warmup_cosine_factor(0, **kw) == pytest.approx(0.125)
    assert warmup_cosine_factor(5, **kw) == pytest.approx(0.125 + 0.875 * 0.5)
    assert warmup_cosine_factor(10, **kw) == pytest.approx(1.0)
    assert warmup_cosine_factor(60, **kw) == pytest.approx(0.5)  # half-way down the cosine
    assert warmup_cosine_factor(35, **kw) == pytest.approx(0.5 * (1 + math.cos(math.pi * 0.25)))
    assert warmup_cosine_factor(110, **kw) == pytest.approx(0.0, abs=1e-12)
    assert warmup_cosine_factor(500, **kw) == pytest.approx(0.0, abs=1e-12)  # held after the end
    values = [warmup_cosine_factor(s, **kw) for s in range(111)]
    assert all(a < b for a, b in itertools.pairwise(values[:11]))  # rising warm-up
    assert all(a >= b for a, b in itertools.pairwise(values[10:]))  # falling cosine


def test_schedule_with_final_factor_and_no_warmup():
    kw = dict(warmup_steps=0, total_steps=100, start_factor=0.5, final_factor=0.1)
    assert warmup_cosine_factor(0, **kw) == pytest.approx(1.0)
    assert warmup_cosine_factor(50, **kw) == pytest.approx(0.55)
    assert warmup_cosine_factor(100, **kw) == pytest.approx(0.1)


def _tiny_backbone(**kw) -> VJEPA2Backbone:
    torch.manual_seed(0)
    return VJEPA2Backbone(preset="tiny", predictor_preset="tiny", action_dim=4, chunk_len=8, **kw)


def test_weight_decay_groups_split_biases_and_norms_and_skip_frozen():
    module = ACPredictorModule(_tiny_backbone())
    groups = weight_decay_groups(module, 0.04)
    by_name = {g["name"]: g for g in groups}
    decay, no_decay = set(by_name["decay"]["names"]), set(by_name["no_decay"]["names"])
    assert by_name["decay"]["weight_decay"] == 0.04 and by_name["no_decay"]["weight_decay"] == 0.0
    named = dict(module.named_parameters())
    trainable = {n for n, p in named.items() if p.requires_grad}
    assert decay | no_decay == trainable and not decay & no_decay
    assert all(n.startswith("backbone.predictor.") for n in trainable)  # the encoder is frozen
    for name in trainable:
        is_norm = ".norm" in name or "predictor_norm" in name
        if name.endswith(".bias") or is_norm:
            assert name in no_decay, name
        else:
            assert named[name].ndim >= 2 and name in decay, name
    assert "backbone.predictor.predictor_blocks.0.norm1.weight" in no_decay
    assert "backbone.predictor.predictor_blocks.0.attn.qkv.weight" in decay


def test_encoder_frozen_and_kept_in_eval_mode():
    module = ACPredictorModule(_tiny_backbone())
    module.train()
    assert not module.encoder.training and module.predictor.training
    assert not any(p.requires_grad for p in module.encoder.parameters())
    assert all(p.requires_grad for p in module.predictor.parameters())


def test_copy_last_losses_hand_computed():
    # B=1, T=3, N=1, D=2: frames 0, 1, 3 (all dims equal).
    h = torch.tensor([0.0, 1.0, 3.0]).view(1, 3, 1, 1).expand(1, 3, 1, 2).clone()
    out = copy_last_losses(h, rollout_steps=2)
    assert out["loss_tf"].item() == pytest.approx((1 + 2) / 2)  # |0-1|, |1-3|
    assert out["loss_ar_steps"].tolist() == pytest.approx([1.0, 3.0])  # frame 0 copied for frames 1, 2
    assert out["loss_ar"].item() == pytest.approx(2.0)
    assert out["loss"].item() == pytest.approx(3.5)


class _PredictOnly:
    """A backbone proxy without training_losses: forces the generic predict-based path."""

    def __init__(self, inner: VJEPA2Backbone) -> None:
        self.inner = inner

    def predict(self, tokens, chunks, states=None):
        return self.inner.predict(tokens, chunks, states)


def test_generic_loss_path_equals_backbone_training_losses():
    bb = _tiny_backbone()
    g = torch.Generator().manual_seed(3)
    frames = torch.randint(0, 256, (1, 4, 64, 64, 3), dtype=torch.uint8, generator=g)
    chunks = torch.randn(1, 4, 8, 4, generator=g)
    targets = bb.encode(bb.preprocess(frames))
    ref = predictor_losses(bb, targets, chunks, None, 3)
    got = predictor_losses(_PredictOnly(bb), targets, chunks, None, 3)
    for key in ("loss", "loss_tf", "loss_ar", "loss_ar_steps"):
        torch.testing.assert_close(got[key], ref[key], rtol=1e-5, atol=1e-6)
    # And both match a hand-unrolled rollout built from predict() alone.
    z1 = bb.predict(targets[:, :1], chunks[:, :1])
    z2 = bb.predict(torch.cat([targets[:, :1], z1], 1), chunks[:, :2])[:, -1:]
    z3 = bb.predict(torch.cat([targets[:, :1], z1, z2], 1), chunks[:, :3])[:, -1:]
    by_hand = [(z - targets[:, n + 1 : n + 2]).abs().mean() for n, z in enumerate((z1, z2, z3))]
    torch.testing.assert_close(ref["loss_ar_steps"], torch.stack(by_hand), rtol=1e-5, atol=1e-6)


def test_module_rejects_bad_hyper_parameters():
    with pytest.raises(ConfigError, match="rollout_steps"):
        ACPredictorModule(_tiny_backbone(), rollout_steps=0)
    with pytest.raises(ConfigError, match="start_lr"):
        ACPredictorModule(_tiny_backbone(), lr=1e-4, start_lr=1e-3)


def test_state_dict_digest_changes_with_weights():
    bb = _tiny_backbone()
    before = state_dict_digest(bb.predictor)
    assert state_dict_digest(bb.predictor) == before
    with torch.no_grad():
        bb.predictor.predictor_proj.bias[0] += 1e-3
    assert state_dict_digest(bb.predictor) != before


@pytest.mark.parametrize(
    ("num_calls", "clip_len", "stride", "cover_tail", "expected"),
    [
        (20, 8, 8, True, [0, 8, 12]),  # last clip ends at call 19
        (20, 8, 8, False, [0, 8]),
        (16, 8, 8, True, [0, 8]),
        (8, 8, 8, True, [0]),
        (7, 8, 8, True, []),  # shorter than a clip
        (12, 4, 2, True, [0, 2, 4, 6, 8]),
        (13, 4, 3, True, [0, 3, 6, 9]),
    ],
)
def test_clip_starts(num_calls, clip_len, stride, cover_tail, expected):
    starts = clip_starts(num_calls, clip_len, stride, cover_tail)
    assert starts == expected
    if starts and cover_tail and stride <= clip_len:
        covered = {t for s in starts for t in range(s, s + clip_len)}
        assert covered == set(range(num_calls))  # every call is in some clip


def test_split_round_robin_partitions():
    items = list(range(11))
    parts = [split_round_robin(items, r, 3) for r in range(3)]
    assert sorted(x for part in parts for x in part) == items and parts[0] == [0, 3, 6, 9]


def test_collate_clips_stacks_tensors_and_lists_strings():
    clips = [{"key": f"e@{i}", "frames": torch.full((2, 3), float(i)), "states": None} for i in range(3)]
    batch = collate_clips(clips)
    assert batch["key"] == ["e@0", "e@1", "e@2"]
    assert batch["frames"].shape == (3, 2, 3) and batch["frames"][2, 0, 0] == 2.0
    assert batch["states"] is None


def test_init_from_copies_predictor_weights_and_checks_every_key(tmp_path):
    from foresight_pl.errors import CheckpointError

    trained = ACPredictorModule(_tiny_backbone())
    with torch.no_grad():
        trained.predictor.predictor_proj.bias.fill_(0.5)
    path = tmp_path / "pred.ckpt"
    torch.save({"state_dict": trained.state_dict()}, path)
    torch.manual_seed(1)
    fresh = ACPredictorModule(
        VJEPA2Backbone(preset="tiny", predictor_preset="tiny", action_dim=4, chunk_len=8), init_from=str(path)
    )
    assert state_dict_digest(fresh.predictor) == state_dict_digest(trained.predictor)
    assert state_dict_digest(fresh.encoder) != state_dict_digest(trained.encoder)  # encoder weights not taken
    wider = VJEPA2Backbone(
        preset="tiny", predictor_preset="tiny", action_dim=4, chunk_len=8, predictor_width=96, predictor_heads=3
    )
    with pytest.raises(CheckpointError, match=r"shape mismatches \['predictor_embed.weight: checkpoint \(64, 96\)"):
        ACPredictorModule(wider, init_from=str(path))


def test_predictor_only_checkpoints_restore_the_encoder_after_a_digest_check():
    from foresight_pl.errors import CheckpointError

    module = ACPredictorModule(_tiny_backbone(), save_encoder=False)
    ckpt = {"state_dict": module.state_dict()}
    module.on_save_checkpoint(ckpt)
    assert not any(k.startswith("backbone.encoder.") for k in ckpt["state_dict"])
    same = ACPredictorModule(_tiny_backbone(), save_encoder=False)  # same seed, same encoder
    restored = {"state_dict": dict(ckpt["state_dict"]), "encoder_digest": ckpt["encoder_digest"]}
    same.on_load_checkpoint(restored)
    same.load_state_dict(restored["state_dict"])  # strict: every key is there again
    torch.manual_seed(5)
    other = ACPredictorModule(VJEPA2Backbone(preset="tiny", predictor_preset="tiny", action_dim=4, chunk_len=8))
    with pytest.raises(CheckpointError, match="encoder of digest"):
        other.on_load_checkpoint({"state_dict": dict(ckpt["state_dict"]), "encoder_digest": ckpt["encoder_digest"]})
