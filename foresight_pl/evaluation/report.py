"""Results from per-episode scores: the paper's main table (md/csv/json), the α sweep, and recomputation.

Every number of a report is a function of the scores file (`scores.jsonl`, see records.py) alone:
`recompute_results(scores.jsonl)` gives back results.json exactly. Per method and fold it computes the
ROC-AUC of the per-rollout max score (over the whole rollout, and over its first 25 / 50 / 75 % of calls:
early detection) and, for every α of the sweep, the threshold metrics of that fold's
band (metrics.band_metrics); the operating α is the one with the best balanced accuracy averaged over
folds (alpha.select_alpha); the table shows mean ± std over folds (std with ddof=0, folds whose test set
lacks a class left out) of ROC-AUC and, at the chosen α, balanced accuracy, TPR, TNR, F1, detection time and
onset delay.
"""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from foresight_pl.data.io import write_json_atomic
from foresight_pl.errors import DataError
from foresight_pl.evaluation import metrics
from foresight_pl.evaluation.alpha import mean_over_folds, select_alpha
from foresight_pl.evaluation.records import EpisodeScores, FoldBand, band_table, read_scores

RESULTS_FORMAT = "foresight-results/1"
FEATURE_KINDS = ("hidden", "predicted", "policy", "pixels", "edges")

#: Threshold metrics summarised at the chosen α (keys of metrics.band_metrics).
ALPHA_METRICS = (
    "bal_acc",
    "tpr",
    "tnr",
    "f1",
    "det_time",
    "detect_time_steps",
    "mean_delay",
    "share_flagged",
    "share_flagged_before_onset",
)
#: Early detection (metrics.prefix_roc_auc): summary key -> fraction of each rollout's calls (⌈f·T⌉).
EARLY_AUROC = {f"auroc_first{round(100 * f)}": f for f in metrics.EARLY_FRACTIONS}
#: Columns of results.md: (key, header). ROC-AUC and the chosen α are added around them.
TABLE_COLUMNS = (
    ("bal_acc", "BalAcc"),
    ("tpr", "TPR"),
    ("tnr", "TNR"),
    ("det_time", "T-det"),
    ("detect_time_steps", "Detect time (steps)"),
    ("mean_delay", "Onset delay (calls)"),
)


def _finite(values: Iterable[float | None]) -> list[float]:
    return [float(v) for v in values if v is not None and not math.isnan(float(v))]


def summarize(values: Sequence[float | None]) -> dict[str, Any]:
    """Mean and std (ddof=0) over the finite fold values, plus the values themselves (NaN as None)."""
    finite = _finite(values)
    return {
        "mean": mean_over_folds(finite) if finite else None,
        "std": float(np.std(finite)) if finite else None,
        "n": len(finite),
        "values": [None if v is None or math.isnan(float(v)) else float(v) for v in values],
    }


def _clean(value: Any) -> Any:
    # JSON has no NaN: undefined metrics (e.g. TPR of a fold without failures) are written as null.
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, float) and math.isinf(value):
        return str(value)
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if isinstance(value, np.generic):
        return _clean(value.item())
    return value


def _group(episodes: Iterable[EpisodeScores]) -> dict[str, dict[int, list[EpisodeScores]]]:
    grouped: dict[str, dict[int, list[EpisodeScores]]] = defaultdict(lambda: defaultdict(list))
    for ep in episodes:
        grouped[ep.method][ep.fold].append(ep)
    for folds in grouped.values():
        for eps in folds.values():
            eps.sort(key=lambda e: e.episode_id)  # a canonical order: results never depend on file order
    return grouped


def _check_unique(method: str, folds: dict[int, list[EpisodeScores]]) -> None:
    seen: dict[str, int] = {}
    for fold, eps in folds.items():
        for ep in eps:
            if ep.episode_id in seen:
                raise DataError(
                    f"method {method!r}: episode {ep.episode_id!r} is scored in fold {seen[ep.episode_id]} and "
                    f"fold {fold}; each episode belongs to exactly one test fold"
                )
            seen[ep.episode_id] = fold


