"""Detector configs through LightningCLI: every shipped config parses; `foresight fit` end to end with bands."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from lightning.pytorch import LightningDataModule, LightningModule

from foresight_pl.conformal.callback import BANDS_KEY, PAPER_ALPHAS, BandSet, ConformalCalibration, load_bands
from foresight_pl.conformal.functional import fit_bands
from foresight_pl.data.splits import make_splits
from foresight_pl.detectors.datamodule import FeatureDataModule
from foresight_pl.detectors.module import FailureDetectorModule
from foresight_pl.detectors.synthetic import write_synthetic_features
from foresight_pl.evaluation.metrics import band_metrics, rollout_roc_auc
from foresight_pl.trainer.cli import ForesightCLI

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs" / "detector"


@pytest.fixture(scope="module")
def features(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cli_feat")
    index = write_synthetic_features(out, 96, 16, seed=0, min_calls=10, max_calls=24)
    make_splits(SimpleNamespace(episodes=index.episodes, dataset="synthetic"), seed=0).to_path(out)
    return out


@pytest.mark.parametrize("name", ["mlp", "lstm", "transformer"])
def test_shipped_config_parses_and_instantiates(name: str, features: Path, tmp_path: Path) -> None:
    cli = ForesightCLI(
        LightningModule,
        LightningDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        auto_configure_optimizers=False,
        run=False,
        args=[
            "--config", str(CONFIGS / f"{name}.yaml"),
            f"--data.features_dir={features}",
            f"--trainer.default_root_dir={tmp_path}",
            f"--trainer.logger.init_args.save_dir={tmp_path}",
        ],
    )  # fmt: skip
    assert isinstance(cli.model, FailureDetectorModule) and cli.model.hparams.head == name
    assert isinstance(cli.datamodule, FeatureDataModule) and cli.datamodule.kind == "predicted"
    assert cli.model.hparams.lr == 1e-4 and cli.model.hparams.weight_decay == 1e-2
    assert cli.datamodule.batch_size == 512 and cli.trainer.max_epochs == 300
    calib = [c for c in cli.trainer.callbacks if isinstance(c, ConformalCalibration)]
    assert len(calib) == 1 and tuple(calib[0].alphas) == PAPER_ALPHAS and calib[0].quantile == "finite_sample"
    assert cli.trainer.checkpoint_callback.monitor == "val/auroc"
    # Every key of the YAML carries a comment (configs are documentation).
    for line in (CONFIGS / f"{name}.yaml").read_text().splitlines():
        body = line.split("#")[0].strip()
        if body and not body.startswith("- class_path") and ":" in body and not body.endswith(":"):
            assert "#" in line or "class_path" in body or "save_dir" in body or "name:" in body, line


@pytest.mark.slow
def test_fit_console_script_writes_checkpoint_with_bands(features: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    cmd = [
        sys.executable, "-m", "foresight_pl", "fit", "--config", str(CONFIGS / "transformer.yaml"),
        f"--data.features_dir={features}", f"--data.splits={features / 'splits.json'}",
        "--trainer.max_epochs=2", "--data.batch_size=16", "--trainer.enable_progress_bar=false",
        f"--trainer.default_root_dir={run}", f"--trainer.logger.init_args.save_dir={run}",
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # two shared cores: avoid thread contention
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=400, cwd=ROOT, env=env)
    assert result.returncode == 0, result.stderr[-4000:]
    version = run / "logs" / "version_0"
    best = version / "checkpoints" / "best.ckpt"
    ckpt = torch.load(best, map_location="cpu", weights_only=False)
    payload = ckpt[BANDS_KEY]
    assert payload == json.loads((best.parent / "bands.json").read_text())
    assert tuple(b["alpha"] for b in payload["bands"]) == PAPER_ALPHAS
    assert payload["quantile"] == "finite_sample" and payload["head"] == "transformer"
    rows = list(csv.DictReader((version / "metrics.csv").open()))
    assert [float(r["val/auroc"]) for r in rows if r.get("val/auroc")], "val/auroc was never logged"

    # The stored bands are those of the best weights on the whole calibration split's successes.
    model = FailureDetectorModule.load_from_checkpoint(best)
    dm = FeatureDataModule(str(features), str(features / "splits.json"))
    calib = dm.episodes("calib")
    succ = [s for s, e in zip(model.score_episodes(calib), calib) if e["label"] == 0]
    expected = fit_bands(succ, PAPER_ALPHAS, seed=0)
    for got, exp in zip(load_bands(best).bands, expected):
        np.testing.assert_allclose(got.delta, exp.delta, rtol=0, atol=1e-6)
        assert got.n_calib == exp.n_calib == len(succ) and got.q_hat == pytest.approx(exp.q_hat, rel=1e-4)

    # Test-fold numbers of this 2-epoch run (printed for the record; the drift makes them well above chance).
    test = dm.episodes("test")
    scores = model.score_episodes(test)
    labels = [e["label"] for e in test]
    auc = rollout_roc_auc(scores, labels)
    bal = {a: band_metrics(scores, labels, load_bands(best).for_alpha(a).delta)["bal_acc"] for a in (0.1, 0.5)}
    print(f"n_calib_successes {len(succ)}; test ROC-AUC {auc:.3f}; bal_acc {bal}")
    assert auc > 0.6


def test_binned_linear_config_fits_through_the_console_script(features: Path, tmp_path: Path) -> None:
    # configs/detector/binned_linear.yaml: the small-data head, standardised, L-BFGS, early stopping on val/auroc.
    run = tmp_path / "run"
    cmd = [
        sys.executable, "-m", "foresight_pl", "fit", "--config", str(CONFIGS / "binned_linear.yaml"),
        f"--data.features_dir={features}", "--trainer.max_epochs=3", "--trainer.enable_progress_bar=false",
        f"--trainer.default_root_dir={run}", f"--trainer.logger.init_args.save_dir={run}",
    ]  # fmt: skip
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    ckpt = next(run.rglob("best.ckpt"))
    module = FailureDetectorModule.load_from_checkpoint(ckpt)
    assert module.hparams.head == "binned_linear" and module.hparams.standardize and module.bands
    assert module.hparams.optimizer == "lbfgs" and module.hparams.weight_decay == 1e-4
    # its band: σ_t = pointwise std over every calibration success, scores leave-one-out (the cpu_small band)
    bands = BandSet(module.bands).bands
    assert {(b.modulation, b.scheme, b.n_mean, b.n_score) for b in bands} == {
        ("std", "jackknife", bands[0].n_calib, bands[0].n_calib)
    }
    assert module.bands["scheme"] == "jackknife"
    # ... fitted on the smoothed score the detector gives (the monitor checks the two agree)
    assert module.hparams.score_smoothing == 0.3 and module.bands["score_smoothing"] == 0.3
    inner = module.head.inner
    assert inner.num_bins == 8 and int(inner.bin_calls) >= 2  # ⌈median length (10..24 calls) / 8⌉
    x = torch.randn(1, 30, 16)
    with torch.no_grad():
        full = module(x)
        state = module.head.init_state(1)
        for t in range(30):  # the monitor's streaming path gives the same logits
            logit, state = module.head.step(x[:, t], state)
            torch.testing.assert_close(logit, full[:, t], rtol=1e-5, atol=1e-5)
