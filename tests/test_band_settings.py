"""Evaluate-config band settings (modulation, split_fraction) and score smoothing reach the fitted bands."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from foresight_pl.conformal.functional import fit_bands
from foresight_pl.data.splits import Splits
from foresight_pl.detectors.module import FailureDetectorModule
from foresight_pl.errors import ConfigError
from foresight_pl.evaluation.config import DetectorTrainingConfig, EvalConfig, MethodConfig
from foresight_pl.features.shards import iter_feature_episodes


def test_evaluate_fits_bands_with_the_configured_settings_on_smoothed_scores(tmp_path, feature_set, one_thread):
    from foresight_pl.evaluation.protocol import run_evaluation

    features, splits = feature_set("bandset", num_episodes=96, dim=5, seed=4)
    method = MethodConfig(
        head="binned_linear", features="hidden", head_kwargs={"num_bins": 2},
        detector={"module_args": {"score_smoothing": 0.5}},
    )  # fmt: skip
    cfg = EvalConfig(
        features=str(features), splits=str(splits), output_dir=str(tmp_path / "eval"), folds=[0], alphas=[0.2, 0.5],
        methods=[method], figures=False, progress=False, modulation="std", split_fraction=0.5,
        detector=DetectorTrainingConfig(max_epochs=3, batch_size=8, lr=1e-2, num_threads=1),
    )  # fmt: skip
    run = run_evaluation(cfg.validate()).run["runs"][0]
    payload = json.loads(Path(run["bands"]).read_text())
    assert payload["modulation"] == "std" and payload["split_fraction"] == 0.5 and payload["score_smoothing"] == 0.5
    # Independent recomputation: the checkpoint's per-call probabilities of the calibration successes, smoothed
    # by a hand loop, banded by fit_bands with std / 0.5.
    module = FailureDetectorModule.load_from_checkpoint(run["checkpoint"], map_location="cpu", score_smoothing=None)
    eps = {e["episode_id"]: e for e in iter_feature_episodes(features, kinds=["hidden"])}
    calib = [i for i in Splits.from_path(splits).episodes(0, "calib") if int(eps[i]["label"]) == 0]
    raw = module.score_episodes([{"x": torch.as_tensor(np.asarray(eps[i]["features"]["hidden"]))} for i in calib])
    smoothed = []
    for r in raw:
        s = [r[0]]
        for v in r[1:]:
            s.append(0.5 * v + 0.5 * s[-1])
        smoothed.append(np.array(s))
    expected = fit_bands(smoothed, [0.2, 0.5], modulation="std", split_fraction=0.5, seed=0)
    assert payload["n_calib_successes"] == len(calib)
    for band, ref in zip(payload["bands"], expected):
        assert band["n_mean"] == ref.n_mean == len(calib) // 2
        np.testing.assert_allclose(band["sigma"], ref.sigma, atol=1e-5)
        np.testing.assert_allclose([float(v) for v in band["delta"]], ref.delta, atol=1e-5)


@pytest.mark.parametrize("bad", [0.0, 1.0, 1.5])
def test_split_fraction_outside_the_unit_interval_is_refused(bad):
    with pytest.raises(ConfigError, match="split_fraction"):
        EvalConfig(features="x", split_fraction=bad).validate()


def test_evaluate_band_scheme_jackknife_reaches_every_band(tmp_path, feature_set, one_thread):
    from foresight_pl.evaluation.protocol import run_evaluation

    features, splits = feature_set("bandjk", num_episodes=96, dim=5, seed=5)
    cfg = EvalConfig(
        features=str(features), splits=str(splits), output_dir=str(tmp_path / "eval"), folds=[0], alphas=[0.2, 0.5],
        methods=[MethodConfig(head="binned_linear", features="hidden", head_kwargs={"num_bins": 2})], figures=False,
        progress=False, modulation="std", band_scheme="jackknife",
        detector=DetectorTrainingConfig(max_epochs=2, batch_size=8, lr=1e-2, num_threads=1),
    )  # fmt: skip
    run = run_evaluation(cfg.validate()).run["runs"][0]
    payload = json.loads(Path(run["bands"]).read_text())
    module = FailureDetectorModule.load_from_checkpoint(run["checkpoint"], map_location="cpu")
    eps = {e["episode_id"]: e for e in iter_feature_episodes(features, kinds=["hidden"])}
    calib = [i for i in Splits.from_path(splits).episodes(0, "calib") if int(eps[i]["label"]) == 0]
    raw = module.score_episodes([{"x": torch.as_tensor(np.asarray(eps[i]["features"]["hidden"]))} for i in calib])
    expected = fit_bands(raw, [0.2, 0.5], modulation="std", scheme="jackknife")
    assert payload["scheme"] == "jackknife"
    for band, ref in zip(payload["bands"], expected):
        assert band["scheme"] == "jackknife" and band["n_mean"] == band["n_score"] == len(calib)
        np.testing.assert_allclose([float(v) for v in band["delta"]], ref.delta, atol=1e-5)


def test_unknown_band_scheme_is_refused():
    with pytest.raises(ConfigError, match="band_scheme"):
        EvalConfig(features="x", band_scheme="loo").validate()  # type: ignore[arg-type]
