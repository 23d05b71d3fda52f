"""Full-batch L-BFGS detector fits and per-method detector settings (issue 15, round 4)."""

from __future__ import annotations

import math
from pathlib import Path

import lightning.pytorch as pl
import numpy as np
import pytest
from sklearn.linear_model import LogisticRegression

from foresight_pl.detectors.datamodule import FeatureDataModule
from foresight_pl.detectors.module import FailureDetectorModule
from foresight_pl.errors import ConfigError
from foresight_pl.evaluation.config import DetectorTrainingConfig, EvalConfig, MethodConfig, method_detector


@pytest.fixture(scope="module")
def feats(feature_set) -> tuple[Path, Path]:
    return feature_set("lbfgs", num_episodes=36, dim=5, seed=3)


def _fit(tmp_path: Path, dm: FeatureDataModule, module: FailureDetectorModule, epochs: int) -> None:
    trainer = pl.Trainer(
        max_epochs=epochs, accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
        enable_model_summary=False, num_sanity_val_steps=0, default_root_dir=tmp_path, enable_checkpointing=False,
        limit_val_batches=0,
    )  # fmt: skip
    trainer.fit(module, datamodule=dm)


def test_lbfgs_binned_linear_reaches_the_l2_logistic_optimum_of_sklearn(tmp_path, feats, one_thread):
    """Per bin, the head's loss + (λ/2)‖W‖² is sklearn's L2 logistic regression with C = 1 / (λ·N) and
    row weights (class weight of the rollout) / T_rollout, so the fitted weights must equal sklearn's."""
    features, splits = feats
    lam, num_bins = 0.05, 2
    dm = FeatureDataModule(str(features), str(splits), round=0, kind="hidden", batch_size=1000)
    module = FailureDetectorModule(
        head="binned_linear", head_kwargs={"num_bins": num_bins}, weight_decay=lam, early_weight="none",
        optimizer="lbfgs", lbfgs_iterations=100,
    )  # fmt: skip
    _fit(tmp_path, dm, module, epochs=4)
    train = dm.episodes("train")
    labels = np.array([int(e["label"]) for e in train])
    n, n_fail = len(labels), int(labels.sum())
    class_w = np.where(labels == 1, n / (2.0 * n_fail), n / (2.0 * (n - n_fail)))
    bin_calls = int(module.head.bin_calls)
    assert bin_calls == math.ceil(np.median([len(e["x"]) for e in train]) / num_bins)
    for b in range(num_bins):
        rows, y, w = [], [], []
        for e, cw in zip(train, class_w):
            x = e["x"].numpy().astype(np.float64)
            part = x[b * bin_calls : (b + 1) * bin_calls] if b < num_bins - 1 else x[b * bin_calls :]
            rows.append(part)
            y += [int(e["label"])] * len(part)
            w += [cw / len(x)] * len(part)
        ref = LogisticRegression(C=1.0 / (lam * n), tol=1e-10, max_iter=10_000)
        ref.fit(np.concatenate(rows), np.array(y), sample_weight=np.array(w))
        np.testing.assert_allclose(module.head.weight[b].detach().numpy(), ref.coef_[0], atol=2e-3, rtol=2e-3)
        assert module.head.bias[b].item() == pytest.approx(float(ref.intercept_[0]), abs=2e-3)


def test_episode_weights_give_sklearns_sample_weighted_optimum(tmp_path, feats, one_thread):
    """With per-episode weights v_i (train-only episodes of other tasks), the loss is Σ v_i·c_i·ℓ_i / Σ v_i with
    class weights from the weighted counts: sklearn's L2 logistic regression with C = 1 / (λ·Σv) and row
    weights v_i·c_i / T_i."""
    features, splits = feats
    lam = 0.05
    probe = FeatureDataModule(str(features), str(splits), round=0, kind="hidden")
    ids = [e["episode_id"] for e in probe.episodes("train")]
    weights = {e: 0.3 for e in ids[::2]}  # every other training episode counts 0.3
    dm = FeatureDataModule(str(features), str(splits), round=0, kind="hidden", batch_size=1000, episode_weights=weights)
    module = FailureDetectorModule(
        head="binned_linear", head_kwargs={"num_bins": 1}, weight_decay=lam, early_weight="none",
        optimizer="lbfgs", lbfgs_iterations=100,
    )  # fmt: skip
    _fit(tmp_path, dm, module, epochs=4)
    train = dm.episodes("train")
    labels = np.array([int(e["label"]) for e in train])
    v = np.array([weights.get(e["episode_id"], 1.0) for e in train])
    total, fail = v.sum(), v[labels == 1].sum()
    class_w = np.where(labels == 1, total / (2.0 * fail), total / (2.0 * (total - fail)))
    assert np.allclose(module.class_weights.numpy(), [total / (2.0 * (total - fail)), total / (2.0 * fail)])
    rows = np.concatenate([e["x"].numpy().astype(np.float64) for e in train])
    y = np.concatenate([[int(e["label"])] * len(e["x"]) for e in train])
    w = np.concatenate([[vi * cw / len(e["x"])] * len(e["x"]) for e, vi, cw in zip(train, v, class_w)])
    ref = LogisticRegression(C=1.0 / (lam * total), tol=1e-10, max_iter=10_000).fit(rows, y, sample_weight=w)
    np.testing.assert_allclose(module.head.weight[0].detach().numpy(), ref.coef_[0], atol=2e-3, rtol=2e-3)
    # ... and it is not the unweighted optimum
    n, n_fail = len(labels), labels.sum()
    plain_cw = np.where(labels == 1, n / (2.0 * n_fail), n / (2.0 * (n - n_fail)))
    plain_w = np.concatenate([[cw / len(e["x"])] * len(e["x"]) for e, cw in zip(train, plain_cw)])
    plain = LogisticRegression(C=1.0 / (lam * n), tol=1e-10, max_iter=10_000).fit(rows, y, sample_weight=plain_w)
    assert np.abs(ref.coef_[0] - plain.coef_[0]).max() > 1e-2
    with pytest.raises(ConfigError, match="finite positive weights"):
        FeatureDataModule(str(features), str(splits), episode_weights={ids[0]: 0.0})


