"""Baselines (foresight_pl.baselines): score functions on hand-computable cases, success-only training checked
on the data each method receives, and `foresight evaluate` end to end with baselines beside a head."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import yaml
from torch import nn

from foresight_pl.baselines import scores as S
from foresight_pl.baselines.data import pseudo_sequence, safe_pad_actions
from foresight_pl.baselines.logpzo import LogpZOBaseline
from foresight_pl.baselines.methods import BASELINES, create_baseline
from foresight_pl.baselines.nets import UNet1D
from foresight_pl.baselines.rnd import RNDBaseline, _RNDPair
from foresight_pl.baselines.safe import SafeMLPBaseline
from foresight_pl.cli import main as foresight
from foresight_pl.data.schema import Episode
from foresight_pl.data.shards import write_rollout_shards
from foresight_pl.data.splits import Splits, make_splits
from foresight_pl.errors import ConfigError, DataError
from foresight_pl.evaluation.records import read_scores
from foresight_pl.features.shards import write_feature_shards

pytestmark = pytest.mark.usefixtures("one_thread")

# -- pure functions on hand-computable cases -----------------------------------------------------------


def test_safe_cumulative_score_and_losses_by_hand():
    p = torch.tensor([[0.1, 0.2, 0.3, 0.9], [0.5, 0.5, 0.0, 0.0]])
    mask = torch.tensor([[True, True, True, True], [True, True, False, False]])
    cum = S.masked_cumsum(p, mask)
    assert torch.allclose(cum, torch.tensor([[0.1, 0.3, 0.6, 1.5], [0.5, 1.0, 0.0, 0.0]]))
    labels = torch.tensor([1.0, 0.0])
    per_seq = S.safe_mlp_sequence_loss(cum, mask, labels)
    # failure: mean of −s over 4 calls = −2.5/4; success: mean of relu(s) over its 2 real calls = 0.75
    assert torch.allclose(per_seq, torch.tensor([-2.5 / 4, 0.75]))
    # f_c = (count + 1)/N with N = 4, one failure: w_succ = 4/4, w_fail = 4/2
    assert S.safe_class_weights(torch.tensor([1.0, 0.0, 0.0, 0.0])) == (1.0, 2.0)
    loss = S.weighted_monitor_loss(per_seq, labels, w_succ=1.0, w_fail=2.0)
    assert loss.item() == pytest.approx((2.0 * -0.625 + 0.75) / 2)
    bce = S.safe_lstm_sequence_loss(torch.tensor([[0.8, 0.5]]), torch.tensor([[True, True]]), torch.tensor([1.0]))
    assert bce.item() == pytest.approx(-(math.log(0.8) + math.log(0.5)) / 2, rel=1e-6)


def test_safe_mlp_baseline_score_is_the_cumsum_of_its_probabilities():
    m = SafeMLPBaseline(3, hidden_dim=4, epochs=1, standardize=False)
    net = m._build()
    for p in net.parameters():
        nn.init.zeros_(p)
    net.net[-1].bias.data.fill_(math.log(0.25 / 0.75))  # every call: p = σ(logit 0.25) = 0.25
    scores = m._score_with(net, [{"x": torch.randn(5, 3)}, {"x": torch.randn(2, 3)}])
    np.testing.assert_allclose(scores[0], 0.25 * np.arange(1, 6), rtol=1e-6)
    np.testing.assert_allclose(scores[1], [0.25, 0.5], rtol=1e-6)


def test_l2_penalty_skips_biases():
    lin = nn.Linear(2, 1)
    lin.weight.data = torch.tensor([[1.0, 2.0]])
    lin.bias.data = torch.tensor([10.0])
    assert S.l2_penalty(lin).item() == pytest.approx(5.0)


def test_rnd_score_is_the_l2_distance_of_a_fixed_net_pair():
    pred = torch.tensor([[[3.0, 4.0], [0.0, 1.0]]])  # (N=1, H=2, K=2)
    assert S.rnd_error(pred, torch.zeros_like(pred), "sum").item() == pytest.approx(6.0)  # 5 + 1
    assert S.rnd_error(pred, torch.zeros_like(pred), "mean").item() == pytest.approx(3.0)
    # An MLP pair: target = identity map, predictor = 2 × identity, so the score is ‖x‖.
    target, predictor = nn.Linear(2, 2, bias=False), nn.Linear(2, 2, bias=False)
    target.weight.data = torch.eye(2)
    predictor.weight.data = 2 * torch.eye(2)
    m = RNDBaseline(2, standardize=False, epochs=1)
    m.nets = {"success": _RNDPair(target, predictor, "mlp", 1)}
    m._std = None
    (s,) = m.score([{"x": torch.tensor([[3.0, 4.0], [1.0, 0.0]]), "episode_id": "e", "label": 0}])
    np.testing.assert_allclose(s, [5.0, 1.0], rtol=1e-6)


class _ConstVelocity(nn.Module):
    def forward(self, x, step, cond=None):
        assert torch.all(step == 0)  # logpZO takes one Euler step from t = 0
        return -torch.ones_like(x)


def test_logpzo_score_on_a_tiny_case():
    m = LogpZOBaseline(3, in_dim=2, down_dims=(8, 16), n_groups=8, step_embed_dim=8, standardize=False)
    # O = [1, 2, 3] -> pseudo-sequence [[1, 2], [3, 0]] (rows padded to a multiple of 2); z = O − 1
    assert pseudo_sequence(torch.tensor([[1.0, 2.0, 3.0]]), 2, 2).tolist() == [[[1.0, 2.0], [3.0, 0.0]]]
    m.nets, m._std = {"success": _ConstVelocity()}, None
    (s,) = m.score([{"x": torch.tensor([[1.0, 2.0, 3.0]])}])
    assert s.tolist() == [0.0 + 1.0 + 4.0 + 1.0]
    m.nets["failure"] = _ConstVelocity()  # SAFE's variant: success minus failure score
    assert m.score([{"x": torch.tensor([[1.0, 2.0, 3.0]])}])[0].tolist() == [0.0]
    assert pseudo_sequence(torch.zeros(1, 274), 10, 4).shape == (1, 28, 10)  # FAIL-Detect's 274-D case


def test_flow_pair_padding_bug_and_running_max_by_hand():
    x0, x1 = torch.tensor([[2.0, 0.0]]), torch.tensor([[0.0, 4.0]])
    xt, v = S.flow_matching_pair(x0, x1, torch.tensor([0.25]))
    assert xt.tolist() == [[1.5, 1.0]] and v.tolist() == [[-2.0, 4.0]]
    a, b = torch.ones(2, 1), 2 * torch.ones(1, 1)
    assert safe_pad_actions([a, b]).squeeze(-1).tolist() == [[1.0, 1.0], [2.0, 0.0]]
    # SAFE's bug: both episodes land in the last row (the second overwrites the first's call 0)
    assert safe_pad_actions([a, b], reproduce_bug=True).squeeze(-1).tolist() == [[0.0, 0.0], [2.0, 1.0]]
    assert S.running_max(torch.tensor([1.0, 3.0, 2.0, 5.0])).tolist() == [1.0, 3.0, 3.0, 5.0]
    nll = S.gaussian_nll(torch.tensor([[1.0]]), torch.tensor([[0.0]]), torch.tensor([[0.0]]))
    assert nll.item() == pytest.approx(0.5)


def test_unet_keeps_the_shape_and_rejects_bad_lengths():
    net = UNet1D(3, global_cond_dim=5, down_dims=(8, 16, 32), step_embed_dim=8, cond_predict_scale=True)
    y = net(torch.randn(2, 8, 3), torch.zeros(2, dtype=torch.long), torch.randn(2, 5))
    assert y.shape == (2, 8, 3)
    with pytest.raises(ConfigError, match="multiple of 4"):
        net(torch.randn(2, 6, 3), torch.zeros(2, dtype=torch.long), torch.randn(2, 5))


def test_unknown_baseline_and_bad_arguments():
    with pytest.raises(ConfigError, match="did you mean"):
        create_baseline("safe_mpl", 4)
    with pytest.raises(ConfigError, match="bad arguments"):
        create_baseline("gauge", 4, no_such_arg=1)
    with pytest.raises(DataError, match="successes only"):
        create_baseline("gauge", 2, epochs=1).fit([{"x": torch.zeros(2, 2), "label": 1, "episode_id": "f"}])
    with pytest.raises(DataError, match="found 0 successes and 1 failures"):
        create_baseline("rnd", 2, epochs=1).fit([{"x": torch.zeros(2, 2), "label": 1, "episode_id": "f"}])


# -- data: features + matching rollouts ----------------------------------------------------------------

N_EPISODES, DIM = 36, 6


def _episodes(rng):
    direction = rng.normal(size=DIM)
    for i in range(N_EPISODES):
        label, t = i % 2, int(rng.integers(5, 9))
        drift = np.zeros(t)
        if label:
            drift[t // 2 :] = 3.0
        base = rng.normal(size=(t, DIM)).astype(np.float32)
        feats = (base + drift[:, None] * direction).astype(np.float32)
        chunks = rng.normal(size=(t, 4, 2)).astype(np.float32) + (2.0 * label)
        frames = rng.integers(0, 255, size=(t, 8, 8, 3), dtype=np.uint8)
        yield feats, Episode(f"ep{i:03d}", label, f"task{i % 3}", "p0", 2, frames, chunks, policy_features=feats[:, :4])


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("baselines")
    pairs = list(_episodes(np.random.default_rng(0)))
    index = write_rollout_shards([ep for _, ep in pairs], root / "rollouts", dataset="toy")
    records = [
        {"episode_id": ep.episode_id, "label": ep.label, "task": ep.task, "policy": ep.policy,
         "exec_horizon": 2, "failure_onset": None, "hidden": f, "predicted": f, "policy_features": f[:, :4]}
        for f, ep in pairs
    ]  # fmt: skip
    write_feature_shards(records, root / "features", backbone_info={"name": "toy"})
    splits = make_splits(SimpleNamespace(episodes=index.episodes, dataset="toy"), n_folds=3, seed=0)
    return root, splits.to_path(root / "splits.json")


SMALL = {
    "safe_mlp": {"hidden_dim": 8, "epochs": 4, "batch_size": 8, "eval_every": 2},
    "safe_lstm": {"hidden_dim": 8, "epochs": 3, "batch_size": 8, "eval_every": 3},
    "logpzo": {"in_dim": 2, "down_dims": [8, 16], "step_embed_dim": 8, "epochs": 1, "batch_size": 64},
    "safe_logpzo": {"in_dim": 2, "down_dims": [8, 16], "step_embed_dim": 8, "epochs": 1, "batch_size": 64},
    "rnd_otat": {"down_dims": [8, 16], "step_embed_dim": 8, "epochs": 1, "batch_size": 64},
    "safe_rnd": {
        "down_dims": [8, 16],
        "step_embed_dim": 8,
        "epochs": 1,
        "batch_size": 64,
        "reproduce_padding_bug": True,
    },
    "rnd": {"hidden_dim": 16, "out_dim": 8, "epochs": 3, "lr": 1e-3},
    "gauge": {"hidden_dim": 8, "epochs": 3},
    "surprise": {},
    "probe_25": {},
    "probe_50": {},
    "probe_100": {},
    "probe_max": {},
    "probe_std_max": {},
}


def test_every_registered_baseline_has_a_small_setting():
    assert set(SMALL) == set(BASELINES)


def _cfg(root: Path, splits: Path, baselines: list[dict], methods: list[dict] | None = None) -> dict:
    return {
        "features": str(root / "features"),
        "splits": str(splits),
        "rollouts": str(root / "rollouts"),
        "output_dir": str(root / "eval"),
        "alphas": [0.1, 0.3, 0.5],
        "methods": methods or [],
        "baselines": baselines,
        "detector": {"max_epochs": 2, "batch_size": 8, "lr": 1e-2, "num_threads": 1},
        "figures": False,
        "progress": False,
    }


def test_trained_on_is_recorded_from_the_data_the_loop_receives():
    m = create_baseline("gauge", 2, hidden_dim=4, epochs=1)
    eps = [{"x": torch.randn(3, 2), "label": 0, "episode_id": f"s{i}"} for i in range(3)]
    m.fit(eps)
    assert m.trained_on == {"s0", "s1", "s2"}


@pytest.fixture(scope="module")
def evaluated(data):
    """One `foresight evaluate` (console entry) with every baseline, pooled pixels, a max-CP override and a head."""
    import contextlib
    import io

    root, splits_file = data
    baselines = [{"name": n, "features": "auto", "args": SMALL[n]} for n in sorted(BASELINES)]
    baselines.append({"name": "probe_max", "features": "pixels", "args": {"pixels_grid": 2}})
    baselines.append({"name": "rnd", "features": "hidden", "calibration": "max", "label": "RND max-CP",
                      "args": SMALL["rnd"]})  # fmt: skip
    methods = [{"head": "mlp", "features": "hidden", "head_args": {"hidden_dim": 8}}]
    path = root / "all.yaml"
    path.write_text(yaml.safe_dump(_cfg(root, splits_file, baselines, methods) | {"folds": [0]}))
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = foresight(["evaluate", "--config", str(path)])
    return SimpleNamespace(code=code, out=root / "eval", printed=printed.getvalue(), n_methods=len(baselines) + 1,
                           splits=splits_file)  # fmt: skip


def test_success_only_methods_never_train_on_a_failure(evaluated):
    # `n_trained_on*` count the episode ids the training loops themselves received (Baseline.trained_on).
    split = Splits.from_path(evaluated.splits)
    runs = json.loads((evaluated.out / "run.json").read_text())["runs"]
    success_only = {r["method"] for r in runs if r.get("success_only")}
    assert {"FAIL-Detect logpZO (policy)", "FAIL-Detect RND-OtAt (policy)", "RND (policy)", "Gauge-style (policy)",
            "RND max-CP", "Surprise (predicted+hidden)"} == success_only  # fmt: skip
    for r in runs:
        if r["method"] in success_only:
            successes = [e for e in split.episodes(r["fold"], "train") if int(e[2:]) % 2 == 0]  # label = parity
            assert r["n_trained_on_failures"] == 0, r["method"]
            assert r["n_train"] == len(successes), r["method"]
            # surprise trains nothing: it reads no training episode (its profile is the calib successes')
            assert r["n_trained_on"] == (0 if r["method"].startswith("Surprise") else r["n_train"]), r["method"]
        elif r["method"].startswith(("SAFE", "Probe", "Per-call")):  # supervised: both classes
            assert r["n_trained_on_failures"] > 0, r["method"]
    episodes, _ = read_scores(evaluated.out / "scores.jsonl")
    assert {e.label for e in episodes if e.method == "Gauge-style (policy)"} == {0, 1}  # tested on both


def test_evaluate_with_every_baseline_end_to_end(evaluated):
    assert evaluated.code == 0
    out, printed, splits_file = evaluated.out, evaluated.printed, evaluated.splits
    labels = {"SAFE-MLP (policy)", "FAIL-Detect logpZO (policy)", "FAIL-Detect RND-OtAt (policy)", "RND (policy)",
              "Gauge-style (policy)", "Probe @25 % (not online) (policy)", "Per-call probe, max (pixels)",
              "RND max-CP", "mlp/hidden"}  # fmt: skip
    results = json.loads((out / "results.json").read_text())
    assert labels <= {m["method"] for m in results["methods"]}
    assert len(results["methods"]) == evaluated.n_methods
    split = Splits.from_path(splits_file)
    episodes, bands = read_scores(out / "scores.jsonl")
    for label in labels:
        mine = {(e.episode_id, e.fold) for e in episodes if e.method == label}
        assert mine == {(e, 0) for e in split.episodes(0, "test")}, label
        assert {(b.fold, b.alpha) for b in bands if b.method == label} == {(0, a) for a in (0.1, 0.3, 0.5)}
    # Constant thresholds (Gauge-style, max calibration) are one number; their score curves never decrease.
    gauge = [b for b in bands if b.method == "Gauge-style (policy)"]
    assert all(len(b.delta) == 1 for b in gauge)
    assert all(np.all(np.diff(e.scores) >= 0) for e in episodes if e.method == "Gauge-style (policy)")
    # The strong drift of the failures in the features: SAFE-MLP and the per-call probe separate them.
    auc = {m["method"]: m["summary"]["auroc"]["mean"] for m in results["methods"]}
    assert auc["Per-call probe, max (policy)"] > 0.8
    run = json.loads((out / "run.json").read_text())
    facts = {r["method"]: r for r in run["runs"]}
    assert facts["Probe @50 % (not online) (policy)"]["online"] is False
    assert facts["FAIL-Detect logpZO (policy)"]["success_only"] and facts["FAIL-Detect logpZO (policy)"][
        "n_trained_on_failures"] == 0  # fmt: skip
    table = (out / "paper_table.md").read_text()
    assert "| FAIL-Detect RND-OtAt (policy) |" in table and "**no**" in table
    assert "| SAFE-MLP (policy) |" in printed  # the results table is printed


def test_bad_baseline_configs_fail_with_clear_messages(data, capsys):
    root, splits_file = data
    cases = [
        ([{"name": "nope"}], "unknown baseline 'nope'"),
        ([{"name": "rnd", "features": "nothing"}], "feature kind 'nothing' is not in"),
        ([{"name": "rnd", "calibration": "bonferroni"}], "calibration must be one of"),
    ]
    for baselines, message in cases:
        path = root / "bad.yaml"
        path.write_text(yaml.safe_dump(_cfg(root, splits_file, baselines) | {"folds": [0]}))
        assert foresight(["evaluate", "--config", str(path)]) == 2
        assert message in capsys.readouterr().err


def test_the_tiny_baselines_config_runs_every_baseline_and_head():
    from foresight_pl.evaluation.config import parse_eval_config

    cfg = parse_eval_config(["--config", str(Path(__file__).resolve().parents[1] / "configs/eval/baselines_tiny.yaml")])
    assert {b.name for b in cfg.baselines} == set(BASELINES)
    assert {(m.head, m.features) for m in cfg.methods} == {
        (h, k) for h in ("mlp", "lstm", "transformer") for k in ("predicted", "hidden")
    }


def test_safe_sweep_keeps_the_grid_point_with_the_best_val_auroc():
    gen = torch.Generator().manual_seed(0)

    def eps(n, prefix):
        out = []
        for i in range(n):
            y = i % 2
            x = torch.randn(6, 3, generator=gen) + 0.7 * y * torch.tensor([1.0, -1.0, 0.5])
            out.append({"x": x, "label": y, "episode_id": f"{prefix}{i}"})
        return out

    train, val = eps(16, "t"), eps(10, "v")
    small = {"hidden_dim": 8, "epochs": 4, "batch_size": 8, "eval_every": 2}
    swept = create_baseline("safe_mlp", 3, sweep=True, lr_grid=[1e-5, 3e-2], reg_grid=[1e-3, 1.0], **small)
    info = swept.fit(train, val)
    singles = {
        (lr, reg): create_baseline("safe_mlp", 3, lr=lr, lambda_reg=reg, **small).fit(train, val)["best_val_auroc"]
        for lr in (1e-5, 3e-2)
        for reg in (1e-3, 1.0)
    }
    assert info["n_sweep"] == 4 and info["best_val_auroc"] == pytest.approx(max(singles.values()))
    assert singles[(info["lr"], info["lambda_reg"])] == pytest.approx(info["best_val_auroc"])


def test_paper_table_cells_and_pooling_of_evaluation_folders(evaluated):
    from foresight_pl.baselines.table import load_eval_dirs, paper_table

    results, runs = load_eval_dirs([evaluated.out])
    assert results == json.loads((evaluated.out / "results.json").read_text())  # pooling one folder = itself
    with pytest.raises(DataError, match="is in both"):
        load_eval_dirs([evaluated.out, evaluated.out])
    table = paper_table({"toy": results, "again": results}, {"toy": runs})
    m = next(m for m in results["methods"] if m["method"] == "SAFE-MLP (policy)")
    auc, bal = m["summary"]["auroc"], m["summary"]["bal_acc"]
    row = next(line for line in table.splitlines() if line.startswith("| SAFE-MLP (policy) |"))
    cell = f"{100 * auc['mean']:.1f} ± {100 * auc['std']:.1f} | {100 * bal['mean']:.1f} ± {100 * bal['std']:.1f}"
    assert row.count(cell) == 2  # one pair of cells per data set
    seconds = [r["seconds"] for r in runs if r["method"] == "SAFE-MLP (policy)"]
    assert f"| {np.mean(seconds):.1f} |" in row
