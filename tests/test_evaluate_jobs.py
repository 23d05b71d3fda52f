"""`jobs: N` in an evaluate config: (method, fold) fits in N processes give the serial run's files exactly."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from foresight_pl.errors import ConfigError


@pytest.mark.slow
def test_parallel_fits_write_the_serial_scores_and_report(tmp_path, feature_set, one_thread):
    from foresight_pl.evaluation.config import DetectorTrainingConfig, EvalConfig, MethodConfig
    from foresight_pl.evaluation.protocol import run_evaluation

    features, splits_path = feature_set("jobs", num_episodes=36, dim=6, seed=0)
    lbfgs = {"batch_size": 4096, "cross_fit": 3, "module_args": {"optimizer": "lbfgs"}}
    cfg = EvalConfig(
        features=str(features), splits=str(splits_path), folds=[0], alphas=[0.2, 0.5],
        methods=[
            MethodConfig(head="mlp", features="predicted", head_kwargs={"hidden_dim": 8}),
            MethodConfig(head="binned_linear", features="predicted", head_kwargs={"num_bins": 2}, detector=lbfgs),
        ],
        detector=DetectorTrainingConfig(max_epochs=2, batch_size=8, lr=1e-2, num_threads=1),
        figures=False, progress=False,
    )  # fmt: skip
    serial = run_evaluation(replace(cfg, output_dir=str(tmp_path / "serial")))
    parallel = run_evaluation(replace(cfg, output_dir=str(tmp_path / "parallel"), jobs=2))
    # The same test scores and bands, line by line in the same order, so the same report.
    assert (tmp_path / "parallel" / "scores.jsonl").read_bytes() == (tmp_path / "serial" / "scores.jsonl").read_bytes()
    assert parallel.results == serial.results
    assert json.loads(parallel.files["json"].read_text()) == json.loads(serial.files["json"].read_text())
    keys = [(r["method"], r["fold"]) for r in parallel.run["runs"]]
    assert keys == [("mlp/predicted", 0), ("binned_linear/predicted", 0)]  # the config's order, not the finishing one
    assert (tmp_path / "parallel" / "runs" / "binned_linear_predicted" / "fold0" / "bands.json").is_file()


def test_jobs_below_one_is_refused(tmp_path):
    from foresight_pl.evaluation.config import EvalConfig

    with pytest.raises(ConfigError, match=r"`jobs` must be >= 1, found 0"):
        EvalConfig(features=str(tmp_path), jobs=0).validate()
