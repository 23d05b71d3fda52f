"""FeatureDataModule, FailureDetectorModule and the ConformalCalibration callback, in process."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import lightning.pytorch as pl
import numpy as np
import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint

from foresight_pl.conformal.callback import BANDS_KEY, PAPER_ALPHAS, ConformalCalibration, load_bands
from foresight_pl.conformal.functional import fit_bands
from foresight_pl.data.splits import make_splits
from foresight_pl.detectors.datamodule import FeatureDataModule, pad_collate
from foresight_pl.detectors.module import FailureDetectorModule, early_detection_weights
from foresight_pl.detectors.synthetic import write_synthetic_features
from foresight_pl.errors import CheckpointError, ConfigError, DataError

SMALL = {"hidden_dim": 16, "num_layers": 1, "num_heads": 2, "ff_dim": 32}


pytestmark = pytest.mark.usefixtures("one_thread")  # conftest: one torch thread per module


@pytest.fixture(scope="module")
def features(tmp_path_factory) -> Path:
    """48 synthetic episodes (D = 8) plus a splits.json made by the data package's make_splits."""
    out = tmp_path_factory.mktemp("feat")
    index = write_synthetic_features(out, 48, 8, seed=1, min_calls=6, max_calls=14, policy_dim=3)
    make_splits(SimpleNamespace(episodes=index.episodes, dataset="synthetic"), seed=0).to_path(out)
    return out


def test_paper_alpha_grid() -> None:
    assert PAPER_ALPHAS == (0.02, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.6, 0.7, 0.8, 0.9)


def test_early_detection_weights_hand_computed() -> None:
    mask = torch.tensor([[1, 1, 1, 1, 1, 0], [1, 1, 1, 0, 0, 0]], dtype=torch.bool)
    label = torch.tensor([1.0, 0.0])
    w = early_detection_weights(mask, label, "ramp", ramp_start=0.2, ramp_end=0.5)
    raw = torch.tensor([0.2, 0.6, 1.0, 1.0, 1.0])  # u = 0, .25, .5, .75, 1
    torch.testing.assert_close(w[0, :5], raw / raw.mean())
    assert w[0, 5] == 0 and w[1].tolist() == [1, 1, 1, 0, 0, 0]  # successes untouched, padding 0
    d = early_detection_weights(mask, label, "decay", decay_gain=5.0, decay_rate=3.0)
    raw = 1 + 5 * torch.exp(-3 * torch.tensor([0.0, 0.25, 0.5, 0.75, 1.0]))
    torch.testing.assert_close(d[0, :5], raw / raw.mean())
    n = early_detection_weights(mask, label, "none")
    assert n[0].tolist() == [1, 1, 1, 1, 1, 0]


def test_loss_is_class_weighted_masked_mean_bce() -> None:
    m = FailureDetectorModule(head="mlp", input_dim=3, early_weight="none")
    m.class_weights.copy_(torch.tensor([0.5, 2.0]))
    logits = torch.tensor([[0.3, -1.0, 9.0], [2.0, 0.5, 0.0]])
    batch = {"mask": torch.tensor([[1, 1, 0], [1, 1, 1]], dtype=torch.bool), "label": torch.tensor([1.0, 0.0])}
    bce = torch.nn.functional.binary_cross_entropy_with_logits
    fail = (bce(torch.tensor(0.3), torch.tensor(1.0)) + bce(torch.tensor(-1.0), torch.tensor(1.0))) / 2
    succ = sum(bce(torch.tensor(v), torch.tensor(0.0)) for v in (2.0, 0.5, 0.0)) / 3
    torch.testing.assert_close(m.loss(logits, batch), (2.0 * fail + 0.5 * succ) / 2)


def test_datamodule_parts_padding_and_feature_dim(features) -> None:
    dm = FeatureDataModule(str(features), kind="predicted", batch_size=5)
    assert dm.feature_dim == 8  # before setup: from index.json
    assert FeatureDataModule(str(features), kind="policy").feature_dim == 3
    ids = {p: [e["episode_id"] for e in dm.episodes(p)] for p in ("train", "val", "calib", "test")}
    assert sum(map(len, ids.values())) == 48 and len({i for v in ids.values() for i in v}) == 48
    assert len(ids["test"]) == 16 and len(ids["train"]) == 24  # 3 folds, then 6:1:1
    n_succ, n_fail = dm.class_counts("train")
    assert n_succ + n_fail == 24 and n_succ > 0 and n_fail > 0
    batch = next(iter(dm.val_dataloader()))
    lengths = batch["length"].tolist()
    assert batch["x"].shape == (len(lengths), max(lengths), 8) and batch["x"].dtype == torch.float32
    for i, n in enumerate(lengths):
        assert batch["mask"][i].tolist() == [True] * n + [False] * (max(lengths) - n)
        assert torch.all(batch["x"][i, n:] == 0)
        np.testing.assert_array_equal(batch["x"][i, :n].numpy(), dm.episodes("val")[i]["x"].numpy())


