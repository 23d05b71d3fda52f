"""Detector options of issue 15: feature standardisation, call-index input, max-score loss, patience, pixels."""

from __future__ import annotations

import json
from pathlib import Path

import lightning.pytorch as pl
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from foresight_pl.detectors.datamodule import FeatureDataModule
from foresight_pl.detectors.input_transform import InputTransformHead, feature_statistics
from foresight_pl.detectors.module import FailureDetectorModule, early_detection_weights
from foresight_pl.errors import ConfigError, DataError
from foresight_pl.features.shards import iter_feature_episodes
from foresight_pl.registry import DETECTORS


@pytest.fixture(scope="module")
def feats(feature_set) -> tuple[Path, Path]:
    return feature_set("qopt", num_episodes=36, dim=6, seed=0)


def _trainer(tmp_path: Path, epochs: int = 1, callbacks=()) -> pl.Trainer:
    return pl.Trainer(
        max_epochs=epochs, accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
        enable_model_summary=False, num_sanity_val_steps=0, default_root_dir=tmp_path, callbacks=list(callbacks),
        enable_checkpointing=False,
    )  # fmt: skip


def test_standardisation_uses_training_calls_only_and_travels_with_the_checkpoint(tmp_path, feats, one_thread):
    features, splits = feats
    dm = FeatureDataModule(str(features), str(splits), round=0, kind="hidden", batch_size=8)
    module = FailureDetectorModule(head="mlp", head_kwargs={"hidden_dim": 8}, lr=1e-2, standardize=True)
    trainer = _trainer(tmp_path)
    trainer.fit(module, datamodule=dm)
    train_ids = set(dm.split_ids()["train"])
    calls = np.concatenate(
        [
            e["features"]["hidden"]
            for e in iter_feature_episodes(features, kinds=["hidden"])
            if e["episode_id"] in train_ids
        ]
    ).astype(np.float64)
    everything = np.concatenate([e["features"]["hidden"] for e in iter_feature_episodes(features, kinds=["hidden"])])
    head = module.head
    assert isinstance(head, InputTransformHead)
    np.testing.assert_allclose(head.mean.numpy(), calls.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(head.std.numpy(), calls.std(0), rtol=1e-5)
    assert not np.allclose(head.mean.numpy(), everything.mean(0), atol=1e-4)  # val/test calls were not used
    lengths = [len(it["x"]) for it in dm.episodes("train")]
    assert float(head.call_scale) == pytest.approx(float(np.median(lengths)))
    path = tmp_path / "m.ckpt"
    trainer.save_checkpoint(path)
    again = FailureDetectorModule.load_from_checkpoint(path)
    test = dm.episodes("test")
    for a, b in zip(module.score_episodes(test), again.score_episodes(test)):
        np.testing.assert_allclose(a, b, atol=1e-6)
    np.testing.assert_allclose(again.head.mean.numpy(), head.mean.numpy())


def test_feature_statistics_equal_numpy_and_guard_constant_features():
    rng = np.random.default_rng(0)
    eps = [torch.from_numpy(rng.normal(2.0, 0.01, size=(n, 3)).astype(np.float32)) for n in (4, 9)]
    eps[1][:, 2] = eps[0][:, 2] = 5.0
    mean, std = feature_statistics(eps)
    ref = np.concatenate([e.numpy() for e in eps]).astype(np.float64)
    np.testing.assert_allclose(mean.numpy(), ref.mean(0), rtol=1e-6)
    np.testing.assert_allclose(std.numpy()[:2], ref.std(0)[:2], rtol=1e-4)
    assert std[2] == 1.0
    with pytest.raises(DataError, match="at least one training episode"):
        feature_statistics([])


@pytest.mark.parametrize("head_name", ["mlp", "lstm", "transformer"])
def test_input_transform_is_standardise_then_inner_and_steps_like_forward(head_name):
    torch.manual_seed(0)
    kwargs = {"hidden_dim": 8} if head_name != "transformer" else {"hidden_dim": 8, "num_heads": 2, "ff_dim": 16}
    inner = DETECTORS.create(head_name, input_dim=5, **kwargs)
    head = InputTransformHead(inner, 4, standardize=True, call_feature=True).eval()
    mean, std = torch.randn(4), torch.rand(4) + 0.5
    head.set_statistics(mean, std, call_scale=7.0)
    x = torch.randn(2, 6, 4)
    t = torch.arange(6.0).expand(2, -1)[..., None] / 7.0
    expected = inner(torch.cat([(x - mean) / std, t], dim=-1))
    torch.testing.assert_close(head(x), expected)
    state = head.init_state(2)
    steps = []
    for i in range(6):
        logit, state = head.step(x[:, i], state)
        steps.append(logit)
    torch.testing.assert_close(torch.stack(steps, 1), expected, atol=1e-5, rtol=1e-5)
    with pytest.raises(ConfigError, match="input_dim 5, expected 4"):
        InputTransformHead(inner, 4, standardize=True, call_feature=False)


def test_max_loss_weight_adds_bce_of_the_rollout_max():
    torch.manual_seed(0)
    module = FailureDetectorModule(head="mlp", input_dim=3, max_loss_weight=0.4, early_weight="none")
    plain = FailureDetectorModule(head="mlp", input_dim=3, early_weight="none")
    logits = torch.randn(3, 5)
    mask = torch.tensor([[1, 1, 1, 1, 1], [1, 1, 1, 0, 0], [1, 1, 0, 0, 0]], dtype=torch.bool)
    label = torch.tensor([1.0, 0.0, 1.0])
    batch = {"mask": mask, "label": label}
    w = early_detection_weights(mask, label, "none")
    per_call = []
    per_max = []
    for i in range(3):
        n = int(mask[i].sum())
        per_call.append(
            float((F.binary_cross_entropy_with_logits(logits[i, :n], label[i].expand(n)) * w[i, :n]).mean())
        )
        per_max.append(float(F.binary_cross_entropy_with_logits(logits[i, :n].max(), label[i])))
    expected = np.mean([0.6 * a + 0.4 * b for a, b in zip(per_call, per_max)])
    assert float(module.loss(logits, batch)) == pytest.approx(expected, rel=1e-6)
    assert float(plain.loss(logits, batch)) == pytest.approx(np.mean(per_call), rel=1e-6)
    with pytest.raises(ConfigError, match="max_loss_weight"):
        FailureDetectorModule(head="mlp", max_loss_weight=1.5)


def test_patience_stops_evaluation_fits_early(tmp_path, feats, one_thread):
    from foresight_pl.evaluation.config import DetectorTrainingConfig, EvalConfig, MethodConfig
    from foresight_pl.evaluation.protocol import run_evaluation

    features, splits = feats
    cfg = EvalConfig(
        features=str(features), splits=str(splits), output_dir=str(tmp_path / "eval"), folds=[0],
        alphas=[0.2, 0.5], methods=[MethodConfig(head="mlp", features="predicted", head_kwargs={"hidden_dim": 8})],
        detector=DetectorTrainingConfig(max_epochs=60, patience=2, batch_size=8, lr=1e-2, num_threads=1),
        figures=False, progress=False,
    )  # fmt: skip
    run = run_evaluation(cfg).run["runs"][0]
    metrics = (tmp_path / "eval" / "runs" / "mlp_predicted" / "fold0" / "metrics.csv").read_text().splitlines()
    aurocs = [float(r.split(",")[metrics[0].split(",").index("val/auroc")]) for r in metrics[1:] if r.split(",")[
        metrics[0].split(",").index("val/auroc")]]  # fmt: skip
    assert run["epochs"] < 59  # stopped long before max_epochs
    best = int(np.argmax(aurocs))
    assert len(aurocs) <= best + 1 + 2  # no more than `patience` epochs after the best one
    assert all(a <= aurocs[best] for a in aurocs[best + 1 :])
    with pytest.raises(ConfigError, match="patience"):
        EvalConfig(features="x", detector=DetectorTrainingConfig(patience=0)).validate()


def test_pixel_feature_shards_hold_pooled_frames(tmp_path, tiny_rollouts):
    from foresight_pl.data.shards import iter_episodes
    from foresight_pl.features.frame_shards import write_pixel_features

    index = write_pixel_features(tiny_rollouts, tmp_path / "px", size=8, gray=True)
    assert index.feature_dims == {"pixels": 64}
    ep = next(iter_episodes(tiny_rollouts))
    got = next(iter_feature_episodes(tmp_path / "px", [ep.episode_id], kinds=["pixels"]))
    ref = ep.frames.astype(np.float64).reshape(len(ep.frames), 8, 8, 8, 8, 3).mean(axis=(2, 4)) / 255.0
    ref = (ref @ np.array([0.299, 0.587, 0.114])).reshape(len(ep.frames), -1)
    np.testing.assert_allclose(got["features"]["pixels"], ref, atol=2e-3)  # float16 storage
    assert got["label"] == ep.label and got["num_calls"] == len(ep.frames)
    assert json.loads((tmp_path / "px" / "index.json").read_text())["backbone"]["name"] == "pooled-pixels"
    with pytest.raises(DataError, match="already holds"):
        write_pixel_features(tiny_rollouts, tmp_path / "px")


def test_calibrated_rollout_scores_keep_every_alarm_and_standardise_per_call():
    from foresight_pl.conformal.calibration import calibrate_curves
    from foresight_pl.conformal.functional import first_alarm

    rng = np.random.default_rng(0)
    succ = [rng.uniform(0.2, 0.6, size=n) for n in (5, 7, 7, 6)]
    test = [rng.uniform(0.0, 1.0, size=n) for n in (3, 7, 10)]
    bands = [np.linspace(0.5, 0.7, 7), np.array([np.inf] * 7)]
    z, zb = calibrate_curves(succ, test, bands)
    stacked = np.full((4, 7), np.nan)
    for i, s in enumerate(succ):
        stacked[i, : len(s)] = s
    mu, sd = np.nanmean(stacked, 0), np.nanstd(stacked, 0)
    np.testing.assert_allclose(z[1], (test[1] - mu) / sd)
    np.testing.assert_allclose(z[2][7:], (test[2][7:] - mu[-1]) / sd[-1])  # held beyond the horizon
    assert np.all(np.isinf(zb[1]))
    for raw, cal in zip(test, z):
        assert first_alarm(raw, bands[0]) == first_alarm(cal, zb[0])


def test_data_split_ratios_option(tmp_path, tiny_rollouts, capsys):
    from foresight_pl.cli import main as foresight
    from foresight_pl.data.splits import Splits

    assert foresight(["data", "split", str(tiny_rollouts), "--ratios", "2:1:1", "--out", str(tmp_path / "s.json")]) == 0
    assert Splits.from_path(tmp_path / "s.json").ratios == (2, 1, 1)
    assert foresight(["data", "split", str(tiny_rollouts), "--ratios", "2:1", "--out", str(tmp_path / "t.json")]) == 2
    assert "three positive integers" in capsys.readouterr().err


def test_grid_pooling_is_the_block_means_of_the_patch_grid():
    from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone

    bb = VJEPA2Backbone(preset="tiny", pool_grid=2)  # 64 px / patch 16: a 4 x 4 grid of patches
    tokens = torch.randn(3, 16, 96)
    out = bb.pool(tokens)
    assert out.shape == (3, 4 * 96)
    grid = tokens.view(3, 4, 4, 96)
    top_right = grid[:, 0:2, 2:4].mean(dim=(1, 2))  # cell (0, 1): patch rows 0-1, columns 2-3
    torch.testing.assert_close(out[:, 96:192], top_right)
    torch.testing.assert_close(out.view(3, 4, 96).mean(1), tokens.mean(1), atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(VJEPA2Backbone(preset="tiny").pool(tokens), tokens.mean(1))
    with pytest.raises(ConfigError, match="pool_grid"):
        VJEPA2Backbone(preset="tiny", pool_grid=3)


def test_refit_on_val_trains_on_train_and_val_for_the_selected_epochs(tmp_path, feats, one_thread):
    import csv

    from foresight_pl.data.splits import Splits
    from foresight_pl.evaluation.config import DetectorTrainingConfig, EvalConfig, MethodConfig
    from foresight_pl.evaluation.protocol import run_evaluation
    from foresight_pl.io.checkpoints import safe_load

    features, splits = feats
    parts = {p: Splits.from_path(splits).episodes(0, p) for p in ("train", "val")}

    def run(refit: bool, out: str) -> dict:
        cfg = EvalConfig(
            features=str(features), splits=str(splits), output_dir=str(tmp_path / out), folds=[0], alphas=[0.2, 0.5],
            methods=[MethodConfig(head="mlp", features="predicted", head_kwargs={"hidden_dim": 8})],
            detector=DetectorTrainingConfig(max_epochs=8, batch_size=8, lr=1e-2, num_threads=1, refit_on_val=refit),
            figures=False, progress=False,
        )  # fmt: skip
        return run_evaluation(cfg).run["runs"][0]

    plain, refit = run(False, "plain"), run(True, "refit")
    fold_dir = tmp_path / "refit" / "runs" / "mlp_predicted" / "fold0"
    rows = list(csv.DictReader((fold_dir / "metrics.csv").read_text().splitlines()))
    aurocs = [float(r["val/auroc"]) for r in rows if r.get("val/auroc")]
    # the epoch count comes from the first fit's val/auroc curve (first best epoch, as ModelCheckpoint keeps it)
    assert refit["selected_epochs"] == plain["selected_epochs"] == int(np.argmax(aurocs)) + 1
    assert plain["refit_on_val"] is False and refit["refit_on_val"] is True
    # the refit: a fresh head on train + val, exactly that many epochs, no validation, its last epoch is kept
    assert refit["n_train"] == len(parts["train"]) + len(parts["val"]) and plain["n_train"] == len(parts["train"])
    refit_rows = list(csv.DictReader((fold_dir / "refit" / "metrics.csv").read_text().splitlines()))
    assert not any(r.get("val/auroc") for r in refit_rows)
    assert max(int(r["epoch"]) for r in refit_rows) + 1 == refit["selected_epochs"] == refit["epochs"]
    ckpt = safe_load(Path(refit["checkpoint"]), "refit checkpoint")
    assert Path(refit["checkpoint"]).parent == fold_dir / "refit" and ckpt["epoch"] + 1 == refit["selected_epochs"]
    assert json.loads((fold_dir / "refit" / "bands.json").read_text())["n_calib_successes"] > 0
    assert not (tmp_path / "plain" / "runs" / "mlp_predicted" / "fold0" / "refit").exists()
