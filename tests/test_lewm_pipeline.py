"""LeWM through the real pipeline: `foresight fit` (end to end, encoder included), `foresight extract`, the online
monitor (eval-mode BatchNorm: online == offline), and DDP with two gloo CPU ranks through the console script."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from lightning.pytorch import Trainer
from lightning.pytorch.callbacks import ModelCheckpoint

from foresight_pl.backbones.lewm import LeWMBackbone
from foresight_pl.conformal.callback import ConformalCalibration
from foresight_pl.data.shards import iter_episodes, read_index
from foresight_pl.data.splits import make_splits
from foresight_pl.data.synthetic import write_synthetic
from foresight_pl.detectors.datamodule import FeatureDataModule
from foresight_pl.detectors.module import FailureDetectorModule
from foresight_pl.features.latents import extract_episode_features
from foresight_pl.features.shards import iter_feature_episodes
from foresight_pl.monitor.failure_monitor import FailureMonitor
from foresight_pl.predictor.module import ACPredictorModule
from foresight_pl.trainer.cli import run_lightning_cli

ROOT = Path(__file__).resolve().parents[1]
FIT = ROOT / "configs" / "predictor" / "lewm_cpu.yaml"
EXTRACT = ROOT / "configs" / "extract" / "lewm_cpu.yaml"
BB = "--model.init_args.backbone.init_args"
# The test size: 32 px, width 32, 1 + 1 layers, 32 SIGReg directions; two optimiser steps.
TINY = [
    f"{BB}.preset=tiny",
    f"{BB}.sigreg_projections=32",
    "--data.batch_size=4",
    "--data.num_workers=0",
    "--model.init_args.warmup_steps=0",
    "--trainer.max_steps=2",
    "--trainer.max_epochs=1",
    "--trainer.limit_train_batches=2",
    "--trainer.limit_val_batches=2",
]
SPLIT = {
    "train": ["ep00000", "ep00001", "ep00003"],
    "val": ["ep00002", "ep00004"],
    "calib": ["ep00005", "ep00000"],
    "test": ["ep00002", "ep00005"],
}

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def fitted(tiny_rollouts, tmp_path_factory, one_thread):
    """A LeWM `foresight fit` checkpoint (2 steps) and its features written by `foresight extract`."""
    root = tmp_path_factory.mktemp("lewm")
    run_lightning_cli(
        [
            "fit",
            "--config",
            str(FIT),
            f"--data.shards={tiny_rollouts}",
            *TINY,
            f"--trainer.default_root_dir={root}",
            f"--trainer.logger.init_args.save_dir={root}",
            f"--trainer.callbacks.init_args.dirpath={root / 'ck'}",
        ]
    )
    ckpt = root / "ck" / "last.ckpt"
    run_lightning_cli(
        [
            "predict",
            "--config",
            str(EXTRACT),
            f"--data.init_args.shards={tiny_rollouts}",
            f"--model.init_args.predictor_checkpoint={ckpt}",
            f"--trainer.callbacks.init_args.out_dir={root / 'features'}",
        ]
    )
    return {"root": root, "ckpt": ckpt, "features": root / "features", "rollouts": tiny_rollouts}


def test_fit_trains_the_encoder_and_logs_both_losses(fitted):
    ckpt = torch.load(fitted["ckpt"], map_location="cpu", weights_only=True)
    fresh = LeWMBackbone(preset="tiny", action_dim=4, chunk_len=8, context_len=4)
    state = ckpt["state_dict"]
    # Every part moved from its seeded initialisation, the ViT's patch embedding and the BatchNorm statistics too.
    assert not torch.equal(state["backbone.encoder.vit.patch_embed.weight"], fresh.encoder.vit.patch_embed.weight)
    assert not torch.equal(state["backbone.encoder.projector.bn.running_var"], fresh.encoder.projector.bn.running_var)
    assert any(not torch.equal(state[f"backbone.predictor.{k}"], v) for k, v in fresh.predictor.state_dict().items())
    metrics = next((fitted["root"] / "logs").glob("version_*/metrics.csv")).read_text().splitlines()[0].split(",")
    for key in (
        "train/loss_pred_epoch",
        "train/loss_sigreg_epoch",
        "val/loss_pred",
        "val/loss_sigreg",
        "val/loss_pred_copy_last",
        "val/loss_pred_vs_copy_last",
    ):
        assert key in metrics, key


def test_extracted_features_are_the_eval_mode_model(fitted):
    backbone = ACPredictorModule.load_from_checkpoint(fitted["ckpt"], map_location="cpu").backbone.eval()
    ep = next(iter_episodes(fitted["rollouts"], ["ep00002"]))
    ref = extract_episode_features(backbone, ep.frames, ep.chunks, None)
    stored = next(iter_feature_episodes(fitted["features"], ["ep00002"]))["features"]
    assert stored["hidden"].shape == (ep.num_calls, 32) and stored["predicted"].shape == (ep.num_calls, 32)
    for kind in ("hidden", "predicted"):
        np.testing.assert_allclose(stored[kind], ref[kind].numpy(), atol=2e-2, rtol=1e-2)  # float16 shards
    # Train-mode BatchNorm would give batch-dependent embeddings, not these.
    backbone.train()
    with torch.no_grad():
        train_mode = backbone.embed(backbone.preprocess(torch.from_numpy(ep.frames[None, :16])))[0]
    assert (train_mode - ref["hidden"][:16]).abs().max() > 1e-2


def test_monitor_online_equals_offline(fitted):
    out = fitted["root"] / "det"
    module = FailureDetectorModule(head="mlp", head_kwargs={"hidden_dim": 16}, lr=1e-3)
    dm = FeatureDataModule(str(fitted["features"]), split_episodes=SPLIT, kind="predicted", batch_size=8)
    trainer = Trainer(
        max_epochs=2,
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        default_root_dir=out,
        callbacks=[
            ModelCheckpoint(dirpath=out, filename="best", monitor="val/auroc", mode="max"),
            ConformalCalibration(alphas=[0.5], quantile="linear"),
        ],
    )
    trainer.fit(module, datamodule=dm)
    monitor = FailureMonitor.from_checkpoints(fitted["ckpt"], out / "best.ckpt", alpha=0.5)
    assert not monitor.backbone.training and not monitor.backbone.encoder.projector.bn.training
    backbone = ACPredictorModule.load_from_checkpoint(fitted["ckpt"], map_location="cpu").backbone.eval()
    ep = next(iter_episodes(fitted["rollouts"], ["ep00005"]))
    feats = extract_episode_features(backbone, ep.frames, ep.chunks, None)["predicted"]
    det = FailureDetectorModule.load_from_checkpoint(out / "best.ckpt", map_location="cpu")
    offline = det.score_episodes(
        [{"x": feats.float(), "label": 0, "episode_id": "e", "task": "", "failure_onset": None}]
    )[0]
    steps = monitor.run_episode(ep.frames, ep.chunks, None, episode_id=ep.episode_id)
    np.testing.assert_allclose([s.score for s in steps], offline, atol=1e-5, rtol=0)


@pytest.mark.slow
def test_ddp_two_gloo_ranks_through_the_console_script(tmp_path):
    # Per-rank BatchNorm (docs/backbones.md): DDP broadcasts rank 0's buffers every step, so the replicas'
    # weights and running statistics stay identical and the checkpoint is the same from either rank.
    # Small shards (every rank its own) and two validation episodes in round 0, one per rank.
    rollouts = tmp_path / "rollouts"
    write_synthetic(rollouts, num_episodes=6, seed=0, size=64, max_calls_per_shard=80)
    splits = make_splits(read_index(rollouts), ratios=(1, 2, 1)).to_path(tmp_path / "splits.json")
    trace = tmp_path / "trace"
    callback = json.dumps(
        {"class_path": "foresight_pl.predictor.callbacks.TrainingTrace", "init_args": {"dirpath": str(trace)}}
    )
    cmd = [
        sys.executable,
        "-m",
        "foresight_pl",
        "fit",
        "--config",
        str(FIT),
        "--data.shards",
        str(rollouts),
        "--data.split_file",
        str(splits),
        *TINY,
        "--trainer.devices=2",
        "--trainer.strategy=ddp",
        f"--trainer.default_root_dir={tmp_path}",
        f"--trainer.logger.init_args.save_dir={tmp_path}",
        f"--trainer.callbacks.init_args.dirpath={tmp_path / 'ck'}",
        f"--trainer.callbacks+={callback}",
    ]
    env = {"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"}
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=480, cwd=tmp_path, env=env)
    assert result.returncode == 0, result.stderr[-3000:]
    ranks = [json.loads((trace / f"rank{r}.json").read_text()) for r in range(2)]
    assert [r["world_size"] for r in ranks] == [2, 2] and ranks[0]["global_step"] == ranks[1]["global_step"] == 2
    assert ranks[0]["predictor_digest"] == ranks[1]["predictor_digest"]
    state = torch.load(tmp_path / "ck" / "last.ckpt", map_location="cpu", weights_only=True)["state_dict"]
    assert int(state["backbone.encoder.projector.bn.num_batches_tracked"]) == 2


def test_demo_lewm_stage_is_optional_and_needs_the_predictor_rollouts(tmp_path, capsys):
    from foresight_pl.cli import main as foresight
    from foresight_pl.demo import OPTIONAL_STAGES, STAGES

    assert "lewm" in OPTIONAL_STAGES and "lewm" not in STAGES  # `--stages all` stays within the demo's time
    assert foresight(["demo", "--out", str(tmp_path / "d"), "--stages", "lewm"]) == 2
    assert "no predictor rollouts at" in capsys.readouterr().err