def test_datamodule_combined_kinds_concatenate_per_call(features) -> None:
    parts = {k: FeatureDataModule(str(features), kind=k) for k in ("hidden", "policy", "predicted")}
    both = FeatureDataModule(str(features), kind="policy+hidden")
    assert both.feature_dim == 3 + 8  # before setup: the parts' widths from index.json
    for part in ("train", "test"):
        for i, ep in enumerate(both.episodes(part)):
            pol, hid = parts["policy"].episodes(part)[i], parts["hidden"].episodes(part)[i]
            assert ep["episode_id"] == pol["episode_id"] == hid["episode_id"]
            # in the order named: policy's 3 columns first, then hidden's 8, call by call
            np.testing.assert_array_equal(ep["x"].numpy(), np.concatenate([pol["x"].numpy(), hid["x"].numpy()], 1))
    assert not np.array_equal(parts["hidden"].episodes("val")[0]["x"], parts["predicted"].episodes("val")[0]["x"])


def test_datamodule_bad_input(features, tmp_path) -> None:
    with pytest.raises(ConfigError, match=r"data\.kind"):
        FeatureDataModule(str(features), kind="latent")
    plain = tmp_path / "plain"
    write_synthetic_features(plain, 6, 4, seed=0)
    with pytest.raises(DataError, match=r"requested feature kind 'policy' is not in the shards, which hold \['hidden'"):
        FeatureDataModule(str(plain), kind="policy")
    with pytest.raises(DataError, match=r"'hidden\+policy' needs \['policy'\], not in the shards"):
        FeatureDataModule(str(plain), kind="hidden+policy")
    with pytest.raises(DataError, match=r"'hidden\+pixels' needs \['pixels'\].*add_pixel_features"):
        FeatureDataModule(str(plain), kind="hidden+pixels")
    for bad in ("hidden+", "hidden+hidden", "hidden,predicted"):
        with pytest.raises(ConfigError, match=r"data\.kind"):
            FeatureDataModule(str(plain), kind=bad)
    with pytest.raises(DataError, match=r"split file .* not found"):
        FeatureDataModule(str(plain)).setup()
    dm = FeatureDataModule(str(plain), split_episodes={"train": ["syn_00000"], "val": [], "calib": [], "test": []})
    with pytest.raises(DataError, match=r"the train part needs failures and successes.*found 1 episodes"):
        dm.setup()


def _fit(features: Path, root: Path, split_episodes=None, **module_kw) -> tuple[pl.Trainer, FailureDetectorModule]:
    pl.seed_everything(0, verbose=False)
    dm = FeatureDataModule(str(features), batch_size=8, split_episodes=split_episodes)
    model = FailureDetectorModule(head="transformer", head_kwargs=SMALL, lr=3e-3, **module_kw)
    trainer = pl.Trainer(
        max_epochs=3,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        default_root_dir=root,
        callbacks=[
            ModelCheckpoint(monitor="val/auroc", mode="max", filename="best"),
            ConformalCalibration(alphas=[0.1, 0.5, 0.9], quantile="linear", seed=3),
        ],
    )
    trainer.fit(model, datamodule=dm)
    return trainer, model


def test_fit_calibrates_bands_with_best_weights(features, tmp_path) -> None:
    trainer, model = _fit(features, tmp_path)
    best = Path(trainer.checkpoint_callback.best_model_path)
    assert best.name == "best.ckpt"
    ckpt = torch.load(best, map_location="cpu", weights_only=False)
    payload = ckpt[BANDS_KEY]
    on_disk = json.loads((best.parent / "bands.json").read_text())
    assert payload == on_disk == model.bands
    assert payload["checkpoint"] == "best.ckpt" and payload["feature_kind"] == "predicted"
    assert [b["alpha"] for b in payload["bands"]] == [0.1, 0.5, 0.9]
    assert ckpt["hyper_parameters"]["input_dim"] == 8

    # Independent recomputation: reload the best weights, score the calibration successes, fit again.
    reloaded = FailureDetectorModule.load_from_checkpoint(best)
    assert reloaded.head.input_dim == 8 and reloaded.bands == payload
    dm = FeatureDataModule(str(features))
    calib = dm.episodes("calib")
    succ = [s for s, e in zip(reloaded.score_episodes(calib), calib) if e["label"] == 0]
    assert payload["n_calib_successes"] == len(succ) > 0
    assert payload["calib_episode_ids"] == [e["episode_id"] for e in calib if e["label"] == 0]
    expected = fit_bands(succ, [0.1, 0.5, 0.9], quantile="linear", seed=3)
    bandset = load_bands(best)
    for got, exp in zip(bandset.bands, expected):
        np.testing.assert_allclose(got.delta, exp.delta, rtol=0, atol=1e-6)
        assert got.quantile == "linear" and got.n_calib == len(succ)
    np.testing.assert_array_equal(load_bands(best.parent / "bands.json").for_alpha(0.5).delta, bandset.bands[1].delta)
    with pytest.raises(DataError, match=r"no band for alpha=0.2; available: \[0.1, 0.5, 0.9\]"):
        bandset.for_alpha(0.2)
    # Scores of the trained model: failures should score higher on this drifting data.
    test = dm.episodes("test")
    top = [s.max() for s in reloaded.score_episodes(test)]
    labels = [e["label"] for e in test]
    assert np.mean([t for t, y in zip(top, labels) if y]) > np.mean([t for t, y in zip(top, labels) if not y])


