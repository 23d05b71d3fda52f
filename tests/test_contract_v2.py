"""Contract v2 in the stages: declared parameter groups drive the optimiser, plugin names work as class_path,
and a misspelt class_path fails with "did you mean" (exit 2, no traceback)."""

from __future__ import annotations

import pytest
import yaml
from torch import nn

from foresight_pl.backbones.base import Backbone
from foresight_pl.cli import main as foresight
from foresight_pl.errors import ConfigError
from foresight_pl.predictor.module import ACPredictorModule


class _TwoGroups(Backbone):
    """A frozen encoder, a 'lora' group at half the learning rate and an undecayed 'action' group."""

    def __init__(self) -> None:
        super().__init__()
        self.feature_dim, self.action_dim, self.chunk_len, self.state_dim = 4, 2, 1, None
        self.context_len, self.image_size, self.tokens_per_frame = 3, (8, 8), 1
        self.encoder = nn.Linear(3, 4).requires_grad_(False)
        self.lora = nn.Linear(4, 4)
        self.action = nn.Linear(2, 4)
        self.frozen_part = nn.Linear(4, 4).requires_grad_(False)  # trained by nobody, not the encoder

    def encode(self, frames):
        return self.encoder(frames.mean(dim=(-1, -2)))[:, :, None]

    def predict(self, tokens, chunks, states=None):
        return self.frozen_part(self.lora(tokens)) + self.action(chunks[:, :, 0])[:, :, None]

    def parameter_groups(self):
        return [
            {"name": "lora", "params": list(self.lora.named_parameters(prefix="lora")), "lr_scale": 0.5},
            {"name": "action", "params": list(self.action.named_parameters(prefix="action")), "weight_decay": 0.0},
        ]


def test_optimizer_groups_follow_the_declared_parameter_groups():
    module = ACPredictorModule(_TwoGroups(), lr=1e-3, weight_decay=0.04)
    groups = {g["name"]: g for g in module.optimizer_groups()}
    assert set(groups) == {"lora/decay", "lora/no_decay", "action/decay", "action/no_decay"}
    assert groups["lora/decay"]["names"] == ["backbone.lora.weight"] and groups["lora/decay"]["weight_decay"] == 0.04
    assert groups["lora/no_decay"]["names"] == ["backbone.lora.bias"] and groups["lora/no_decay"]["weight_decay"] == 0
    assert groups["lora/decay"]["lr"] == pytest.approx(5e-4) and groups["action/decay"]["lr"] == pytest.approx(1e-3)
    assert groups["action/decay"]["weight_decay"] == 0.0  # the group's own value wins
    names = {n for g in groups.values() for n in g["names"]}
    assert not any("frozen_part" in n or "encoder" in n for n in names)


def test_an_encoder_parameter_in_a_group_is_refused():
    bb = _TwoGroups()
    bb.encoder.requires_grad_(True)
    bb.parameter_groups = lambda: [{"name": "oops", "params": list(bb.encoder.named_parameters(prefix="encoder"))}]
    module = ACPredictorModule(bb)
    with pytest.raises(ConfigError, match="encoder parameters are trainable"):
        module.optimizer_groups()


def test_default_parameter_group_of_vjepa2_is_its_predictor():
    from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone

    bb = VJEPA2Backbone(preset="tiny", predictor_preset="tiny", action_dim=4, chunk_len=8)
    (group,) = bb.parameter_groups()
    assert group["name"] == "predictor" and all(n.startswith("predictor.") for n, _ in group["params"])
    assert len(group["params"]) == len([p for p in bb.predictor.parameters() if p.requires_grad])


def test_misspelt_class_path_fails_with_did_you_mean(tmp_path, capsys):
    cfg = {"model": {"class_path": "foresight_pl.predictor.module.ACPredictorModule",
                     "init_args": {"backbone": {"class_path": "vjepa", "init_args": {}}}}}  # fmt: skip
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(cfg))
    assert foresight(["fit", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert "Did you mean 'vjepa2'?" in err and "Traceback" not in err and len(err.splitlines()) <= 3
    cfg["model"]["init_args"]["backbone"]["class_path"] = "foresight_pl.backbones.vjepa2.backbone.VJEPA2Backbon"
    path.write_text(yaml.safe_dump(cfg))
    assert foresight(["fit", "--config", str(path)]) == 2
    assert "Did you mean 'foresight_pl.backbones.vjepa2.backbone.VJEPA2Backbone'" in capsys.readouterr().err


def test_backbone_by_entry_point_name_prints_its_resolved_config(tmp_path, capsys):
    cfg = {"model": {"class_path": "foresight_pl.predictor.module.ACPredictorModule",
                     "init_args": {"backbone": {"class_path": "vjepa2", "init_args": {"preset": "tiny"}}}},
           "data": {"class_path": "foresight_pl.predictor.datamodule.RolloutDataModule",
                    "init_args": {"shards": str(tmp_path)}}}  # fmt: skip
    path = tmp_path / "named.yaml"
    path.write_text(yaml.safe_dump(cfg))
    with pytest.raises(SystemExit) as exit_info:
        foresight(["fit", "--config", str(path), "--print_config"])
    assert exit_info.value.code == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    backbone = printed["model"]["init_args"]["backbone"]
    assert backbone["class_path"] == "foresight_pl.backbones.vjepa2.backbone.VJEPA2Backbone"
    assert backbone["init_args"]["preset"] == "tiny" and "predictor_preset" in backbone["init_args"]
