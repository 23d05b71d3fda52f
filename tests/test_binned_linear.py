"""binned_linear: one linear read-out per stage of calls (issue 15) — formula, horizon, checkpoints, why."""

from __future__ import annotations

from pathlib import Path

import lightning.pytorch as pl
import numpy as np
import pytest
import torch
from sklearn.metrics import roc_auc_score

from foresight_pl.detectors.binned_linear import BinnedLinearHead
from foresight_pl.detectors.datamodule import FeatureDataModule
from foresight_pl.detectors.module import FailureDetectorModule
from foresight_pl.detectors.synthetic import write_synthetic_features
from foresight_pl.errors import ConfigError, DataError

pytestmark = pytest.mark.usefixtures("one_thread")


def test_logit_is_the_linear_read_out_of_the_calls_bin():
    torch.manual_seed(0)
    head = BinnedLinearHead(5, num_bins=4, bin_calls=3).eval()
    x = torch.randn(2, 15, 5)
    logits = head(x)
    w, c = head.weight.detach().numpy(), head.bias.detach().numpy()
    for t in range(15):
        b = min(t // 3, 3)  # calls 9..14 all read with the last bin
        np.testing.assert_allclose(logits[:, t].detach().numpy(), x[:, t].numpy() @ w[b] + c[b], rtol=1e-5, atol=1e-6)
    state = head.init_state(2)
    for t in range(15):
        logit, state = head.step(x[:, t], state)
        torch.testing.assert_close(logit, logits[:, t], rtol=1e-5, atol=1e-6)


def test_horizon_spreads_the_bins_over_a_median_rollout():
    head = BinnedLinearHead(3, num_bins=8)
    head.set_horizon(50.0)
    assert int(head.bin_calls) == 7  # ⌈50 / 8⌉
    assert head.bins(torch.arange(60)).tolist() == [min(t // 7, 7) for t in range(60)]
    head.set_horizon(3.0)
    assert int(head.bin_calls) == 1
    for bad in (0.0, float("nan")):
        with pytest.raises(ConfigError, match="median training length"):
            head.set_horizon(bad)
    with pytest.raises(ConfigError, match="num_bins"):
        BinnedLinearHead(3, num_bins=0)


def test_module_sets_the_horizon_from_training_rollouts_and_checkpoints_keep_it(tmp_path: Path):
    from types import SimpleNamespace

    from foresight_pl.data.splits import make_splits

    index = write_synthetic_features(tmp_path / "f", num_episodes=30, dim=4, seed=1)
    splits = make_splits(SimpleNamespace(episodes=index.episodes, dataset="toy"), n_folds=3, seed=0, ratios=(4, 2, 2))
    splits_path = splits.to_path(tmp_path / "splits.json")
    dm = FeatureDataModule(str(tmp_path / "f"), str(splits_path), round=0, kind="hidden", batch_size=8)
    module = FailureDetectorModule(head="binned_linear", head_kwargs={"num_bins": 4}, lr=1e-2, standardize=True)
    trainer = pl.Trainer(
        max_epochs=1, accelerator="cpu", logger=False, enable_progress_bar=False, enable_model_summary=False,
        num_sanity_val_steps=0, default_root_dir=tmp_path, enable_checkpointing=False,
    )  # fmt: skip
    trainer.fit(module, datamodule=dm)
    median = float(np.median([len(it["x"]) for it in dm.episodes("train")]))
    inner = module.head.inner
    assert int(inner.bin_calls) == int(np.ceil(median / 4)) > 1
    trainer.save_checkpoint(tmp_path / "m.ckpt")
    again = FailureDetectorModule.load_from_checkpoint(tmp_path / "m.ckpt")
    assert int(again.head.inner.bin_calls) == int(inner.bin_calls)
    test = dm.episodes("test")
    for a, b in zip(module.score_episodes(test), again.score_episodes(test)):
        np.testing.assert_allclose(a, b, atol=1e-6)


def _fit(head: str, x: torch.Tensor, y: torch.Tensor, **kwargs) -> FailureDetectorModule:
    """A few hundred full-batch Adam steps of FailureDetectorModule's own loss."""
    torch.manual_seed(0)
    module = FailureDetectorModule(head=head, input_dim=x.shape[-1], lr=3e-2, weight_decay=0.0, **kwargs)
    inner = getattr(module.head, "inner", module.head)
    if hasattr(inner, "set_horizon"):
        inner.set_horizon(float(x.shape[1]))
    batch = {"x": x, "mask": torch.ones(x.shape[:2], dtype=torch.bool), "label": y}
    opt = torch.optim.Adam(module.parameters(), lr=3e-2)
    for _ in range(300):
        opt.zero_grad()
        module.loss(module(x, batch["mask"]), batch).backward()
        opt.step()
    return module.eval()


def test_stage_dependent_signal_is_read_by_bins_and_missed_by_one_shared_read_out():
    # A failure shows as feature 0 going up in the first half of the rollout and down in the second (the same
    # pixel means "object still on the table" early and "object dropped" late). One read-out shared by every
    # call cannot use it; a read-out per stage can.
    rng = np.random.default_rng(0)
    n, T = 200, 20
    y = rng.integers(0, 2, n)
    x = rng.normal(size=(n, T, 3))
    sign = np.where(np.arange(T) < T // 2, 1.0, -1.0)
    x[:, :, 0] += 1.5 * (2 * y[:, None] - 1) * sign[None, :] * 0.5
    xt, yt = torch.tensor(x, dtype=torch.float32), torch.tensor(y, dtype=torch.float32)
    aucs = {}
    for name, kw in (("binned", {"num_bins": 2}), ("shared", {"num_bins": 1})):
        module = _fit("binned_linear", xt[:100], yt[:100], head_kwargs=kw)
        with torch.no_grad():
            logits = module(xt[100:]).numpy()
        aucs[name] = roc_auc_score(y[100:], logits.max(1))  # the rollout score: max over calls, test half
    assert aucs["binned"] > 0.9 and aucs["shared"] < 0.7, aucs


def _np_bin_moments(eps: list[np.ndarray], weights: list[float], bin_calls: int, num_bins: int, floor: float):
    """Hand recomputation of the per-bin weighted success moments (ddof 0, std floored)."""
    rows = [(min(t // bin_calls, num_bins - 1), e[t], w) for e, w in zip(eps, weights) for t in range(len(e))]
    mean, std = np.zeros((num_bins, eps[0].shape[1])), np.ones((num_bins, eps[0].shape[1]))
    for k in range(num_bins):
        xs = np.array([x for b, x, _ in rows if b == k])
        ws = np.array([w for b, _, w in rows if b == k])
        mean[k] = (ws[:, None] * xs).sum(0) / ws.sum()
        std[k] = np.sqrt((ws[:, None] * (xs - mean[k]) ** 2).sum(0) / ws.sum())
    return mean, np.maximum(std, floor)


def test_success_deviation_adds_the_squared_distance_from_the_bins_successes():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    head = BinnedLinearHead(3, num_bins=3, bin_calls=4, success_deviation=True, deviation_floor=0.2).eval()
    assert tuple(head.weight.shape) == (3, 6)
    succ = [rng.normal(size=(12, 3)) * [1.0, 0.05, 3.0] for _ in range(5)]  # feature 1 nearly constant: the floor
    weights = [1.0, 0.1, 1.0, 0.5, 1.0]
    head.set_success_statistics([torch.tensor(e, dtype=torch.float32) for e in succ], weights)
    mean, std = _np_bin_moments(succ, weights, 4, 3, 0.2)
    np.testing.assert_allclose(head.success_mean.numpy(), mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(head.success_std.numpy(), std, rtol=1e-5, atol=1e-6)
    assert np.all(head.success_std.numpy()[:, 1] == np.float32(0.2))
    x = torch.randn(2, 14, 3)
    logits = head(x)
    w, c = head.weight.detach().numpy(), head.bias.detach().numpy()
    for t in range(14):
        b = min(t // 4, 2)
        xt = x[:, t].numpy()
        feats = np.concatenate([xt, ((xt - mean[b]) / std[b]) ** 2], axis=1)
        np.testing.assert_allclose(logits[:, t].detach().numpy(), feats @ w[b] + c[b], rtol=1e-4, atol=1e-5)
    state = head.init_state(2)
    for t in range(14):
        logit, state = head.step(x[:, t], state)
        torch.testing.assert_close(logit, logits[:, t], rtol=1e-5, atol=1e-5)
    # a bin that no success reaches holds the last one that some success does
    short = BinnedLinearHead(3, num_bins=4, bin_calls=2, success_deviation=True)
    short.set_success_statistics([torch.tensor(e[:5], dtype=torch.float32) for e in succ])
    torch.testing.assert_close(short.success_mean[3], short.success_mean[2])
    with pytest.raises(ConfigError, match="needs success_deviation=True"):
        BinnedLinearHead(3).set_success_statistics([torch.zeros(4, 3)])
    with pytest.raises(ConfigError, match="deviation_floor"):
        BinnedLinearHead(3, success_deviation=True, deviation_floor=0.0)


def test_success_deviation_reads_a_failure_that_moves_any_way_from_the_successes():
    # A failure displaces one random feature by ±2 (a dropped object lands anywhere): no direction separates the
    # classes, so a linear read-out per bin is near chance; the squared distance from the successes is not.
    rng = np.random.default_rng(1)
    n, T, D = 240, 8, 4
    y = rng.integers(0, 2, n)
    x = rng.normal(size=(n, T, D))
    for i in np.flatnonzero(y):
        x[i, :, rng.integers(D)] += rng.choice([-2.5, 2.5])
    x_t, y_t = torch.tensor(x, dtype=torch.float32), torch.tensor(y, dtype=torch.float32)
    tr, te = slice(0, 160), slice(160, None)
    aucs = {}
    for deviation in (False, True):
        torch.manual_seed(0)
        kwargs = {"num_bins": 2, "success_deviation": deviation}
        module = FailureDetectorModule(head="binned_linear", head_kwargs=kwargs, input_dim=D, lr=3e-2, weight_decay=0.0)
        module.head.set_horizon(float(T))
        if deviation:
            module.head.set_success_statistics([x_t[i] for i in range(160) if y[i] == 0])
        batch = {"x": x_t[tr], "mask": torch.ones(160, T, dtype=torch.bool), "label": y_t[tr]}
        opt = torch.optim.Adam(module.parameters(), lr=3e-2)
        for _ in range(300):
            opt.zero_grad()
            module.loss(module(x_t[tr], batch["mask"]), batch).backward()
            opt.step()
        scores = module.eval()(x_t[te]).max(1).values.detach().numpy()
        aucs[deviation] = roc_auc_score(y[te], scores)
    assert aucs[False] < 0.7 and aucs[True] > 0.95, aucs


def test_module_fits_success_statistics_on_standardised_weighted_training_successes(tmp_path: Path):
    from types import SimpleNamespace

    from foresight_pl.data.splits import make_splits

    index = write_synthetic_features(tmp_path / "f", num_episodes=30, dim=4, seed=2)
    splits = make_splits(SimpleNamespace(episodes=index.episodes, dataset="toy"), n_folds=3, seed=0, ratios=(4, 2, 2))
    splits_path = splits.to_path(tmp_path / "splits.json")
    train_ids = splits.episodes(0, "train")
    weights = {e: 0.25 for e in train_ids[::2]}  # some training rollouts down-weighted (train-only episodes)
    dm = FeatureDataModule(str(tmp_path / "f"), str(splits_path), round=0, kind="hidden", batch_size=64,
                           episode_weights=weights)  # fmt: skip
    module = FailureDetectorModule(head="binned_linear", head_kwargs={"num_bins": 3, "success_deviation": True},
                                   standardize=True, optimizer="lbfgs", weight_decay=1e-3)  # fmt: skip
    trainer = pl.Trainer(
        max_epochs=2, accelerator="cpu", logger=False, enable_progress_bar=False, enable_model_summary=False,
        num_sanity_val_steps=0, default_root_dir=tmp_path, enable_checkpointing=False,
    )  # fmt: skip
    trainer.fit(module, datamodule=dm)
    items = dm.episodes("train")
    allx = np.concatenate([it["x"].numpy() for it in items]).astype(np.float64)
    mu, sd = allx.mean(0), allx.std(0)  # the input transform's statistics: every training call, unweighted
    succ = [(it["x"].numpy() - mu) / sd for it in items if int(it["label"]) == 0]
    w = [weights.get(it["episode_id"], 1.0) for it in items if int(it["label"]) == 0]
    inner = module.head.inner
    mean, std = _np_bin_moments(succ, w, int(inner.bin_calls), 3, 0.1)
    np.testing.assert_allclose(inner.success_mean.numpy(), mean, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(inner.success_std.numpy(), std, rtol=1e-4, atol=1e-4)
    trainer.save_checkpoint(tmp_path / "m.ckpt")
    again = FailureDetectorModule.load_from_checkpoint(tmp_path / "m.ckpt")
    torch.testing.assert_close(again.head.inner.success_mean, inner.success_mean)
    test = dm.episodes("test")
    for a, b in zip(module.score_episodes(test), again.score_episodes(test)):
        np.testing.assert_allclose(a, b, atol=1e-6)


def test_success_statistics_refuse_no_successes_and_the_wrong_width():
    head = BinnedLinearHead(3, num_bins=2, success_deviation=True)
    with pytest.raises(DataError, match="success deviation needs training successes, found none"):
        head.set_success_statistics([])
    with pytest.raises(DataError, match=r"success calls of width 3 expected, found \(4, 5\)"):
        head.set_success_statistics([torch.zeros(4, 5)])
