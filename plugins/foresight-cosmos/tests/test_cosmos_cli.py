"""`foresight fit --config plugins/foresight-cosmos/configs/tiny.yaml` trains the tiny backbone on synthetic
shards (LoRA + action MLPs only), and `foresight extract` writes its 16-D features from that checkpoint."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import torch

from foresight_pl.cli import main as foresight
from foresight_pl.data.splits import Splits, make_splits
from foresight_pl.data.synthetic import write_synthetic

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_fit_then_extract_with_the_tiny_config(tmp_path):
    shards = tmp_path / "rollouts"
    make_splits(write_synthetic(shards, 9, seed=2, size=64), n_folds=3, seed=0).to_path(shards)
    run = tmp_path / "run"
    code = foresight([
        "fit", "--config", str(CONFIGS / "tiny.yaml"), "--data.init_args.shards", str(shards),
        "--trainer.max_epochs", "1", "--trainer.limit_train_batches", "2", "--trainer.limit_val_batches", "1",
        "--model.init_args.warmup_steps", "1",
        "--trainer.default_root_dir", str(run), "--trainer.logger.init_args.save_dir", str(run),
        "--trainer.callbacks.init_args.dirpath", str(run / "checkpoints"),
    ])  # fmt: skip
    assert code == 0
    ckpt = torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["hyper_parameters"]["backbone"]["class_path"] == "foresight_cosmos.backbone.CosmosACBackbone"
    # Only the declared groups moved: LoRA B (zero at init) is non-zero now, the DiT base weights are seeded.
    state = ckpt["state_dict"]
    lora_b = [v for k, v in state.items() if "lora_B" in k]
    assert lora_b and any(v.abs().sum() > 0 for v in lora_b)
    with open(next(run.glob("logs/version_*/metrics.csv"))) as fh:
        rows = list(csv.DictReader(fh))
    assert any(r.get("val/loss_fm") for r in rows) and any(r.get("train/loss_fm_epoch") for r in rows)

    out = tmp_path / "features"
    code = foresight([
        "extract", "--config", str(CONFIGS / "extract_tiny.yaml"), "--data.init_args.shards", str(shards),
        "--model.init_args.predictor_checkpoint", str(run / "checkpoints" / "last.ckpt"),
        "--trainer.callbacks.init_args.out_dir", str(out), "--trainer.enable_progress_bar", "false",
        # Only round 0's test fold: the unseen episodes, and a third of the sampling time.
        "--data.init_args.splits_file", str(shards / "splits.json"), "--data.init_args.round", "0",
        "--data.init_args.parts", "[test]",
    ])  # fmt: skip
    assert code == 0
    index = json.loads((out / "index.json").read_text())
    test_fold = Splits.from_path(shards / "splits.json").episodes(0, "test")
    assert sorted(e["episode_id"] for e in index["episodes"]) == sorted(test_fold) and len(test_fold) == 3
    assert index["feature_dims"]["hidden"] == 16 and index["feature_dims"]["predicted"] == 16
    assert index["backbone"]["class"] == "foresight_cosmos.backbone.CosmosACBackbone"
