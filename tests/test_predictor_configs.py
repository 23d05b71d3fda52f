"""Every shipped predictor config parses through the real CLI and carries the paper's hyper-parameters."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from foresight_pl.cli import main as foresight_main
from foresight_pl.trainer.cli import run_lightning_cli

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "predictor"

# Paper appendix "Action-conditioned predictor training" and the benchmark appendices:
# name -> (action dim, GPUs, batch per GPU, peak LR, warm-up start LR)
PAPER = {
    "libero_long": (7, 1, 256, 2e-4, 2.5e-5),
    "maniskill_long": (8, 2, 256, 2e-4, 2.5e-5),
    "behavior1k": (23, 2, 256, 2e-4, 2.5e-5),
    "real_reactorx": (7, 2, 16, 5e-5, 5e-6),
    "real_franka": (10, 2, 16, 5e-5, 5e-6),
}


def _parse_args(argv: list[str], capsys) -> dict:
    """Resolve `fit ARGV --print_config` (full jsonargparse validation, no instantiation)."""
    with pytest.raises(SystemExit) as exit_info:
        run_lightning_cli(["fit", *argv, "--print_config"])
    assert exit_info.value.code in (0, None)
    return yaml.safe_load(capsys.readouterr().out)


def _parse(path: Path, capsys) -> dict:
    """Resolve one config file."""
    return _parse_args(["--config", str(path)], capsys)


def test_every_config_is_tested():
    # paper_base.yaml: the recipe the five PAPER configs share (`base: paper_base.yaml`)
    # lewm_cpu.yaml: the LeWM backbone's CPU recipe, fitted and extracted by tests/test_lewm_pipeline.py
    assert {p.stem for p in CONFIGS.glob("*.yaml")} == set(PAPER) | {
        "tiny",
        "auto",
        "cpu_small",
        "paper_base",
        "lewm_cpu",
    }


def test_cpu_small_config_starts_from_copy_last(capsys):
    # docs/results.md#predictor-and-latents: the small-CPU starting point (not the paper's from-scratch init).
    cfg = _parse(CONFIGS / "cpu_small.yaml", capsys)
    backbone = cfg["model"]["init_args"]["backbone"]["init_args"]
    assert backbone["predictor_init"] == "copy_last" and backbone["predictor_width"] == 96
    assert cfg["model"]["init_args"]["lr"] == pytest.approx(3e-4) and cfg["trainer"]["max_epochs"] == 20


@pytest.mark.parametrize("name", sorted(PAPER))
def test_benchmark_config_parses_with_paper_values(name, capsys):
    cfg = _parse(CONFIGS / f"{name}.yaml", capsys)
    action_dim, gpus, batch, lr, start_lr = PAPER[name]
    model, data, trainer = cfg["model"]["init_args"], cfg["data"]["init_args"], cfg["trainer"]
    backbone = model["backbone"]["init_args"]
    assert cfg["model"]["class_path"] == "foresight_pl.predictor.module.ACPredictorModule"
    assert cfg["data"]["class_path"] == "foresight_pl.predictor.datamodule.RolloutDataModule"
    assert backbone["action_dim"] == action_dim
    assert backbone["preset"] == "vit_giant" and backbone["predictor_preset"] == "ac_vitg"
    assert backbone["predictor_checkpoint"] is None  # trained from scratch
    assert backbone["predictor_init"] == "random"  # ... with the paper's (official) initialisation
    assert trainer["devices"] == gpus and data["batch_size"] == batch
    assert trainer["max_epochs"] == 200 and model["warmup_epochs"] == 10
    assert model["lr"] == pytest.approx(lr) and model["start_lr"] == pytest.approx(start_lr)
    assert model["final_lr"] == 0 and model["weight_decay"] == pytest.approx(0.04)
    assert list(model["betas"]) == [0.9, 0.999] and model["rollout_steps"] == 2
    assert trainer["precision"] == "bf16-mixed" and data["clip_len"] == 8
    assert "test" not in data["train_parts"] + data["val_parts"]


def test_tiny_config_parses(capsys):
    cfg = _parse(CONFIGS / "tiny.yaml", capsys)
    backbone = cfg["model"]["init_args"]["backbone"]["init_args"]
    assert backbone["preset"] == "tiny" and backbone["action_dim"] == 4 and backbone["chunk_len"] == 8
    assert cfg["trainer"]["accelerator"] == "cpu"
    assert backbone["predictor_init"] == "random"


def test_copy_last_init_through_the_cli(tmp_path, capsys):
    prefix = "--model.init_args.backbone.init_args."
    argv = [
        "fit",
        "--config",
        str(CONFIGS / "tiny.yaml"),
        f"{prefix}predictor_init=copy_last",
        f"--data.init_args.shards={tmp_path}",
        f"--trainer.default_root_dir={tmp_path}",
    ]
    # The tiny predictor (64 wide) is narrower than its encoder (96): a clear message, no traceback.
    assert foresight_main(argv) == 2
    err = capsys.readouterr().err
    assert "width 64 < encoder width 96" in err and "Traceback" not in err
    # Widened to the encoder, the same option parses and resolves.
    cfg = _parse_args([*argv[1:], f"{prefix}predictor_width=96", f"{prefix}predictor_heads=3"], capsys)
    assert cfg["model"]["init_args"]["backbone"]["init_args"]["predictor_init"] == "copy_last"


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.yaml")), ids=lambda p: p.stem)
def test_every_key_is_commented(path):
    # "Configs are documentation": every line that sets a value carries a comment, except list items and
    # class_path/init_args plumbing under an already commented key.
    for number, line in enumerate(path.read_text().splitlines(), 1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#") or stripped.startswith("- class_path"):
            continue
        key = stripped.split(":", 1)[0]
        if key in {"init_args", "class_path", "trainer", "model", "data", "callbacks", "logger", "backbone"}:
            continue
        assert "#" in line, f"{path.name}:{number}: {line!r} has no comment"