def fold_metrics(
    eps: Sequence[EpisodeScores], bands: dict[float, FoldBand], task_min_step: dict[str, int]
) -> dict[str, Any]:
    """Metrics of one method on one test fold: ROC-AUC (whole rollout and up to the task's shortest
    rollout) and, per α, every band metric of that fold's band."""
    scores = [ep.scores for ep in eps]
    labels = np.array([ep.label for ep in eps])
    limits = [task_min_step[ep.task] for ep in eps]
    onsets = [ep.failure_onset for ep in eps]
    steps_per_call = _steps_per_call(eps)
    per_alpha = []
    for alpha in sorted(bands):
        m = metrics.band_metrics(scores, labels, bands[alpha].delta, onsets=onsets, steps_per_call=steps_per_call)
        per_alpha.append({"alpha": alpha, **m})
    return {
        "n_test": len(eps),
        "n_failures": int(labels.sum()),
        "auroc": metrics.roc_auc(labels, metrics.max_scores(scores)),
        "auroc_early": metrics.roc_auc(labels, metrics.max_scores(scores, limits)),
        **{key: metrics.prefix_roc_auc(scores, labels, f) for key, f in EARLY_AUROC.items()},
        "per_alpha": per_alpha,
    }


def _steps_per_call(eps: Sequence[EpisodeScores]) -> float:
    # FAIL-Detect's detection time is in env steps: first alarm call × executed actions per call (H').
    horizons = {ep.exec_horizon for ep in eps}
    return float(horizons.pop()) if len(horizons) == 1 else 1.0


def compute_results(episodes: Sequence[EpisodeScores], bands: Sequence[FoldBand]) -> dict[str, Any]:
    """The whole report as a JSON-ready dict, from per-episode scores and per-(method, fold, α) bands."""
    if not episodes:
        raise DataError("no episode scores to report on")
    table = band_table(bands)
    grouped = _group(episodes)
    # "Earliest stop" per task, over every episode of the data set (each is tested once per method).
    first_method = sorted(grouped)[0]
    all_eps = [ep for eps in grouped[first_method].values() for ep in eps]
    shortest = metrics.task_min_steps([ep.num_calls for ep in all_eps], [ep.task for ep in all_eps])
    task_min_step = {ep.task: int(n) for ep, n in zip(all_eps, shortest)}
    alphas_all: set[float] = set()
    methods = []
    for method in sorted(grouped, key=lambda m: _method_order(m, grouped)):
        folds = grouped[method]
        _check_unique(method, folds)
        fold_rows = []
        for fold in sorted(folds):
            fold_bands = {a: b for (m, f, a), b in table.items() if m == method and f == fold}
            if not fold_bands:
                raise DataError(f"method {method!r}, fold {fold}: episode scores but no band in the scores file")
            alphas_all.update(fold_bands)
            row = fold_metrics(folds[fold], fold_bands, task_min_step)
            fold_rows.append({"fold": fold, **row})
        methods.append({"method": method, **_over_folds(fold_rows)})
    results = {
        "format": RESULTS_FORMAT,
        "alphas": sorted(alphas_all),
        "std_ddof": 0,
        "task_min_step": dict(sorted(task_min_step.items())),
        "methods": methods,
    }
    selected = _selected_entry(methods, bands)
    if selected is not None:
        results["selected"] = selected
    return _clean(results)


def _over_folds(fold_rows: list[dict[str, Any]]) -> dict[str, Any]:
    """One row's summary from its per-fold metrics: the α sweep over folds, the chosen α, and the summary there."""
    alphas = sorted({r["alpha"] for f in fold_rows for r in f["per_alpha"]})
    sweep = []
    for alpha in alphas:
        per_fold = [_at(f, alpha) for f in fold_rows]
        sweep.append({"alpha": alpha, **{k: summarize([p.get(k, math.nan) for p in per_fold]) for k in
                                         (*ALPHA_METRICS, "fpr")}})  # fmt: skip
    chosen = select_alpha({s["alpha"]: s["bal_acc"]["values"] for s in sweep})
    at_chosen = next(s for s in sweep if s["alpha"] == chosen)
    summary = {
        "auroc": summarize([f["auroc"] for f in fold_rows]),
        "auroc_early": summarize([f["auroc_early"] for f in fold_rows]),
        **{key: summarize([f.get(key) for f in fold_rows]) for key in EARLY_AUROC},
        **{k: at_chosen[k] for k in ALPHA_METRICS},
    }
    return {
        "chosen_alpha": chosen,
        "n_folds": len(fold_rows),
        "n_episodes": sum(f["n_test"] for f in fold_rows),
        "n_failures": sum(f["n_failures"] for f in fold_rows),
        "summary": summary,
        "sweep": sweep,
        "folds": fold_rows,
    }


