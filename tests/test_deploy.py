"""`foresight deploy`: one method cross-fitted on every rollout, its members and bands.json, through the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from foresight_pl.cli import main as foresight
from foresight_pl.errors import ConfigError


def _config(*binned_linear: tuple[str, str]) -> str:
    """An eval config: binned_linear rows (features, extra detector keys), then one MLP row that is not cross-fitted."""
    rows = "".join(
        f"""  - head: binned_linear
    features: {kind}
    head_kwargs: {{num_bins: 4}}
    detector: {{batch_size: 4096, weight_decay: 1.0e-4, max_epochs: 3, patience: 2, {extra},
               module_args: {{optimizer: lbfgs}}}}
"""
        for kind, extra in binned_linear
    )
    return (
        "alphas: [0.2, 0.5]\nband_scheme: jackknife\nmethods:\n" + rows
        + "  - {head: mlp, features: predicted, head_kwargs: {hidden_dim: 8}}\ndetector: {num_threads: 1}\n"
    )  # fmt: skip


CONFIG = _config(("predicted", "refit_on_val: true, cross_fit: 4"))


def _argv(tmp_path, features, config_text: str) -> list[str]:
    """`foresight deploy` arguments for a config written under tmp_path; output to tmp_path/out (no --method)."""
    config = tmp_path / "deploy.yaml"
    config.write_text(config_text)
    return ["deploy", "--config", str(config), "--features", str(features), "--output_dir", str(tmp_path / "out")]


def _deployed(tmp_path, features, config_text: str, method: str, capsys) -> tuple[list[str], str]:
    """Run `foresight deploy --method METHOD` (must succeed) -> (its arguments without --method, what it printed)."""
    argv = _argv(tmp_path, features, config_text)
    assert foresight([*argv, "--method", method]) == 0
    return argv, capsys.readouterr().out


def test_deploy_cross_fits_on_every_rollout_and_writes_what_the_monitor_reads(tmp_path, feature_set, capsys):
    from foresight_pl.conformal.callback import load_bands
    from foresight_pl.conformal.functional import fit_bands
    from foresight_pl.detectors.datamodule import FeatureDataModule
    from foresight_pl.detectors.module import FailureDetectorModule
    from foresight_pl.evaluation.ensemble import cross_fit_parts
    from foresight_pl.features.shards import read_feature_index

    features, _ = feature_set("deploy", num_episodes=40, dim=6, seed=0)
    out = tmp_path / "out"
    argv, printed = _deployed(tmp_path, features, CONFIG, "binned_linear/predicted", capsys)
    assert "deployed binned_linear/predicted: 4 cross-fitted members on 40 rollouts" in printed

    bands = load_bands(out / "bands.json")
    members = bands.payload["members"]
    assert len(members) == 4 and all(p.endswith("refit/best.ckpt") for p in members)
    assert bands.payload["round"] is None and bands.payload["combination"] == "cross_fit"
    assert bands.payload["n_calib_episodes"] == 40  # every rollout calibrates once, out of fold
    # Independent recomputation: the same parts, each member scoring the successes of its own calib part.
    index = read_feature_index(features)
    ids, labels = [e.episode_id for e in index.episodes], [int(e.label) for e in index.episodes]
    parts = cross_fit_parts(ids, labels, 4, seed=0)
    every = {p: list(ids) for p in ("train", "val", "calib", "test")}
    items = {it["episode_id"]: it for it in FeatureDataModule(str(features), split_episodes=every).episodes("calib")}
    oof = []
    for path, part in zip(members, parts):
        module = FailureDetectorModule.load_from_checkpoint(path, map_location="cpu")
        oof += module.score_episodes([items[e] for e in part["calib"] if int(items[e]["label"]) == 0])
    assert bands.payload["n_calib_successes"] == len(oof) == labels.count(0)
    for got, want in zip(bands.bands, fit_bands(oof, [0.2, 0.5], seed=0, scheme="jackknife")):
        assert got.alpha == want.alpha and np.allclose(got.delta, want.delta, atol=1e-12)
    summary = json.loads((out / "deploy.json").read_text())
    assert summary["members"] == members and summary["n_episodes"] == 40
    # its out-of-fold ROC-AUC: every rollout, failures too, scored by its own member (raw max), against sklearn
    from sklearn.metrics import roc_auc_score

    pool = [(path, e) for path, part in zip(members, parts) for e in part["calib"]]
    modules = {path: FailureDetectorModule.load_from_checkpoint(path, map_location="cpu") for path in members}
    maxima = [float(np.max(modules[p].score_episodes([items[e]])[0])) for p, e in pool]
    want = roc_auc_score([int(items[e]["label"]) for _, e in pool], maxima)
    assert summary["oof_auroc"] == pytest.approx(want, abs=1e-9)
    assert f"out-of-fold ROC-AUC {want:.3f}" in printed

    with pytest.raises(ConfigError, match=r"'nope/predicted' is not in the config, which lists"):
        foresight_raises([*argv, "--method", "nope/predicted"])
    with pytest.raises(ConfigError, match=r"has detector\.cross_fit 1; deploy cross-fits"):
        foresight_raises([*argv, "--method", "mlp/predicted"])
    with pytest.raises(ConfigError, match="expected --method LABEL"):
        foresight_raises(argv)
    assert foresight([*argv, "--method", "mlp/predicted"]) == 2  # the CLI prints the message, no traceback
    assert "foresight: error: foresight deploy: method 'mlp/predicted'" in capsys.readouterr().err


def foresight_raises(argv):
    from foresight_pl.evaluation.deploy import main

    main(argv[1:])


def test_deploy_train_only_tasks_train_every_member_and_calibrate_on_the_rest(tmp_path, feature_set, capsys):
    from foresight_pl.conformal.callback import load_bands
    from foresight_pl.features.shards import read_feature_index

    features, _ = feature_set("deploy_pooled", num_episodes=40, dim=6, seed=1)
    out = tmp_path / "out"
    argv = [*_argv(tmp_path, features, CONFIG), "--method", "binned_linear/predicted"]
    assert foresight([*argv, "--train_only_tasks", "task0"]) == 0
    index = read_feature_index(features)
    task0 = {e.episode_id for e in index.episodes if e.task == "task0"}
    summary = json.loads((out / "deploy.json").read_text())
    assert summary["n_train_only"] == len(task0) > 0 and summary["n_episodes"] == 40 - len(task0)
    bands = load_bands(out / "bands.json")
    assert bands.payload["n_calib_episodes"] == 40 - len(task0)  # the band rests on task1's rollouts alone
    n_succ = sum(int(e.label) == 0 for e in index.episodes if e.task == "task1")
    assert bands.payload["n_calib_successes"] == n_succ
    for bad in ("nope", "task0,task1"):
        assert foresight([*argv, "--train_only_tasks", bad]) == 2
        assert "expected some, not all, of the features' tasks ['task0', 'task1']" in capsys.readouterr().err


AUTO_CONFIG = _config(("predicted", "cross_fit: 3"), ("hidden", "cross_fit: 3"))


def test_deploy_auto_deploys_every_cross_fitted_method_and_names_the_best_out_of_fold(tmp_path, feature_set, capsys):
    from foresight_pl.conformal.callback import load_bands

    # the synthetic predicted latent carries the whole failure drift, the hidden one half of it
    features, _ = feature_set("deploy_auto", num_episodes=36, dim=6, seed=1)
    out = tmp_path / "out"
    _, printed = _deployed(tmp_path, features, AUTO_CONFIG, "auto", capsys)
    summary = json.loads((out / "deploy.json").read_text())
    cands = {c["method"]: c for c in summary["candidates"]}
    assert sorted(cands) == ["binned_linear/hidden", "binned_linear/predicted"]  # the mlp row is not cross-fitted
    for label, c in cands.items():
        own = json.loads((Path(c["dir"]) / "deploy.json").read_text())
        assert own["method"] == label and own["oof_auroc"] == c["oof_auroc"]  # each deployed on its own
        assert load_bands(own["bands"]).payload["members"] == own["members"]
        assert f"candidate {label}" in printed
    best = max(cands, key=lambda k: (cands[k]["oof_auroc"], k == "binned_linear/hidden"))  # a tie: the first name
    assert summary["selected"] == summary["method"] == best
    assert summary["bands"] == json.loads((Path(cands[best]["dir"]) / "deploy.json").read_text())["bands"]
    assert f"deployed {best}" in printed

    one = tmp_path / "one"  # one cross-fitted method: nothing to choose between
    one.mkdir()
    with pytest.raises(ConfigError, match=r"expected two or more methods with detector\.cross_fit >= 3"):
        foresight_raises([*_argv(one, features, CONFIG), "--method", "auto"])


def test_deploy_from_a_fresh_process_prints_no_lightning_banners(tmp_path, feature_set):
    import subprocess
    import sys

    # Lightning is first imported inside the quieting block here (a fresh process): its per-fit banners
    # ("GPU available: ...") must not reach the user, as in `foresight evaluate`.
    features, _ = feature_set("deploy_quiet", num_episodes=30, dim=4, seed=0)
    deploy = [*_argv(tmp_path, features, CONFIG), "--method", "binned_linear/predicted"]
    argv = [sys.executable, "-m", "foresight_pl", *deploy]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "deployed binned_linear/predicted: 4 cross-fitted members" in done.stdout
    assert "GPU available" not in done.stdout + done.stderr