def test_lbfgs_needs_the_whole_training_split_in_one_batch(tmp_path, feats, one_thread):
    features, splits = feats
    dm = FeatureDataModule(str(features), str(splits), round=0, kind="hidden", batch_size=4)
    module = FailureDetectorModule(head="binned_linear", optimizer="lbfgs")
    with pytest.raises(ConfigError, match=r"data.batch_size >= \d+ training episodes, found 4"):
        _fit(tmp_path, dm, module, epochs=1)
    with pytest.raises(ConfigError, match=r"model\.optimizer"):
        FailureDetectorModule(head="mlp", optimizer="sgd")
    with pytest.raises(ConfigError, match="lbfgs_iterations"):
        FailureDetectorModule(head="mlp", optimizer="lbfgs", lbfgs_iterations=0)


def test_method_detector_overrides_merge_and_refuse_unknown_keys():
    shared = DetectorTrainingConfig(batch_size=16, lr=1e-3, module_args={"standardize": True, "call_feature": False})
    m = MethodConfig(
        head="binned_linear", features="hidden",
        detector={"batch_size": 4096, "weight_decay": 1e-4, "module_args": {"optimizer": "lbfgs"}},
    )  # fmt: skip
    det = method_detector(shared, m)
    assert (det.batch_size, det.weight_decay, det.lr) == (4096, 1e-4, 1e-3)
    assert det.module_args == {"standardize": True, "call_feature": False, "optimizer": "lbfgs"}
    assert shared.batch_size == 16 and "optimizer" not in shared.module_args  # the shared settings are untouched
    assert method_detector(shared, MethodConfig()) == shared
    with pytest.raises(ConfigError, match=r"detector: unknown key 'batchsize'\. Did you mean 'batch_size'\?"):
        method_detector(shared, MethodConfig(detector={"batchsize": 8}))
    with pytest.raises(ConfigError, match=r"detector\.batch_size: expected int, found 'big'"):
        method_detector(shared, MethodConfig(detector={"batch_size": "big"}))
    with pytest.raises(ConfigError, match=r"detector\.patience: expected int \| None, found '8'"):
        method_detector(shared, MethodConfig(detector={"patience": "8"}))  # shared patience is None: still typed
    with pytest.raises(ConfigError, match=r"detector\.refit_on_val: expected bool, found 1"):
        method_detector(shared, MethodConfig(detector={"refit_on_val": 1}))
    unbounded = MethodConfig(detector={"patience": None})
    assert method_detector(DetectorTrainingConfig(patience=5), unbounded).patience is None
    bad = MethodConfig(head="mlp", features="hidden", detector={"ensemble": 3, "refit_on_val": True})
    with pytest.raises(ConfigError, match=r"method 'mlp/hidden': detector\.ensemble > 1"):
        EvalConfig(features="x", methods=[bad]).validate()


def test_evaluate_trains_each_method_with_its_own_detector_settings(tmp_path, feats, one_thread):
    from foresight_pl.evaluation.protocol import run_evaluation
    from foresight_pl.io.checkpoints import safe_load

    features, splits = feats
    methods = [
        MethodConfig(head="binned_linear", features="hidden", name="adam", head_kwargs={"num_bins": 2}),
        MethodConfig(
            head="binned_linear", features="hidden", name="lbfgs", head_kwargs={"num_bins": 2},
            detector={"batch_size": 1000, "weight_decay": 1e-3, "max_epochs": 3, "module_args": {"optimizer": "lbfgs"}},
        ),
    ]  # fmt: skip
    cfg = EvalConfig(
        features=str(features), splits=str(splits), output_dir=str(tmp_path / "eval"), folds=[0], alphas=[0.2, 0.5],
        methods=methods, figures=False, progress=False,
        detector=DetectorTrainingConfig(
            max_epochs=5, batch_size=4, lr=1e-2, num_threads=1, module_args={"standardize": True}
        ),
    )  # fmt: skip
    runs = {r["method"]: r for r in run_evaluation(cfg.validate()).run["runs"]}
    hp = {k: safe_load(Path(r["checkpoint"]), "checkpoint")["hyper_parameters"] for k, r in runs.items()}
    assert hp["adam"]["optimizer"] == "adam" and hp["adam"]["weight_decay"] == 1e-2
    assert hp["lbfgs"]["optimizer"] == "lbfgs" and hp["lbfgs"]["weight_decay"] == 1e-3
    assert hp["lbfgs"]["standardize"] is True  # the shared module_args still apply
    assert runs["adam"]["epochs"] == 5 and runs["lbfgs"]["epochs"] == 3
