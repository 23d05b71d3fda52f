"""The results table from hand-made per-episode scores: hand-computed values, an independent
recomputation (sklearn ROC-AUC, explicit loops for alarms), the written files and their round trip."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from sklearn.metrics import roc_auc_score

from foresight_pl.errors import DataError
from foresight_pl.evaluation.figures import draw_report_figures
from foresight_pl.evaluation.metrics import roc_curve
from foresight_pl.evaluation.records import EpisodeScores, FoldBand, read_scores, write_scores
from foresight_pl.evaluation.report import compute_results, recompute_results, write_results

ALPHAS = (0.1, 0.2)


def _hand_fold0(method: str) -> tuple[list[EpisodeScores], list[FoldBand]]:
    eps = [
        EpisodeScores(method, 0, "f0a", 1, np.array([0.2, 0.9, 0.4]), task="A", exec_horizon=8, failure_onset=0),
        EpisodeScores(method, 0, "f0b", 1, np.array([0.1, 0.3, 0.35, 0.2]), task="A", exec_horizon=8),
        EpisodeScores(method, 0, "s0a", 0, np.array([0.1, 0.2, 0.3]), task="A", exec_horizon=8),
        EpisodeScores(method, 0, "s0b", 0, np.array([0.5, 0.1]), task="B", exec_horizon=8),
    ]
    bands = [FoldBand.of(method, 0, 0.1, np.full(3, 0.6)), FoldBand.of(method, 0, 0.2, np.array([0.25, 0.25, 0.3]))]
    return eps, bands


def _random_folds(method: str, rng: np.random.Generator, folds=(1, 2)) -> tuple[list, list]:
    eps, bands = [], []
    for fold in folds:
        for i in range(6):
            label = i % 2
            t = int(rng.integers(3, 9))
            scores = np.clip(rng.normal(0.35 + 0.25 * label, 0.15, t), 0, 1).astype(np.float32)
            onset = int(rng.integers(0, t)) if label else None
            eps.append(EpisodeScores(method, fold, f"e{fold}_{i}", label, scores, task="AB"[i % 3 == 0],
                                     exec_horizon=8, failure_onset=onset))  # fmt: skip
        for alpha in ALPHAS:
            delta = rng.uniform(0.3, 0.7, int(rng.integers(2, 6))).astype(np.float32)
            bands.append(FoldBand.of(method, fold, alpha, delta))
    return eps, bands


@pytest.fixture
def hand_made():
    rng = np.random.default_rng(7)
    episodes, bands = [], []
    for method in ("mlp/hidden", "transformer/predicted"):
        e0, b0 = _hand_fold0(method)
        e12, b12 = _random_folds(method, rng)
        episodes += e0 + e12
        bands += b0 + b12
    return episodes, bands


def _method(results, name):
    return next(m for m in results["methods"] if m["method"] == name)


def test_fold_values_equal_the_hand_computation(hand_made):
    results = compute_results(*hand_made)
    fold0 = _method(results, "mlp/hidden")["folds"][0]
    # Max scores 0.9, 0.35 (failures) vs 0.3, 0.5 (successes): 3 of 4 pairs ordered -> 0.75.
    assert fold0["auroc"] == pytest.approx(0.75)
    a10, a20 = fold0["per_alpha"]
    # α=0.1, band 0.6: only f0a is flagged (at t=1).
    assert (a10["tpr"], a10["tnr"], a10["bal_acc"]) == pytest.approx((0.5, 1.0, 0.75))
    # T-det: (1/4 + undetected 4/4) / 2 with L = 4 = max(band horizon 3, longest test rollout 4) (SAFE's padded T).
    assert a10["det_time"] == pytest.approx(0.625)
    assert a10["detect_time_steps"] == pytest.approx(8.0)  # call 1 × 8 executed steps
    assert a10["mean_delay"] == pytest.approx(1.0)  # f0a: onset 0, alarm 1
    # α=0.2, band (0.25, 0.25, 0.3) held at 0.3: every rollout crosses (s0a at t=2, s0b at t=0).
    assert (a20["tpr"], a20["tnr"], a20["bal_acc"]) == pytest.approx((1.0, 0.0, 0.5))
    # Early ROC-AUC: task A's shortest rollout has 3 calls, task B's (s0b only... and fold-1/2 B rollouts) fewer.
    assert results["task_min_step"]["A"] == min(e.num_calls for e in hand_made[0] if e.task == "A")


def _independent(episodes, bands):
    """Recompute the summary with sklearn and explicit loops, sharing no code with the package."""
    band_of = {(b.method, b.fold, b.alpha): np.asarray(b.delta, dtype=float) for b in bands}
    out = {}
    for method in sorted({e.method for e in episodes}):
        folds = sorted({e.fold for e in episodes if e.method == method})
        aucs, bal = [], {a: [] for a in ALPHAS}
        tpr, tnr = {a: [] for a in ALPHAS}, {a: [] for a in ALPHAS}
        for fold in folds:
            eps = [e for e in episodes if e.method == method and e.fold == fold]
            y = [e.label for e in eps]
            aucs.append(roc_auc_score(y, [max(e.scores) for e in eps]))
            for a in ALPHAS:
                delta = band_of[(method, fold, a)]
                flagged = []
                for e in eps:
                    hit = False
                    for t, s in enumerate(e.scores):
                        thr = delta[t] if t < len(delta) else delta[-1]
                        if s >= thr:
                            hit = True
                            break
                    flagged.append(hit)
                tp = sum(f and l == 1 for f, l in zip(flagged, y))
                tn = sum((not f) and l == 0 for f, l in zip(flagged, y))
                tpr[a].append(tp / sum(y))
                tnr[a].append(tn / (len(y) - sum(y)))
                bal[a].append((tpr[a][-1] + tnr[a][-1]) / 2)
        means = {a: sum(v) / len(v) for a, v in bal.items()}
        best = max(means.values())
        chosen = min(a for a in ALPHAS if means[a] >= best - 1e-12)
        out[method] = {
            "auroc": (np.mean(aucs), np.std(aucs)),
            "chosen": chosen,
            "bal_acc": (means[chosen], np.std(bal[chosen])),
            "tpr": (np.mean(tpr[chosen]), np.std(tpr[chosen])),
            "tnr": (np.mean(tnr[chosen]), np.std(tnr[chosen])),
        }
    return out


def test_table_values_equal_an_independent_recomputation(hand_made):
    results = compute_results(*hand_made)
    reference = _independent(*hand_made)
    # Paper layout: predicted-latent rows first, then hidden.
    assert [m["method"] for m in results["methods"]] == ["transformer/predicted", "mlp/hidden"]
    for name, ref in reference.items():
        m = _method(results, name)
        assert m["chosen_alpha"] == ref["chosen"]
        for key in ("auroc", "bal_acc", "tpr", "tnr"):
            assert (m["summary"][key]["mean"], m["summary"][key]["std"]) == pytest.approx(ref[key]), (name, key)
        assert m["n_episodes"] == 16 and m["n_folds"] == 3


def test_files_are_written_and_results_json_recomputes_from_scores(tmp_path, hand_made):
    episodes, bands = hand_made
    scores_file = write_scores(tmp_path / "scores.jsonl", episodes, bands)
    results = recompute_results(scores_file)
    paths = write_results(results, tmp_path)
    for path in paths.values():
        assert path.is_file() and path.stat().st_size > 0
    assert json.loads(paths["json"].read_text()) == recompute_results(scores_file)
    # The file order of episodes does not matter.
    eps2, bands2 = read_scores(scores_file)
    assert compute_results(eps2[::-1], bands2[::-1]) == results

    reference = _independent(episodes, bands)
    md = paths["md"].read_text()
    for name, ref in reference.items():
        row = next(line for line in md.splitlines() if line.startswith(f"| {name} "))
        assert f"{ref['auroc'][0]:.2f} ± {ref['auroc'][1]:.2f}" in row
        assert f"{ref['bal_acc'][0]:.2f} ± {ref['bal_acc'][1]:.2f}" in row
        assert f"| {ref['chosen']:.2f} |" in row
    assert "## ROC-AUC by feature kind" in md  # hidden and predicted both present

    rows = list(csv.DictReader(paths["csv"].open()))
    assert [r["method"] for r in rows] == ["transformer/predicted", "mlp/hidden"]
    assert float(rows[1]["auroc_mean"]) == pytest.approx(reference["mlp/hidden"]["auroc"][0])
    sweep = list(csv.DictReader(paths["sweep"].open()))
    assert len(sweep) == 2 * 3 * len(ALPHAS)  # method × fold × α


def test_figures_from_hand_made_scores(tmp_path, hand_made, monkeypatch):
    from PIL import Image
    from sklearn.metrics import roc_curve as sk_roc_curve

    from foresight_pl.evaluation import figures

    episodes, bands = hand_made
    results = compute_results(episodes, bands)
    drawn: dict[str, object] = {}
    save = figures._save

    def keep(fig, path):  # record each figure's axes before it is saved and closed
        drawn[Path(path).name] = fig
        return save(fig, path)

    monkeypatch.setattr(figures, "_save", keep)
    paths = draw_report_figures(results, episodes, bands, tmp_path / "figures")
    names = {p.name for p in paths.values()}
    assert {"roc.png", "balacc_vs_alpha.png", "dettime_vs_balacc.png"} <= names
    tp_name = next(n for n in names if n.endswith("true_positive.png"))

    # ROC: one line per method = sklearn's full curve of the pooled per-rollout max scores.
    roc_lines = {line.get_label().split(" (")[0]: line for line in drawn["roc.png"].axes[0].lines}
    for method in ("mlp/hidden", "transformer/predicted"):
        eps = [e for e in episodes if e.method == method]
        fpr, tpr, _ = sk_roc_curve([e.label for e in eps], [max(e.scores) for e in eps], drop_intermediate=False)
        np.testing.assert_allclose(roc_lines[method].get_xdata(), fpr)
        np.testing.assert_allclose(roc_lines[method].get_ydata(), tpr)
    # Balanced accuracy vs α: the sweep means of results.json, at the α grid.
    ax = drawn["balacc_vs_alpha.png"].axes[0]
    for method in ("mlp/hidden", "transformer/predicted"):
        line = next(ln for ln in ax.lines if ln.get_label() == method)
        sweep = _method(results, method)["sweep"]
        np.testing.assert_allclose(line.get_xdata(), [r["alpha"] for r in sweep])
        np.testing.assert_allclose(line.get_ydata(), [r["bal_acc"]["mean"] for r in sweep])
    # The true-positive curve: its episode's scores, the band δ_t, and the alarm line at the first crossing.
    ax = drawn[tp_name].axes[0]
    score_line, band_line = ax.lines[0], ax.lines[1]
    episode = next(e for e in episodes if np.array_equal(e.scores, score_line.get_ydata()))
    assert episode.label == 1
    alarm = next(t for t, (s, d) in enumerate(zip(score_line.get_ydata(), band_line.get_ydata())) if s >= d)
    vertical = [ln for ln in ax.lines[2:] if ln.get_color() == figures.ALARM_COLOR]  # not the onset line
    assert len(vertical) == 1 and list(vertical[0].get_xdata()) == [alarm, alarm]
    # ... and the PNG really shows it: the band and alarm colour is drawn, the background is not all there is.
    pixels = np.asarray(Image.open(paths[tp_name.removesuffix(".png")]).convert("RGB")).reshape(-1, 3)
    red = np.array([int(figures.ALARM_COLOR[i : i + 2], 16) for i in (1, 3, 5)])
    assert (np.abs(pixels.astype(int) - red).sum(axis=1) < 30).sum() > 100
    assert (pixels.min(axis=1) < 250).mean() > 0.01  # not a blank canvas


def test_roc_curve_gives_sklearn_auc():
    rng = np.random.default_rng(3)
    y = rng.integers(0, 2, 40)
    s = np.round(rng.random(40), 1)  # many ties
    fpr, tpr = roc_curve(y, s)
    assert np.trapezoid(tpr, fpr) == pytest.approx(roc_auc_score(y, s))


def test_undefined_folds_and_bad_input():
    # A fold without failures: its ROC-AUC and TPR are undefined (null) and left out of the mean.
    eps = [EpisodeScores("m", 0, "a", 1, np.array([0.9])), EpisodeScores("m", 0, "b", 0, np.array([0.1])),
           EpisodeScores("m", 1, "c", 0, np.array([0.2])), EpisodeScores("m", 1, "d", 0, np.array([0.3]))]  # fmt: skip
    bands = [FoldBand.of("m", f, 0.1, np.array([0.5])) for f in (0, 1)]
    res = compute_results(eps, bands)
    m = res["methods"][0]
    assert m["summary"]["auroc"]["values"] == [1.0, None]
    assert m["summary"]["auroc"]["mean"] == 1.0 and m["summary"]["auroc"]["n"] == 1
    assert m["summary"]["bal_acc"]["mean"] == 1.0
    assert math.isclose(m["summary"]["tnr"]["mean"], 1.0)
    with pytest.raises(DataError, match="fold 1: episode scores but no band"):
        compute_results(eps, bands[:1])
    dup = [*eps, EpisodeScores("m", 1, "a", 1, np.array([0.9]))]
    with pytest.raises(DataError, match="episode 'a' is scored in fold 0 and fold 1"):
        compute_results(dup, bands)


def _with_oof(bands: list[FoldBand], oof: dict[tuple[str, int], float]) -> list[FoldBand]:
    return [FoldBand(b.method, b.fold, b.band, {**b.extra, "oof_auroc": oof[(b.method, b.fold)]}) for b in bands]


def test_selected_row_takes_each_folds_best_out_of_fold_method_and_its_test_metrics(hand_made, tmp_path):
    episodes, bands = hand_made
    # fold 0 and 2: mlp ranks first out of fold; fold 1: the transformer (whatever their test ROC-AUCs are)
    oof = {("mlp/hidden", 0): 0.8, ("transformer/predicted", 0): 0.7, ("mlp/hidden", 1): 0.6,
           ("transformer/predicted", 1): 0.9, ("mlp/hidden", 2): 0.75, ("transformer/predicted", 2): 0.75}  # fmt: skip
    results = compute_results(episodes, _with_oof(bands, oof))
    sel = results["selected"]
    picks = {f["fold"]: f["method"] for f in sel["folds"]}
    assert picks == {0: "mlp/hidden", 1: "transformer/predicted", 2: "mlp/hidden"}  # a tie goes to the first name
    assert sel["candidates"] == ["mlp/hidden", "transformer/predicted"]
    # each fold's test ROC-AUC recomputed with sklearn from the picked method's episodes; the row is their mean
    aucs = []
    for fold, method in picks.items():
        eps = [e for e in episodes if e.method == method and e.fold == fold]
        aucs.append(roc_auc_score([e.label for e in eps], [float(np.max(e.scores)) for e in eps]))
    assert sel["summary"]["auroc"]["values"] == pytest.approx(aucs)
    assert sel["summary"]["auroc"]["mean"] == pytest.approx(np.mean(aucs))
    # its α is chosen over folds from the picked rows' balanced accuracies, as for any row
    by_method = {m["method"]: m for m in results["methods"]}
    per_alpha = {a: [next(r for r in next(f for f in by_method[m]["folds"] if f["fold"] == fold)["per_alpha"]
                          if r["alpha"] == a)["bal_acc"] for fold, m in picks.items()] for a in ALPHAS}  # fmt: skip
    best = max(ALPHAS, key=lambda a: (np.mean(per_alpha[a]), -a))
    assert sel["chosen_alpha"] == best
    assert sel["summary"]["bal_acc"]["mean"] == pytest.approx(np.mean(per_alpha[best]))
    # the file round trip keeps it, and results.md shows the picks
    path = write_scores(tmp_path / "scores.jsonl", episodes, _with_oof(bands, oof))
    assert recompute_results(path)["selected"] == sel
    md = write_results(results, tmp_path)["md"].read_text()
    assert "## Selected without the test fold" in md and "fold 1 transformer/predicted (0.900)" in md


def test_no_selected_row_without_two_methods_carrying_an_out_of_fold_auroc(hand_made):
    episodes, bands = hand_made
    assert "selected" not in compute_results(episodes, bands)
    one = {"oof_auroc": 0.7}
    only_mlp = [FoldBand(b.method, b.fold, b.band, one) if b.method == "mlp/hidden" else b for b in bands]
    assert "selected" not in compute_results(episodes, only_mlp)
    # band lines of one (method, fold) that disagree on it are refused
    bad = [FoldBand(b.method, b.fold, b.band, {"oof_auroc": b.alpha}) for b in bands]
    with pytest.raises(DataError, match="disagree on oof_auroc"):
        compute_results(episodes, bad)


def test_pick_per_fold_leaves_out_a_fold_where_a_method_has_no_out_of_fold_auroc():
    from foresight_pl.evaluation.selection import pick_per_fold

    oof = {"a/x": {0: 0.7, 1: None, 2: 0.6}, "b/x": {0: 0.8, 1: 0.9, 2: 0.6}}
    assert pick_per_fold(oof) == {0: "b/x", 2: "a/x"}  # fold 1: one pool of one class; fold 2: a tie, first name
