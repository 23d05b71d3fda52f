"""Cross-fitted calibration (`detector.cross_fit: K`): the parts, and the protocol against a recomputation."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from foresight_pl.errors import ConfigError, DataError
from foresight_pl.evaluation.ensemble import cross_fit_parts


def _pool(n_fail: int, n_succ: int) -> tuple[list[str], list[int]]:
    ids = [f"ep{i:03d}" for i in range(n_fail + n_succ)]
    return ids, [1] * n_fail + [0] * n_succ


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


def test_cross_fit_evaluation_calibrates_on_every_pool_success_out_of_fold(tmp_path, one_thread):
    from foresight_pl.conformal.functional import fit_bands
    from foresight_pl.data.splits import Splits, make_splits
    from foresight_pl.detectors.datamodule import FeatureDataModule
    from foresight_pl.detectors.module import FailureDetectorModule
    from foresight_pl.detectors.synthetic import write_synthetic_features
    from foresight_pl.evaluation.config import DetectorTrainingConfig, EvalConfig, MethodConfig
    from foresight_pl.evaluation.protocol import run_evaluation
    from foresight_pl.evaluation.records import read_scores

    index = write_synthetic_features(tmp_path / "f", num_episodes=60, dim=6, seed=0)
    splits = make_splits(SimpleNamespace(episodes=index.episodes, dataset="toy"), n_folds=3, seed=0, ratios=(4, 2, 2))
    splits_path = splits.to_path(tmp_path / "splits.json")
    cfg = EvalConfig(
        features=str(tmp_path / "f"), splits=str(splits_path), output_dir=str(tmp_path / "eval"), folds=[0],
        alphas=[0.2, 0.5], band_scheme="jackknife",
        methods=[MethodConfig(head="mlp", features="predicted", head_args={"hidden_dim": 8})],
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
    dm = FeatureDataModule(str(tmp_path / "f"), str(splits_path), round=0, kind="predicted")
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
    # a success scored by a member that trained on it is not what calibrated the band
    trained_on = next(mod for mod, m in zip(modules, members) if m["calib_ids"] != members[0]["calib_ids"])
    first = next(e for e in members[0]["calib_ids"] if int(pool_items[e]["label"]) == 0)
    assert not np.allclose(trained_on.score_episodes([pool_items[first]])[0], oof[0])


@pytest.mark.parametrize(
    ("settings", "message"),
    [({"cross_fit": 2}, "cross_fit must be 1"), ({"cross_fit": 0}, "cross_fit must be 1"),
     ({"cross_fit": 3, "ensemble": 3}, "choose one")],
)  # fmt: skip
def test_cross_fit_settings_are_checked(settings, message):
    from foresight_pl.evaluation.config import DetectorTrainingConfig, EvalConfig

    with pytest.raises(ConfigError, match=message):
        EvalConfig(features="x", detector=DetectorTrainingConfig(**settings)).validate()