def _selected_entry(methods: list[dict[str, Any]], bands: Sequence[FoldBand]) -> dict[str, Any] | None:
    """The "selected" row (selection.py): per fold the test metrics of the method with the best out-of-fold
    ROC-AUC, summarised like any row; None unless two or more methods carry one in every fold they ran."""
    from foresight_pl.evaluation.selection import oof_table, pick_per_fold

    folds_of = {m["method"]: {f["fold"]: f for f in m["folds"]} for m in methods}
    oof = {m: per for m, per in oof_table(bands).items() if m in folds_of and set(per) == set(folds_of[m])}
    if len(oof) < 2:
        return None
    picks = pick_per_fold(oof)
    if not picks:
        return None
    fold_rows = [{**folds_of[picks[f]][f], "method": picks[f], "oof_auroc": oof[picks[f]][f]} for f in sorted(picks)]
    return {"method": "selected (out-of-fold ROC-AUC)", "candidates": sorted(oof), **_over_folds(fold_rows)}


HEAD_ORDER = ("mlp", "lstm", "transformer")
KIND_ORDER = ("predicted", "hidden", "policy", "pixels", "edges")


def _method_order(method: str, grouped: dict) -> tuple:
    # The paper's layout, independent of file order: predicted-latent rows first (its main table), then
    # hidden, then policy features; inside each, MLP, LSTM, Transformer, then other heads by name.
    head, _, kind = method.partition("/")
    kind_rank = KIND_ORDER.index(kind) if kind in KIND_ORDER else len(KIND_ORDER)
    head_rank = HEAD_ORDER.index(head) if head in HEAD_ORDER else len(HEAD_ORDER)
    return (kind_rank, head_rank, method)


def _at(fold_row: dict[str, Any], alpha: float) -> dict[str, float]:
    for row in fold_row["per_alpha"]:
        if row["alpha"] == alpha:
            return row
    return {}  # this fold lacks the α: every metric counts as missing there


def recompute_results(per_episode_file: str | Path) -> dict[str, Any]:
    """results.json recomputed from a scores.jsonl file alone."""
    episodes, bands = read_scores(per_episode_file)
    return compute_results(episodes, bands)


# -- writing -------------------------------------------------------------------------------------------


def _fmt(stat: dict[str, Any] | None, digits: int = 2) -> str:
    if not stat or stat.get("mean") is None:
        return "–"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def _best(methods: list[dict], key: str) -> str | None:
    values = [(m["summary"][key]["mean"], m["method"]) for m in methods if m["summary"][key]["mean"] is not None]
    return max(values)[1] if values else None


