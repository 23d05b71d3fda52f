"""Multi-head detectors: cross-validated ensembles (`detector.ensemble: K`) and cross-fitted calibration
(`detector.cross_fit: K`): their parts, averaging, and the protocol against a recomputation."""

from __future__ import annotations

import numpy as np
import pytest

from foresight_pl.errors import ConfigError, DataError
from foresight_pl.evaluation.ensemble import cross_fit_parts, mean_curves, member_splits


def _pool(n_fail: int, n_succ: int) -> tuple[list[str], list[int]]:
    ids = [f"ep{i:03d}" for i in range(n_fail + n_succ)]
    return ids, [1] * n_fail + [0] * n_succ


def test_member_splits_partition_the_pool_stratified_and_deterministic():
    ids, labels = _pool(13, 11)
    splits = member_splits(ids, labels, 3, seed=0)
    vals = [set(s["val"]) for s in splits]
    assert set().union(*vals) == set(ids) and sum(map(len, vals)) == len(ids)  # disjoint, covering
    label_of = dict(zip(ids, labels))
    for s, v in zip(splits, vals):
        assert set(s["train"]) == set(ids) - v  # each member trains on everything it does not validate on
        n_fail = sum(label_of[e] for e in v)
        assert abs(n_fail - 13 / 3) < 1 and abs(len(v) - n_fail - 11 / 3) < 1.5  # stratified by label
    assert member_splits(ids, labels, 3, seed=0) == splits
    order = np.random.default_rng(1).permutation(len(ids))  # the input order does not change the parts
    shuffled = member_splits([ids[i] for i in order], [labels[i] for i in order], 3, seed=0)
    assert [set(s["val"]) for s in shuffled] == vals
    assert [set(s["val"]) for s in member_splits(ids, labels, 3, seed=1)] != vals


def test_member_splits_refuse_parts_without_both_labels_and_k_below_two():
    ids, labels = _pool(2, 10)
    with pytest.raises(DataError, match="without both"):
        member_splits(ids, labels, 3)
    with pytest.raises(ConfigError, match="K >= 2"):
        member_splits(ids, labels, 1)
    with pytest.raises(DataError, match="distinct ids"):
        member_splits(["a", "a"], [0, 1], 2)


def test_mean_curves_is_the_per_call_mean_and_checks_lengths():
    a = [np.array([0.2, 0.4]), np.array([1.0])]
    b = [np.array([0.6, 0.0]), np.array([0.5])]
    out = mean_curves([a, b])
    assert np.allclose(out[0], [0.4, 0.2]) and np.allclose(out[1], [0.75])
    with pytest.raises(DataError, match="lengths"):
        mean_curves([a, [np.array([0.1]), np.array([0.5])]])
    with pytest.raises(DataError, match="numbers of episodes"):
        mean_curves([a, b[:1]])
    with pytest.raises(DataError, match="no member scores"):
        mean_curves([])


