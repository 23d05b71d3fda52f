"""`auto` dimensions: resolved from the shards' index.json, with a clear error when they cannot be."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone
from foresight_pl.data.auto_dims import resolve_auto, resolve_config_dict
from foresight_pl.data.schema import Episode
from foresight_pl.data.shards import read_index, write_rollout_shards
from foresight_pl.errors import ConfigError, DataError
from foresight_pl.trainer.cli import run_lightning_cli

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "predictor" / "auto.yaml"


def _shards(path: Path, action_dim: int, state_dim: int | None, size: tuple[int, int]) -> Path:
    rng = np.random.default_rng(0)
    eps = [
        Episode(
            episode_id=f"e{i}",
            label=i % 2,
            task="t",
            policy="p",
            exec_horizon=3,
            frames=rng.integers(0, 255, (5, *size, 3), dtype=np.uint8),
            chunks=rng.normal(size=(5, 6, action_dim)).astype(np.float32),
            states=None if state_dim is None else rng.normal(size=(5, state_dim)).astype(np.float32),
        )
        for i in range(2)
    ]
    write_rollout_shards(eps, path)
    return path


@pytest.mark.parametrize(("action_dim", "state_dim", "size"), [(7, 9, (32, 48)), (23, 40, (64, 64))])
def test_same_config_resolves_for_a_7d_arm_and_a_23d_mobile_manipulator(tmp_path, action_dim, state_dim, size):
    shards = _shards(tmp_path / "s", action_dim, state_dim, size)
    config = {
        "model": {"init_args": {"backbone": {"init_args": {
            "action_dim": "auto", "chunk_len": "auto", "state_dim": "auto", "img_size": "auto",
            "exec_horizon": "auto", "use_state": True, "context_len": 8}}}},
        "data": {"init_args": {"shards": str(shards), "action_dim": "auto"}},
    }  # fmt: skip
    out = resolve_config_dict(config)
    args = out["model"]["init_args"]["backbone"]["init_args"]
    assert (args["action_dim"], args["chunk_len"], args["state_dim"], args["exec_horizon"]) == (
        action_dim,
        6,
        state_dim,
        3,
    )
    assert args["img_size"] == min(size) and args["context_len"] == 8
    assert out["data"]["init_args"]["action_dim"] == action_dim
    assert config["model"]["init_args"]["backbone"]["init_args"]["action_dim"] == "auto"  # the input is not mutated


def test_unresolvable_auto_is_a_clear_error(tmp_path):
    shards = _shards(tmp_path / "s", 4, None, (16, 16))
    index = read_index(shards)
    with pytest.raises(ConfigError, match=r"state_dim: auto with use_state: true, but .* has no states"):
        resolve_auto({"state_dim": "auto", "use_state": True}, index, str(shards))
    assert resolve_auto({"state_dim": "auto"}, index, "x")["state_dim"] is None  # no states, none needed
    with pytest.raises(ConfigError, match=r"'auto' but has no data.init_args.shards"):
        resolve_config_dict({"model": {"init_args": {"action_dim": "auto"}}})
    with pytest.raises(ConfigError, match=r"cannot resolve 'auto' dimensions from .*nowhere.*no index.json"):
        resolve_config_dict(
            {"model": {"action_dim": "auto"}, "data": {"init_args": {"shards": str(tmp_path / "nowhere")}}}
        )
    with pytest.raises(ConfigError, match=r"action_dim, img_size: 'auto' is read from the shards' index.json"):
        VJEPA2Backbone(action_dim="auto", img_size="auto")


def test_auto_config_parses_and_reports_missing_shards(tmp_path, capsys):
    from foresight_pl.cli import main as foresight_main

    with pytest.raises(SystemExit) as info:
        run_lightning_cli(["fit", "--config", str(CONFIG), "--print_config"])
    assert info.value.code in (0, None)
    assert "action_dim: auto" in capsys.readouterr().out
    assert foresight_main(["fit", "--config", str(CONFIG), f"--data.init_args.shards={tmp_path}"]) == 2
    assert "cannot resolve 'auto' dimensions" in capsys.readouterr().err
    with pytest.raises(DataError):
        read_index(tmp_path)
