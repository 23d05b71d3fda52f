"""`base:` in predictor configs: the five paper configs are one shared recipe plus their differences."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from foresight_pl.errors import ConfigError
from foresight_pl.trainer.config_base import deep_merge, expand_config_bases, load_config

ROOT = Path(__file__).resolve().parents[1]
PAPER = ["libero_long", "maniskill_long", "behavior1k", "real_franka", "real_reactorx"]


def test_deep_merge_merges_mappings_and_replaces_the_rest():
    base = {"a": {"x": 1, "y": [1, 2]}, "m": {"class_path": "A", "init_args": {"p": 1, "q": 2}}, "k": 1}
    over = {"a": {"y": [3]}, "m": {"init_args": {"q": 5}}}
    assert deep_merge(base, over) == {"a": {"x": 1, "y": [3]}, "m": {"class_path": "A", "init_args": {"p": 1, "q": 5}},
                                      "k": 1}  # fmt: skip
    # another class: its init_args are not the old class's
    swapped = {"class_path": "B", "init_args": {"r": 0}}
    assert deep_merge(base, {"m": swapped})["m"] == swapped


def test_base_chain_and_bad_bases(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "root.yaml").write_text("a: {x: 1, y: 2}\nb: 1\n")
    (tmp_path / "sub" / "mid.yaml").write_text("base: ../root.yaml\na: {y: 3}\n")
    (tmp_path / "leaf.yaml").write_text("base: sub/mid.yaml\nb: 4\n")
    assert load_config(tmp_path / "leaf.yaml") == {"a": {"x": 1, "y": 3}, "b": 4}  # relative to each file
    (tmp_path / "loop.yaml").write_text("base: loop2.yaml\n")
    (tmp_path / "loop2.yaml").write_text("base: loop.yaml\n")
    with pytest.raises(ConfigError, match="makes a cycle"):
        load_config(tmp_path / "loop.yaml")
    (tmp_path / "lost.yaml").write_text("base: nowhere.yaml\nb: 1\n")
    with pytest.raises(ConfigError, match=r"`base: nowhere.yaml` names no file"):
        load_config(tmp_path / "lost.yaml")
    # only files with a base are rewritten; others and YAML text pass unchanged
    args = ["--config", str(tmp_path / "root.yaml"), "--config", "a: 1\n", f"--config={tmp_path / 'leaf.yaml'}"]
    out = expand_config_bases(args)
    assert out[:4] == args[:4] and yaml.safe_load(out[4].split("=", 1)[1]) == {"a": {"x": 1, "y": 3}, "b": 4}


@pytest.mark.parametrize("name", PAPER)
def test_paper_configs_are_short_and_resolve_to_the_recipe(name):
    path = ROOT / "configs/predictor" / f"{name}.yaml"
    assert yaml.safe_load(path.read_text())["base"] == "paper_base.yaml" and len(path.read_text().splitlines()) <= 32
    cfg = load_config(path)
    bb = cfg["model"]["init_args"]["backbone"]["init_args"]
    # the values the five files spelt out in full before they shared paper_base.yaml
    expected = {"libero_long": (7, 10, 1, 2.0e-4, 256), "maniskill_long": (8, 16, 2, 2.0e-4, 256),
                "behavior1k": (23, 30, 2, 2.0e-4, 256), "real_franka": (10, 16, 2, 5.0e-5, 16),
                "real_reactorx": (7, 100, 2, 5.0e-5, 16)}[name]  # fmt: skip
    got = (bb["action_dim"], bb["chunk_len"], cfg["trainer"]["devices"], cfg["model"]["init_args"]["lr"],
           cfg["data"]["init_args"]["batch_size"])  # fmt: skip
    assert got == expected
    assert bb["preset"] == "vit_giant" and cfg["trainer"]["max_epochs"] == 200 and cfg["trainer"]["callbacks"]
    assert cfg["trainer"]["logger"]["init_args"]["save_dir"] == f"runs/predictor/{name}"
    assert cfg["data"]["init_args"]["shards"] == f"data/{name}/rollouts"


def test_console_script_fit_with_a_base_prints_the_merged_config():
    exe = Path(sys.executable).with_name("foresight")
    cmd = [str(exe), "fit", "--config", str(ROOT / "configs/predictor/libero_long.yaml"),
           "--data.init_args.batch_size=8", "--print_config"]  # fmt: skip
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    out = yaml.safe_load(result.stdout)
    assert out["trainer"]["devices"] == 1 and out["trainer"]["strategy"] == "auto"
    bb = out["model"]["init_args"]["backbone"]["init_args"]
    assert (bb["action_dim"], bb["chunk_len"], bb["preset"]) == (7, 10, "vit_giant")  # the file's, the base's
    assert out["data"]["init_args"]["batch_size"] == 8 and out["model"]["init_args"]["warmup_epochs"] == 10