def test_ensemble_evaluation_averages_members_selected_on_their_own_parts(tmp_path, feature_set, one_thread):
    from foresight_pl.conformal.functional import fit_bands
    from foresight_pl.data.splits import Splits
    from foresight_pl.detectors.datamodule import FeatureDataModule
    from foresight_pl.detectors.module import FailureDetectorModule
    from foresight_pl.evaluation.config import DetectorTrainingConfig, EvalConfig, MethodConfig
    from foresight_pl.evaluation.protocol import run_evaluation
    from foresight_pl.evaluation.records import read_scores

    features, splits_path = feature_set("ensemble", num_episodes=48, dim=6, seed=0)
    cfg = EvalConfig(
        features=str(features), splits=str(splits_path), output_dir=str(tmp_path / "eval"), folds=[0],
        alphas=[0.2, 0.5], methods=[MethodConfig(head="mlp", features="predicted", head_kwargs={"hidden_dim": 8})],
        detector=DetectorTrainingConfig(max_epochs=4, batch_size=8, lr=1e-2, num_threads=1, ensemble=3),
        figures=False, progress=False,
    )  # fmt: skip
    out = run_evaluation(cfg)
    info = out.run["runs"][0]
    sp = Splits.from_path(splits_path)
    pool = set(sp.episodes(0, "train")) | set(sp.episodes(0, "val"))
    members = info["members"]
    assert info["ensemble"] == 3 and len(members) == 3
    vals = [set(m["val_ids"]) for m in members]
    assert set().union(*vals) == pool and sum(map(len, vals)) == len(pool)  # every pool rollout validates once
    assert info["n_train"] + info["n_val"] == len(pool)

    # Independent recomputation: each member checkpoint scores the test and calibration parts; the detector's
    # scores are their per-call mean and its bands are fitted on the mean calibration-success curves.
    dm = FeatureDataModule(str(features), str(splits_path), round=0, kind="predicted")
    test, calib = dm.episodes("test"), dm.episodes("calib")
    modules = [FailureDetectorModule.load_from_checkpoint(m["checkpoint"], map_location="cpu") for m in members]
    test_scores = [np.mean([mod.score_episodes([ep])[0] for mod in modules], axis=0) for ep in test]
    episodes, bands = read_scores(out.files["scores"])
    by_id = {e.episode_id: e.scores for e in episodes}
    for ep, expected in zip(test, test_scores):
        assert np.allclose(by_id[ep["episode_id"]], expected, atol=1e-6)
    succ = [ep for ep in calib if int(ep["label"]) == 0]
    calib_mean = [np.mean([mod.score_episodes([ep])[0] for mod in modules], axis=0) for ep in succ]
    expected_bands = fit_bands(calib_mean, [0.2, 0.5], seed=0)
    for fb, eb in zip(sorted(bands, key=lambda b: b.alpha), expected_bands):
        assert np.allclose(fb.delta, eb.delta, atol=1e-6)
    assert info["n_calib_successes"] == len(succ)
    # a member alone scores differently (the mean is not one member's curve)
    assert not np.allclose(modules[0].score_episodes(test[:1])[0], test_scores[0])

    with pytest.raises(ConfigError, match="choose one"):
        EvalConfig(features="x", detector=DetectorTrainingConfig(ensemble=2, refit_on_val=True)).validate()
    with pytest.raises(ConfigError, match="ensemble must be >= 1"):
        EvalConfig(features="x", detector=DetectorTrainingConfig(ensemble=0)).validate()


def test_cross_fit_parts_cover_the_pool_once_and_never_train_on_their_calib_part():
    ids, labels = _pool(17, 13)
    parts = cross_fit_parts(ids, labels, 5, seed=0)
    calibs = [set(p["calib"]) for p in parts]
    assert set().union(*calibs) == set(ids) and sum(map(len, calibs)) == len(ids)  # every rollout calibrates once
    label_of = dict(zip(ids, labels))
    for j, p in enumerate(parts):
        train, val, calib = set(p["train"]), set(p["val"]), set(p["calib"])
        assert not (train & val or train & calib or val & calib)
        assert train | val | calib == set(ids)
        assert val == calibs[(j + 1) % 5]  # member j selects on the next member's calib part
        assert {label_of[e] for e in calib} == {0, 1} and {label_of[e] for e in val} == {0, 1}
        assert abs(sum(label_of[e] for e in calib) - 17 / 5) < 1  # stratified by label
    assert cross_fit_parts(ids, labels, 5, seed=0) == parts
    assert cross_fit_parts(ids, labels, 5, seed=1) != parts


def test_cross_fit_parts_refuse_k_below_three_and_parts_without_both_labels():
    ids, labels = _pool(10, 10)
    with pytest.raises(ConfigError, match="K >= 3"):
        cross_fit_parts(ids, labels, 2)
    ids, labels = _pool(3, 20)
    with pytest.raises(DataError, match="without both"):
        cross_fit_parts(ids, labels, 5)


