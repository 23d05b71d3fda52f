"""`foresight demo`: the stages run from the shipped configs and chain through files on disk.

The full default demo (150 episodes) takes minutes; here the data/predictor/extract stages run on a
handful of episodes, and the evaluate stage on a small rollout set with features written by features.shards.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from foresight_pl.cli import main as foresight
from foresight_pl.data.shards import read_index
from foresight_pl.demo import DEMO_ROWS, run_demo
from foresight_pl.errors import ConfigError
from foresight_pl.evaluation.report import recompute_results
from foresight_pl.features.shards import read_feature_index, write_feature_shards


def test_data_stage_only(tmp_path, capsys):
    import torch

    before = torch.get_num_threads()
    argv = ["demo", "--out", str(tmp_path / "d"), "--episodes", "3", "--stages", "data", "--workers", "1"]
    assert foresight(argv) == 0  # the default data: PyBullet sim
    out = capsys.readouterr().out
    assert "[1/7] simulating 3 rollouts (sim" in out and "[4/7] splitting" in out and "demo finished" in out
    assert "[5/7]" not in out  # later stages were not asked for
    assert (tmp_path / "d" / "rollouts" / "splits.json").is_file()
    assert torch.get_num_threads() == before  # --threads 1 is undone for the rest of this process


@pytest.mark.slow
def test_predictor_and_extract_stages_chain_through_disk(tmp_path, capsys):
    out = tmp_path / "demo"
    argv = ["demo", "--out", str(out), "--episodes", "4", "--pretrain-episodes", "6", "--predictor-epochs", "1",
            "--stages", "data,predictor,extract", "--data", "synthetic"]  # fmt: skip
    assert foresight(argv) == 0
    printed = capsys.readouterr().out
    assert "$ foresight fit --config" in printed and "$ foresight extract --config" in printed  # the commands
    assert (out / "predictor" / "checkpoints" / "best.ckpt").is_file()
    # The predictor trained on its own rollouts: none of them is an evaluation episode.
    pretrain, evaluation = read_index(out / "pretrain"), read_index(out / "rollouts")
    assert {e.extra["seed"] for e in pretrain.episodes} == {1} and {e.extra["seed"] for e in evaluation.episodes} == {0}
    eval_ids = set(evaluation.episode_ids)
    index = read_feature_index(out / "features")
    assert sorted(e.episode_id for e in index.episodes) == sorted(eval_ids)
    assert {"hidden", "predicted"} <= set(index.feature_dims)
    # the demo's binned_linear/pixels+edges row: 8 x 8 pooled RGB and 8 x 8 cells of six tensor entries
    assert (index.feature_dims["pixels"], index.feature_dims["edges"]) == (192, 384)
    assert index.backbone["predictor_checkpoint"]["path"].endswith("best.ckpt")


def test_evaluate_stage_from_prepared_features(tmp_path, capsys):
    out = tmp_path / "demo"
    data = run_demo(out, episodes=36, seed=0, size=32, show_next=False, data="synthetic")
    rng = np.random.default_rng(0)
    records = []
    for rec in data["index"].episodes:
        drift = np.linspace(0, 2.0 * rec.label, rec.num_calls)[:, None]
        base = rng.normal(size=(rec.num_calls, 6)).astype(np.float32)
        records.append({"episode_id": rec.episode_id, "label": rec.label, "task": rec.task, "policy": rec.policy,
                        "exec_horizon": rec.exec_horizon, "failure_onset": rec.failure_onset,
                        "predicted": base + drift, "hidden": base + 0.5 * drift,
                        "pixels": rng.random((rec.num_calls, 192), dtype=np.float32),
                        "edges": rng.random((rec.num_calls, 384), dtype=np.float32) * 1e-2})  # fmt: skip
    write_feature_shards(records, out / "features", backbone_info={"name": "test"})
    capsys.readouterr()

    assert foresight(["demo", "--out", str(out), "--stages", "evaluate", "--detector-epochs", "1"]) == 0
    printed = capsys.readouterr().out
    assert "[7/7] evaluating" in printed and "[9/9] fold" in printed and "(--full: all 9)" in printed
    rows = [line for line in printed.splitlines() if line.startswith("| ") and "/" in line.split("|")[1]]
    # the demo's rows of configs/demo/eval.yaml, in its order
    assert [r.split("|")[1].strip() for r in rows] == list(DEMO_ROWS)
    results = json.loads((out / "eval" / "results.json").read_text())
    assert results == recompute_results(out / "eval" / "scores.jsonl")
    run = json.loads((out / "eval" / "run.json").read_text())
    # configs/demo/eval.yaml: width-64 heads, 8-bin linear heads, 1 epoch from --detector-epochs.
    assert run["config"]["detector"]["max_epochs"] == 1
    assert (run["config"]["modulation"], run["config"]["split_fraction"]) == ("std", 0.5)
    for m in run["config"]["methods"]:
        kwargs = m["head_kwargs"]
        assert kwargs == {"num_bins": 8} if m["head"] == "binned_linear" else kwargs["hidden_dim"] == 64
        # binned_linear alone is scored by the smoothed per-call probability (cpu_small's small-data choice)
        smoothing = m["detector"].get("module_args", {}).get("score_smoothing")
        assert smoothing == (0.3 if m["head"] == "binned_linear" else None)
        assert m["detector"].get("cross_fit", 1) == (5 if m["head"] == "binned_linear" else 1)
    binned = [r for r in run["runs"] if r["head"] == "binned_linear"]
    assert binned and all(r["cross_fit"] == 5 and len(r["members"]) == 5 for r in binned)
    assert run["config"]["jobs"] == 2  # the fits ran in two processes
    assert list((out / "eval" / "figures").glob("curve_*.png"))


def test_full_runs_every_row_of_the_demo_config_and_the_default_its_demo_rows(tmp_path):
    from foresight_pl.demo import configs_root, demo_rows
    from foresight_pl.evaluation.config import parse_eval_config

    cfg = configs_root()
    args = ["--config", str(cfg / "eval/cpu_small.yaml"), "--config", str(cfg / "demo/eval.yaml"), "--features", "f"]
    nine = [
        "mlp/predicted", "lstm/predicted", "transformer/predicted", "mlp/hidden", "lstm/hidden", "transformer/hidden",
        "binned_linear/predicted", "binned_linear/hidden", "binned_linear/pixels+edges",
    ]  # fmt: skip
    assert [m.label for m in demo_rows(parse_eval_config(args), cfg, full=True).methods] == nine
    assert [m.label for m in demo_rows(parse_eval_config(args), cfg).methods] == list(DEMO_ROWS)
    # the kept rows are the --full rows themselves: the same settings, so the same numbers
    full = {m.label: m for m in parse_eval_config(args).methods}
    assert all(m == full[m.label] for m in demo_rows(parse_eval_config(args), cfg).methods)
    # a config without the demo's rows is named, not run with fewer rows
    (tmp_path / "demo").mkdir()
    (tmp_path / "demo" / "eval.yaml").write_text("methods:\n  - {head: mlp, features: predicted}\n")
    other = parse_eval_config(["--config", str(tmp_path / "demo" / "eval.yaml"), "--features", "f"])
    with pytest.raises(ConfigError, match=r"the demo's rows \['transformer/predicted'.* pass --full"):
        demo_rows(other, tmp_path / "demo" / "eval.yaml")


def test_the_shipped_configs_are_the_top_level_ones():
    from foresight_pl.demo import configs_root

    # package data in a wheel (test_demo_wheel.py); in the checkout one folder, not a copy to keep in step
    assert configs_root().resolve() == (Path(__file__).resolve().parents[1] / "configs").resolve()


def test_bad_stage_names_and_missing_checkpoint(tmp_path):
    with pytest.raises(ConfigError, match=r"expected some of \['data', 'predictor', 'extract', 'evaluate'\]"):
        foresight_demo_raises(["demo", "--out", str(tmp_path), "--stages", "data,train"])
    with pytest.raises(ConfigError, match=r"evaluate stage needs at least 30 episodes .* found --episodes 3"):
        foresight_demo_raises(["demo", "--out", str(tmp_path), "--episodes", "3"])
    with pytest.raises(ConfigError, match="no predictor checkpoint"):
        foresight_demo_raises(["demo", "--out", str(tmp_path), "--stages", "extract"])


def foresight_demo_raises(argv):
    from foresight_pl.demo import main

    main(argv[1:])
