"""`foresight evaluate` end to end on a small synthetic feature set: real Trainer fits per method and fold,
every report file written, results.json recomputed from scores.jsonl, numbers checked independently."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from sklearn.metrics import roc_auc_score

from foresight_pl.cli import main as foresight
from foresight_pl.data.splits import Splits, make_splits
from foresight_pl.evaluation.records import read_scores
from foresight_pl.evaluation.report import recompute_results
from foresight_pl.features.shards import write_feature_shards

N_EPISODES, DIM = 48, 8


def _records(rng: np.random.Generator):
    direction = rng.normal(size=DIM)
    direction /= np.linalg.norm(direction)
    for i in range(N_EPISODES):
        label, task = i % 2, f"task{(i // 2) % 2}"
        t = int(rng.integers(6, 13))
        onset = int(rng.integers(0, t // 2)) if label else None
        drift = np.zeros(t)
        if label:
            drift[onset:] = 4.0 * np.linspace(0.5, 1.0, t - onset)
        base = rng.normal(size=(t, DIM)).astype(np.float32)
        yield {
            "episode_id": f"ep{i:03d}",
            "label": label,
            "task": task,
            "policy": "p0",
            "exec_horizon": 4,
            "failure_onset": onset,
            "predicted": base + drift[:, None] * direction,
            "hidden": base + 0.3 * drift[:, None] * direction,
        }


@pytest.fixture(scope="module")
def features(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("evalfeat")
    index = write_feature_shards(_records(np.random.default_rng(0)), root / "features", backbone_info={"name": "toy"})
    splits = make_splits(SimpleNamespace(episodes=index.episodes, dataset="toy"), n_folds=3, seed=0)
    return root / "features", splits.to_path(root / "splits.json")


def _config(tmp_path: Path, features: Path, splits: Path, **extra) -> Path:
    cfg = {
        "features": str(features),
        "splits": str(splits),
        "output_dir": str(tmp_path / "eval"),
        "alphas": [0.1, 0.2, 0.3, 0.5],
        "methods": [
            {"head": "mlp", "features": "predicted", "head_kwargs": {"hidden_dim": 16}},
            {"head": "transformer", "features": "hidden", "head_kwargs": {"hidden_dim": 16, "num_heads": 2,
                                                                          "ff_dim": 32}},
        ],
        "detector": {"max_epochs": 3, "batch_size": 8, "lr": 1e-2, "num_threads": 1},
        "progress": True,
        **extra,
    }  # fmt: skip
    path = tmp_path / "eval.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def test_evaluate_end_to_end(tmp_path, features, capsys):
    features_dir, splits_file = features
    assert foresight(["evaluate", "--config", str(_config(tmp_path, features_dir, splits_file))]) == 0
    printed = capsys.readouterr().out
    out = tmp_path / "eval"
    assert "[6/6] fold 2" in printed and "| mlp/predicted " in printed  # progress, then the table

    for name in ("results.md", "results.csv", "results.json", "sweep.csv", "scores.jsonl", "run.json"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for name in ("roc.png", "balacc_vs_alpha.png", "dettime_vs_balacc.png"):
        assert (out / "figures" / name).stat().st_size > 1000
    assert list((out / "figures").glob("curve_*_true_*.png"))

    # results.json is exactly what the saved per-episode scores give.
    results = json.loads((out / "results.json").read_text())
    assert results == recompute_results(out / "scores.jsonl")

    # Each method tested every episode once, in the fold the split file puts it in.
    splits = Splits.from_path(splits_file)
    episodes, bands = read_scores(out / "scores.jsonl")
    for method in ("mlp/predicted", "transformer/hidden"):
        mine = {(e.episode_id, e.fold) for e in episodes if e.method == method}
        assert mine == {(e, r) for r in range(3) for e in splits.episodes(r, "test")}
        assert {(b.fold, b.alpha) for b in bands if b.method == method} == {
            (r, a) for r in range(3) for a in (0.1, 0.2, 0.3, 0.5)
        }

    # Independent check of the table: sklearn ROC-AUC of max scores per fold, mean over folds.
    for m in results["methods"]:
        aucs = []
        for r in range(3):
            eps = [e for e in episodes if e.method == m["method"] and e.fold == r]
            aucs.append(roc_auc_score([e.label for e in eps], [e.scores.max() for e in eps]))
        assert m["summary"]["auroc"]["mean"] == pytest.approx(np.mean(aucs))
        assert m["summary"]["auroc"]["std"] == pytest.approx(np.std(aucs))
    # The synthetic drift is strong in z_p: the MLP on predicted latents must separate the test folds.
    mlp = next(m for m in results["methods"] if m["method"] == "mlp/predicted")
    assert mlp["summary"]["auroc"]["mean"] > 0.8

    # Model selection: each run kept the epoch with the best val/auroc that its own log recorded.
    run = json.loads((out / "run.json").read_text())
    assert len(run["runs"]) == 6
    for info in run["runs"]:
        with open(Path(info["checkpoint"]).parent / "metrics.csv") as fh:
            rows = list(csv.DictReader(fh))
        logged = [float(r["val/auroc"]) for r in rows if r.get("val/auroc")]
        assert len(logged) == 3 and info["best_val_auroc"] == pytest.approx(max(logged))
        assert info["n_calib_successes"] >= 1 and info["n_test"] == 16

    rows = list(csv.DictReader((out / "results.csv").open()))
    assert {r["method"] for r in rows} == {"mlp/predicted", "transformer/hidden"}
    md = (out / "results.md").read_text()
    assert "## ROC-AUC by feature kind" in md


def test_bad_configs_fail_with_clear_messages(tmp_path, features, capsys):
    features_dir, splits_file = features
    bad_kind = _config(tmp_path, features_dir, splits_file, methods=[{"head": "mlp", "features": "policy"}])
    assert foresight(["evaluate", "--config", str(bad_kind)]) == 2
    assert "requested feature kind 'policy' is not in the shards" in capsys.readouterr().err

    bad_head = _config(tmp_path, features_dir, splits_file, methods=[{"head": "transfomer"}])
    assert foresight(["evaluate", "--config", str(bad_head)]) == 2
    assert "Did you mean 'transformer'" in capsys.readouterr().err

    bad_fold = _config(tmp_path, features_dir, splits_file, folds=[0, 3])
    assert foresight(["evaluate", "--config", str(bad_fold)]) == 2
    assert "folds [3] do not exist" in capsys.readouterr().err

    assert foresight(["evaluate", "--config", str(bad_fold), "--alphas", "[0.1, 1.2]"]) == 2
    assert "strictly between 0 and 1" in capsys.readouterr().err