def test_cross_fit_evaluation_calibrates_on_every_pool_success_out_of_fold(tmp_path, feature_set, one_thread):
    from foresight_pl.conformal.functional import fit_bands
    from foresight_pl.data.splits import Splits
    from foresight_pl.detectors.datamodule import FeatureDataModule
    from foresight_pl.detectors.module import FailureDetectorModule
    from foresight_pl.evaluation.config import DetectorTrainingConfig, EvalConfig, MethodConfig
    from foresight_pl.evaluation.protocol import run_evaluation
    from foresight_pl.evaluation.records import read_scores

    features, splits_path = feature_set("cross_fit", num_episodes=60, dim=6, seed=0)
    cfg = EvalConfig(
        features=str(features), splits=str(splits_path), output_dir=str(tmp_path / "eval"), folds=[0],
        alphas=[0.2, 0.5], band_scheme="jackknife",
        methods=[MethodConfig(head="mlp", features="predicted", head_kwargs={"hidden_dim": 8})],
        detector=DetectorTrainingConfig(
            max_epochs=3, batch_size=8, lr=1e-2, num_threads=1, cross_fit=4, refit_on_val=True
        ),
        figures=False, progress=False,
    )  # fmt: skip
    out = run_evaluation(cfg)
    info = out.run["runs"][0]
    sp = Splits.from_path(splits_path)
    pool = set(sp.episodes(0, "train")) | set(sp.episodes(0, "val")) | set(sp.episodes(0, "calib"))
    members = info["members"]
    assert info["cross_fit"] == 4 and info["ensemble"] == 1 and len(members) == 4
    calibs = [set(m["calib_ids"]) for m in members]
    assert set().union(*calibs) == pool and sum(map(len, calibs)) == len(pool) == info["n_calib"]

    # Independent recomputation: test = the members' per-call mean; the bands = fit_bands on every pool success,
    # each scored by the member whose calib part holds it.
    dm = FeatureDataModule(str(features), str(splits_path), round=0, kind="predicted")
    modules = [FailureDetectorModule.load_from_checkpoint(m["checkpoint"], map_location="cpu") for m in members]
    test = dm.episodes("test")
    episodes, bands = read_scores(out.files["scores"])
    by_id = {e.episode_id: e.scores for e in episodes}
    for ep in test:
        expected = np.mean([mod.score_episodes([ep])[0] for mod in modules], axis=0)
        assert np.allclose(by_id[ep["episode_id"]], expected, atol=1e-6)
    pool_items = {it["episode_id"]: it for part in ("train", "val", "calib") for it in dm.episodes(part)}
    oof = [
        mod.score_episodes([pool_items[e]])[0]
        for mod, m in zip(modules, members)
        for e in m["calib_ids"]
        if int(pool_items[e]["label"]) == 0
    ]
    assert info["n_calib_successes"] == len(oof) == sum(int(pool_items[e]["label"]) == 0 for e in pool)
    expected_bands = fit_bands(oof, [0.2, 0.5], seed=0, scheme="jackknife")
    for fb, eb in zip(sorted(bands, key=lambda b: b.alpha), expected_bands):
        assert np.allclose(fb.delta, eb.delta, atol=1e-6)
    # the fold's bands.json (for the monitor with the member checkpoints) holds the same bands
    from foresight_pl.conformal.callback import load_bands

    written = load_bands(info["bands"])
    assert written.payload["members"] == [m["checkpoint"] for m in members]
    assert written.payload["combination"] == "cross_fit" and written.payload["n_calib_successes"] == len(oof)
    for wb, eb in zip(written.bands, expected_bands):
        assert wb.alpha == eb.alpha and np.allclose(wb.delta, eb.delta, atol=1e-12)
    # the out-of-fold ROC-AUC (the report's selection): every pool rollout, failures too, scored by its own member,
    # the raw rollout score; sklearn as the reference, on every band line of the fold
    from sklearn.metrics import roc_auc_score

    pool_ids = [e for m in members for e in m["calib_ids"]]
    owner = {e: mod for mod, m in zip(modules, members) for e in m["calib_ids"]}
    maxima = [float(np.max(owner[e].score_episodes([pool_items[e]])[0])) for e in pool_ids]
    want = roc_auc_score([int(pool_items[e]["label"]) for e in pool_ids], maxima)
    assert info["oof_auroc"] == pytest.approx(want, abs=1e-9)
    assert all(b.extra["oof_auroc"] == pytest.approx(want, abs=1e-9) for b in bands)
    # a success scored by a member that trained on it is not what calibrated the band
    trained_on = next(mod for mod, m in zip(modules, members) if m["calib_ids"] != members[0]["calib_ids"])
    first = next(e for e in members[0]["calib_ids"] if int(pool_items[e]["label"]) == 0)
    assert not np.allclose(trained_on.score_episodes([pool_items[first]])[0], oof[0])


