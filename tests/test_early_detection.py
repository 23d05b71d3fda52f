"""Early detection: ROC-AUC of the per-rollout max over the first ⌈f·T⌉ calls, against sklearn and by hand,
and its columns in every report (results.json / .csv / .md, sweep.csv, the benchmark's table)."""

from __future__ import annotations

import csv
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest
from sklearn.metrics import roc_auc_score

from foresight_pl.errors import DataError
from foresight_pl.evaluation.metrics import EARLY_FRACTIONS, prefix_length, prefix_roc_auc
from foresight_pl.evaluation.records import EpisodeScores, FoldBand, write_scores
from foresight_pl.evaluation.report import EARLY_AUROC, compute_results, recompute_results, write_results

ROOT = Path(__file__).resolve().parents[1]


def test_prefix_length_rounds_up_on_the_exact_fraction():
    assert [prefix_length(50, f) for f in EARLY_FRACTIONS] == [13, 25, 38]  # ⌈12.5⌉, 25, ⌈37.5⌉
    assert [prefix_length(3, f) for f in EARLY_FRACTIONS] == [1, 2, 3]
    assert [prefix_length(1, f) for f in EARLY_FRACTIONS] == [1, 1, 1]  # never an empty prefix
    assert prefix_length(30, 0.1) == 3  # float 0.1 · 30 = 3.0000000000000004 would round up to 4
    assert prefix_length(7, 1.0) == 7
    for bad in (0.0, -0.5, 1.5):
        with pytest.raises(DataError, match="fraction"):
            prefix_length(10, bad)
    with pytest.raises(DataError, match="at least one call"):
        prefix_length(0, 0.5)


def test_prefix_roc_auc_equals_sklearn_on_hand_made_curves():
    # Failures rise late, successes peak early: the ranking flips between the first quarter and the end.
    curves = [
        np.array([0.1, 0.2, 0.3, 0.9]),  # failure, T=4: prefixes 1, 2, 3 calls
        np.array([0.2, 0.1, 0.1, 0.1, 0.1, 0.1, 0.8, 0.9]),  # failure, T=8: prefixes 2, 4, 6
        np.array([0.5, 0.1, 0.1, 0.1]),  # success
        np.array([0.05, 0.4, 0.2, 0.2, 0.3, 0.2]),  # success, T=6: prefixes 2, 3, 5
    ]
    labels = np.array([1, 1, 0, 0])
    # by hand, f = 25 %: maxima 0.1, 0.2 | 0.5, 0.4 -> no failure above a success: 0
    assert prefix_roc_auc(curves, labels, 0.25) == pytest.approx(0.0)
    # f = 75 %: maxima 0.3, 0.2 | 0.5, 0.4 -> 0; f = 100 %: 0.9, 0.9 | 0.5, 0.4 -> 1
    assert prefix_roc_auc(curves, labels, 0.75) == pytest.approx(0.0)
    assert prefix_roc_auc(curves, labels, 1.0) == pytest.approx(1.0)
    rng = np.random.default_rng(3)
    for _ in range(20):
        n = 12
        lab = np.r_[np.zeros(6), np.ones(6)].astype(int)
        cs = [np.round(rng.normal(0.3 * y, 0.3, int(rng.integers(1, 12))), 1) for y in lab]  # rounded: ties
        for f in EARLY_FRACTIONS:
            ref = roc_auc_score(lab, [c[: math.ceil(f * len(c))].max() for c in cs])
            assert prefix_roc_auc(cs, lab, f) == pytest.approx(ref)
        assert len(cs) == n
    assert math.isnan(prefix_roc_auc(curves[:2], labels[:2], 0.5))  # one class: undefined, as roc_auc


def _episodes(method: str, rng: np.random.Generator) -> tuple[list[EpisodeScores], list[FoldBand]]:
    eps, bands = [], []
    for fold in (0, 1):
        for i in range(8):
            y = i % 2
            t = int(rng.integers(2, 10))
            s = rng.normal(0.0, 1.0, t) + y * np.linspace(0.0, 2.0, t)  # failures separate late
            eps.append(EpisodeScores(method, fold, f"e{fold}_{i}", y, s, task="A"))
        bands.append(FoldBand.of(method, fold, 0.1, np.full(3, 1.0)))
    return eps, bands


def test_every_report_carries_the_early_columns(tmp_path):
    rng = np.random.default_rng(11)
    eps, bands = _episodes("mlp/hidden", rng)
    e2, b2 = _episodes("Surprise (hidden)", rng)
    results = compute_results(eps + e2, bands + b2)
    assert list(EARLY_AUROC) == ["auroc_first25", "auroc_first50", "auroc_first75"]
    for m in results["methods"]:
        mine = [e for e in eps + e2 if e.method == m["method"]]
        for key, f in EARLY_AUROC.items():
            per_fold = []
            for fold, row in zip((0, 1), m["folds"]):
                fe = sorted((e for e in mine if e.fold == fold), key=lambda e: e.episode_id)
                ref = roc_auc_score([e.label for e in fe], [e.scores[: math.ceil(f * len(e.scores))].max() for e in fe])
                assert row[key] == pytest.approx(ref)
                per_fold.append(ref)
            assert m["summary"][key]["mean"] == pytest.approx(np.mean(per_fold))
            assert m["summary"][key]["std"] == pytest.approx(np.std(per_fold))
    scores = write_scores(tmp_path / "scores.jsonl", eps + e2, bands + b2)
    assert recompute_results(scores) == results  # a function of the scores file alone
    paths = write_results(results, tmp_path)
    md = paths["md"].read_text()
    assert "| Method | ROC-AUC | first 25 % | first 50 % | first 75 % | α |" in md
    row = next(line for line in md.splitlines() if line.startswith("| Surprise (hidden) "))
    s = next(m for m in results["methods"] if m["method"] == "Surprise (hidden)")["summary"]
    assert f"{s['auroc_first50']['mean']:.2f} ± {s['auroc_first50']['std']:.2f}" in row
    rows = {r["method"]: r for r in csv.DictReader(paths["csv"].open())}
    for key in EARLY_AUROC:
        assert float(rows["Surprise (hidden)"][f"{key}_mean"]) == pytest.approx(s[key]["mean"])
    sweep = list(csv.DictReader(paths["sweep"].open()))
    assert all(r["auroc_first25"] for r in sweep)


def test_benchmark_table_shows_the_early_columns():
    spec = importlib.util.spec_from_file_location("detection_quality", ROOT / "benchmarks/detection_quality.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    stat = {"mean": 0.81, "std": 0.02}
    summary = {"auroc": stat, "bal_acc": stat, "auroc_first25": {"mean": 0.6, "std": 0.1},
               "auroc_first50": {"mean": 0.7, "std": 0.1}, "auroc_first75": {"mean": 0.75, "std": 0.05}}  # fmt: skip
    report = {"name": "t", "seconds": 1.0, "overrides": [], "probe_C": 1.0, "probe_parts": "train,val",
              "rows": [{"method": "mlp/hidden", "kind": "hidden", "type": "head", "online": True,
                        "summary": summary, "alpha": 0.1}], "ratios": {}}  # fmt: skip
    md = bench.table_markdown(report)
    assert "| ROC-AUC (mean ± std, folds) | first 25 % | first 50 % | first 75 % | BalAcc at α |" in md
    assert "| 0.810 ± 0.020 | 0.600 ± 0.100 | 0.700 ± 0.100 | 0.750 ± 0.050 | 0.810 ± 0.020 |" in md