def test_calibration_split_without_successes(features, tmp_path) -> None:
    dm = FeatureDataModule(str(features))
    parts = dm.split_ids()
    labels = {e["episode_id"]: e["label"] for p in parts for e in dm.episodes(p)}
    parts["calib"] = [e for e in parts["calib"] if labels[e] == 1]
    with pytest.raises(DataError, match=r"calibration split \(round 0\).*found none among \d+ episodes, all failures"):
        _fit(features, tmp_path, split_episodes=parts)


def test_module_bad_config(features, tmp_path) -> None:
    from foresight_pl.errors import PluginError

    with pytest.raises(PluginError, match="Did you mean 'transformer'"):
        FailureDetectorModule(head="transfomer")
    with pytest.raises(ConfigError, match="early_weight"):
        FailureDetectorModule(early_weight="late")
    model = FailureDetectorModule(head="mlp", input_dim=5)
    trainer = pl.Trainer(logger=False, enable_progress_bar=False, enable_model_summary=False, max_epochs=1,
                         default_root_dir=tmp_path)  # fmt: skip
    with pytest.raises(
        ConfigError, match=r"model\.input_dim is 5 but the datamodule's predicted features have width 8"
    ):
        trainer.fit(model, datamodule=FeatureDataModule(str(features)))
    x = pad_collate([{"x": torch.zeros(3, 7), "label": 0, "episode_id": "a", "task": "t", "failure_onset": None}])
    with pytest.raises(DataError, match="width 5"):
        model(x["x"], x["mask"])
    with pytest.raises(CheckpointError, match="no 'foresight_bands' key"):
        path = Path(trainer.default_root_dir) / "plain.ckpt"
        torch.save({"state_dict": {}}, path)
        load_bands(path)


def test_score_episodes_equals_head_on_each_episode() -> None:
    torch.manual_seed(0)
    model = FailureDetectorModule(head="lstm", input_dim=4).train()  # score_episodes switches to eval and back
    episodes = [{"x": torch.randn(n, 4)} for n in (5, 2, 9)]
    got = model.score_episodes(episodes, batch_size=2)
    assert model.training
    model.eval()
    with torch.no_grad():
        for g, e in zip(got, episodes):
            assert g.shape == (len(e["x"]),) and g.dtype == np.float64
            np.testing.assert_allclose(g, torch.sigmoid(model.head(e["x"][None]))[0].numpy(), atol=1e-6)


def test_callback_without_checkpoint_writes_bands_in_root_dir(features, tmp_path) -> None:
    with pytest.raises(ConfigError, match=r"strictly between 0 and 1, found 1\.0"):
        ConformalCalibration(alphas=[0.1, 1.0])
    pl.seed_everything(0, verbose=False)
    calib = ConformalCalibration(alphas=[0.5])
    trainer = pl.Trainer(
        max_epochs=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
        callbacks=[calib],
    )
    model = FailureDetectorModule(head="mlp", head_kwargs={"hidden_dim": 8})
    dm = FeatureDataModule(str(features))
    trainer.fit(model, datamodule=dm)
    assert calib.bands_path == tmp_path / "bands.json"
    payload = json.loads(calib.bands_path.read_text())
    assert payload["checkpoint"] is None and payload == model.bands
    # No checkpoint: the final weights were used.
    calib_eps = dm.episodes("calib")
    succ = [s for s, e in zip(model.score_episodes(calib_eps), calib_eps) if e["label"] == 0]
    np.testing.assert_allclose(load_bands(calib.bands_path).bands[0].delta, fit_bands(succ, [0.5])[0].delta, atol=1e-9)