def test_pool_auroc_with_the_calibrated_rollout_score_standardises_by_the_pool_successes():
    from sklearn.metrics import roc_auc_score

    from foresight_pl.evaluation.config import DetectorTrainingConfig, EvalConfig
    from foresight_pl.evaluation.protocol import _pool_auroc

    rng = np.random.default_rng(0)
    # successes are unsure at the first calls (high, spread scores there): raw and calibrated maxima rank differently
    spread = np.linspace(2.0, 0.1, 12)
    curves = [rng.normal(0.0, 1.0, 12) * spread for _ in range(30)] + [rng.normal(0.8, 0.3, 12) for _ in range(10)]
    labels = [0] * 30 + [1] * 10
    cfg = EvalConfig(features="x", detector=DetectorTrainingConfig(rollout_score="calibrated"))
    succ = np.stack(curves[:30])
    mu, sigma = succ.mean(0), np.maximum(succ.std(0), 1e-8)  # ddof 0, as the band's moments
    want = roc_auc_score(labels, [float(np.max((c - mu) / sigma)) for c in curves])
    got = _pool_auroc(cfg, curves, labels, curves[:30])
    assert got == pytest.approx(want, abs=1e-12)
    raw = roc_auc_score(labels, [float(np.max(c)) for c in curves])
    assert abs(raw - want) > 0.05  # the calibrated branch is what was tested, not the raw one
    assert _pool_auroc(cfg, curves[:30], labels[:30], curves[:30]) is None  # one class: no ROC-AUC


@pytest.mark.parametrize(
    ("settings", "message"),
    [({"cross_fit": 2}, "cross_fit must be 1"), ({"cross_fit": 0}, "cross_fit must be 1"),
     ({"cross_fit": 3, "ensemble": 3}, "choose one"),
     ({"train_only_weight": 0.0}, r"train_only_weight must be in \(0, 1\]"),
     ({"train_only_weight": 1.5}, r"train_only_weight must be in \(0, 1\]")],
)  # fmt: skip
def test_cross_fit_settings_are_checked(settings, message):
    from foresight_pl.evaluation.config import DetectorTrainingConfig, EvalConfig

    with pytest.raises(ConfigError, match=message):
        EvalConfig(features="x", detector=DetectorTrainingConfig(**settings)).validate()