def results_markdown(results: dict[str, Any], title: str = "Failure-detection results") -> str:
    """The main table (a row per method; mean ± std over folds; chosen α) plus the hidden-vs-predicted table."""
    methods = results["methods"]
    best_auc, best_bal = _best(methods, "auroc"), _best(methods, "bal_acc")
    early = [f"first {round(100 * f)} %" for f in EARLY_AUROC.values()]
    header = ["Method", "ROC-AUC", *early, "α", *(h for _, h in TABLE_COLUMNS)]
    lines = [f"# {title}", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for m in methods:
        s = m["summary"]
        auc = _fmt(s["auroc"])
        bal = _fmt(s["bal_acc"])
        if m["method"] == best_auc:
            auc = f"**{auc}**"
        cells = [m["method"], auc, *(_fmt(s.get(key)) for key in EARLY_AUROC), f"{m['chosen_alpha']:.2f}"]
        for key, _ in TABLE_COLUMNS:
            if key == "bal_acc":
                cells.append(f"**{bal}**" if m["method"] == best_bal else bal)
            else:
                cells.append(_fmt(s[key], 1 if key in ("detect_time_steps", "mean_delay") else 2))
        lines.append("| " + " | ".join(cells) + " |")
    n_folds = max(m["n_folds"] for m in methods)
    lines += [
        "",
        f"Mean ± std (ddof 0) over {n_folds} test folds; {methods[0]['n_episodes']} test rollouts per method. "
        "ROC-AUC: per-rollout max score over the whole rollout; first f %: over each rollout's first ⌈f·T⌉ "
        "calls (early detection). α: chosen by the best balanced accuracy averaged "
        "over folds; BalAcc = (TPR + TNR)/2, TPR, TNR, detection times and onset delay at that α. "
        "T-det: mean over all failures of first alarm / the longest rollout of calibration ∪ test "
        "(SAFE; undetected = 1). "
        "Detect time: mean first-alarm call × executed steps per call, detected failures only. "
        "Onset delay: first alarm − true failure onset in calls, flagged failures with a known onset "
        "(negative = before the onset). Best ROC-AUC and BalAcc in bold. Definitions: docs/evaluation.md.",
    ]
    selected = results.get("selected")
    if selected is not None:
        lines += ["", *_selected_lines(selected)]
    ablation = _ablation_lines(methods)
    if ablation:
        lines += ["", *ablation]
    return "\n".join(lines) + "\n"


def _selected_lines(selected: dict[str, Any]) -> list[str]:
    # The row a user can deploy without having looked at the test folds (selection.py).
    s = selected["summary"]
    picks = ", ".join(f"fold {f['fold']} {f['method']} ({f['oof_auroc']:.3f})" for f in selected["folds"])
    return [
        "## Selected without the test fold",
        "",
        f"Per fold, the method with the highest out-of-fold ROC-AUC (every non-test rollout scored by the "
        f"cross-fitted member that never saw it; candidates: {', '.join(selected['candidates'])}): {picks}. "
        f"Its test results: ROC-AUC {_fmt(s['auroc'])}, BalAcc {_fmt(s['bal_acc'])} at α "
        f"{selected['chosen_alpha']:.2f}, TPR {_fmt(s['tpr'])}, TNR {_fmt(s['tnr'])}. "
        "To deploy: `foresight deploy --method auto` ranks the same way on every rollout (docs/evaluation.md).",
    ]


def _ablation_lines(methods: list[dict]) -> list[str]:
    # The paper's appendix table: ROC-AUC of each head on hidden vs predicted latents.
    cells: dict[tuple[str, str], dict] = {}
    for m in methods:
        head, sep, kind = m["method"].partition("/")
        if sep and kind in FEATURE_KINDS:
            cells[(kind, head)] = m["summary"]["auroc"]
    kinds = [k for k in FEATURE_KINDS if any(c[0] == k for c in cells)]
    heads = sorted({h for _, h in cells}, key=lambda h: (HEAD_ORDER.index(h) if h in HEAD_ORDER else 9, h))
    if len(kinds) < 2:
        return []
    lines = [
        "## ROC-AUC by feature kind",
        "",
        "| Features | " + " | ".join(heads) + " |",
        "|" + "---|" * (len(heads) + 1),
    ]
    for kind in kinds:
        lines.append(f"| {kind} | " + " | ".join(_fmt(cells.get((kind, h))) for h in heads) + " |")
    return lines


CSV_FIELDS = ("auroc", "auroc_early", *EARLY_AUROC, *ALPHA_METRICS)


def write_results(results: dict[str, Any], out_dir: str | Path) -> dict[str, Path]:
    """Write results.json, results.csv (a row per method), sweep.csv (method × fold × α) and results.md."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "results.json", "csv": out / "results.csv", "sweep": out / "sweep.csv",
             "md": out / "results.md"}  # fmt: skip
    write_json_atomic(paths["json"], results)
    with paths["csv"].open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["method", "chosen_alpha", "n_folds", "n_episodes", "n_failures",
                         *(f"{k}_{s}" for k in CSV_FIELDS for s in ("mean", "std"))])  # fmt: skip
        for m in results["methods"]:
            row = [m["method"], m["chosen_alpha"], m["n_folds"], m["n_episodes"], m["n_failures"]]
            for key in CSV_FIELDS:
                row += [_csv(m["summary"][key]["mean"]), _csv(m["summary"][key]["std"])]
            writer.writerow(row)
    keys = ("tpr", "tnr", "fpr", "bal_acc", "f1", "det_time", "detect_time_steps", "mean_delay", "share_flagged")
    with paths["sweep"].open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["method", "fold", "alpha", "n_test", "n_failures", "auroc", *EARLY_AUROC, *keys])
        for m in results["methods"]:
            for f in m["folds"]:
                for r in f["per_alpha"]:
                    writer.writerow([m["method"], f["fold"], r["alpha"], f["n_test"], f["n_failures"],
                                     _csv(f["auroc"]), *(_csv(f.get(k)) for k in EARLY_AUROC),
                                     *(_csv(r.get(k)) for k in keys)])  # fmt: skip
    paths["md"].write_text(results_markdown(results))
    return paths


def _csv(value: Any) -> str:
    return "" if value is None else repr(float(value))


def load_results(path: str | Path) -> dict[str, Any]:
    """Read a results.json back."""
    return json.loads(Path(path).read_text())