def test_train_only_episodes_train_every_member_and_never_select_or_calibrate(tmp_path, one_thread):
    from types import SimpleNamespace

    from foresight_pl.data.splits import make_splits
    from foresight_pl.detectors.synthetic import write_synthetic_features
    from foresight_pl.evaluation.config import DetectorTrainingConfig, EvalConfig, MethodConfig
    from foresight_pl.evaluation.protocol import run_evaluation
    from foresight_pl.evaluation.records import read_scores

    index = write_synthetic_features(tmp_path / "f", num_episodes=60, dim=6, seed=0)
    splits = make_splits(SimpleNamespace(episodes=index.episodes, dataset="toy"), seed=0, ratios=(4, 2, 2),
                         train_only_tasks=["task0"])  # fmt: skip
    splits_path = splits.to_path(tmp_path / "splits.json")
    extra = set(splits.train_only())
    assert extra == {e.episode_id for e in index.episodes if e.task == "task0"}
    cfg = EvalConfig(
        features=str(tmp_path / "f"), splits=str(splits_path), output_dir=str(tmp_path / "eval"), folds=[0],
        alphas=[0.2], band_scheme="jackknife",
        methods=[MethodConfig(head="mlp", features="predicted", head_kwargs={"hidden_dim": 8})],
        detector=DetectorTrainingConfig(max_epochs=2, batch_size=8, lr=1e-2, num_threads=1, cross_fit=3),
        figures=False, progress=False,
    )  # fmt: skip
    info = run_evaluation(cfg).run["runs"][0]
    tested_pool = {e for p in ("train", "val", "calib") for e in splits.episodes(0, p)} - extra
    calibs = [set(m["calib_ids"]) for m in info["members"]]
    assert set().union(*calibs) == tested_pool and info["n_calib"] == len(tested_pool)
    for m in info["members"]:
        assert not set(m["val_ids"]) & extra and not set(m["calib_ids"]) & extra
    # every member's train part: the tested pool outside its val and calib parts, plus every train-only episode
    from foresight_pl.evaluation.protocol import _member_parts, train_only_ids

    parts = _member_parts(cfg, cfg.methods[0], 0, tmp_path / "f", splits_path, train_only_ids(splits_path))
    for part, m in zip(parts, info["members"]):
        assert part["val"] == m["val_ids"] and part["calib"] == m["calib_ids"]
        assert set(part["train"]) == (tested_pool - set(m["val_ids"]) - set(m["calib_ids"])) | extra
    episodes, _ = read_scores(tmp_path / "eval" / "scores.jsonl")
    assert {e.episode_id for e in episodes} == set(splits.episodes(0, "test")) and not extra & {
        e.episode_id for e in episodes
    }


def test_train_only_weight_reaches_the_fit(tmp_path, one_thread):
    from types import SimpleNamespace

    import torch

    from foresight_pl.data.splits import make_splits
    from foresight_pl.detectors.synthetic import write_synthetic_features
    from foresight_pl.evaluation.config import DetectorTrainingConfig, EvalConfig, MethodConfig
    from foresight_pl.evaluation.protocol import run_evaluation

    index = write_synthetic_features(tmp_path / "f", num_episodes=48, dim=4, seed=2)
    splits = make_splits(SimpleNamespace(episodes=index.episodes, dataset="toy"), seed=0, ratios=(4, 2, 2),
                         train_only_tasks=["task1"])  # fmt: skip
    splits_path = splits.to_path(tmp_path / "splits.json")
    cfg = EvalConfig(
        features=str(tmp_path / "f"), splits=str(splits_path), output_dir=str(tmp_path / "eval"), folds=[1],
        alphas=[0.2], methods=[MethodConfig(head="mlp", features="predicted", head_kwargs={"hidden_dim": 4})],
        detector=DetectorTrainingConfig(max_epochs=1, batch_size=8, num_threads=1, train_only_weight=0.25),
        figures=False, progress=False,
    )  # fmt: skip
    info = run_evaluation(cfg).run["runs"][0]
    label = {e.episode_id: int(e.label) for e in index.episodes}
    extra = set(splits.train_only())
    v = {e: (0.25 if e in extra else 1.0) for e in splits.episodes(1, "train")}
    succ = sum(w for e, w in v.items() if label[e] == 0)
    fail = sum(w for e, w in v.items() if label[e] == 1)
    total = succ + fail
    state = torch.load(info["checkpoint"], map_location="cpu", weights_only=False)["state_dict"]
    assert info["n_train_only"] == len(extra) > 0
    assert torch.allclose(state["class_weights"], torch.tensor([total / (2 * succ), total / (2 * fail)]))
