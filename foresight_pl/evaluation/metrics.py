"""Rollout-level failure-detection metrics (paper §5.3, specs/baselines.md §3.4 and §6), pure numpy.

Conventions: failure is the positive class (label 1), success is 0. A rollout's per-call scores are a
1-D array s(t), t = 0..T-1. A first alarm is a call index, or -1 / None for "never flagged". Rates with
an empty denominator (e.g. TPR on a fold without failures) are NaN, not 0, so that averages over folds
can leave them out; the lead's report writes NaN as null.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from fractions import Fraction
from typing import Any, Literal

import numpy as np

from foresight_pl.errors import DataError

Mode = Literal["end", "early"]


# -- input checks ------------------------------------------------------------------------------------


def _labels(labels: Any, where: str = "labels") -> np.ndarray:
    y = np.asarray(labels)
    if y.ndim != 1:
        raise DataError(f"{where}: expected a 1-D array of 0/1 labels, found shape {y.shape}")
    bad = sorted({float(v) for v in np.unique(y)} - {0.0, 1.0})
    if bad:
        raise DataError(f"{where}: labels must be 0 (success) or 1 (failure), found {bad}")
    return y.astype(np.int64)


def _same_length(a: np.ndarray, b: np.ndarray, what_a: str, what_b: str) -> None:
    if len(a) != len(b):
        raise DataError(f"{len(a)} {what_a} but {len(b)} {what_b}")


def _trajectories(scores: Sequence[Any]) -> list[np.ndarray]:
    out = []
    for i, s in enumerate(scores):
        arr = np.asarray(s.detach().cpu().numpy() if hasattr(s, "detach") else s, dtype=np.float64)
        if arr.ndim != 1 or arr.size == 0:
            raise DataError(f"scores of rollout {i}: expected a non-empty 1-D array (T,), found shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise DataError(f"scores of rollout {i}: found a non-finite score")
        out.append(arr)
    return out


def _alarms(first_alarms: Any) -> np.ndarray:
    # None and any negative index mean "never flagged"; stored as -1.
    return np.array([-1 if a is None or a < 0 else int(a) for a in first_alarms], dtype=np.int64)


def _ratio(num: float, den: float) -> float:
    return float(num / den) if den else math.nan


# -- rollout-level scores and ROC-AUC ----------------------------------------------------------------


def task_min_steps(lengths: Sequence[int], tasks: Sequence[str]) -> np.ndarray:
    """Per rollout, the shortest rollout length of its task ("earliest stop", SAFE's task_min_step): -> (N,)."""
    lengths = np.asarray(lengths, dtype=np.int64)
    tasks = list(tasks)
    _same_length(lengths, np.asarray(tasks), "lengths", "tasks")
    shortest: dict[str, int] = {}
    for n, task in zip(lengths.tolist(), tasks):
        shortest[task] = min(n, shortest.get(task, n))
    return np.array([shortest[t] for t in tasks], dtype=np.int64)


def max_scores(scores: Sequence[Any], limits: int | Sequence[int | None] | None = None) -> np.ndarray:
    """Per-rollout max score, over the whole rollout or its first `limit` calls: N × (T_i,) -> (N,)."""
    seqs = _trajectories(scores)
    if limits is None or isinstance(limits, (int, np.integer)):
        limits = [limits] * len(seqs)
    limits = list(limits)
    if len(limits) != len(seqs):
        raise DataError(f"max_scores: {len(seqs)} rollouts but {len(limits)} limits")
    out = []
    for i, (s, lim) in enumerate(zip(seqs, limits)):
        if lim is not None and lim < 1:
            raise DataError(f"max_scores: limit of rollout {i} must be >= 1, found {lim}")
        out.append(s[: lim if lim is not None else len(s)].max())
    return np.array(out, dtype=np.float64)


def _rollout_scores(scores: Any, where: str = "scores") -> np.ndarray:
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 1:
        raise DataError(f"{where}: expected a 1-D array of rollout scores (N,), found shape {s.shape}")
    if np.any(np.isnan(s)):
        raise DataError(f"{where}: rollout scores must not be NaN, found NaN at index {int(np.argmax(np.isnan(s)))}")
    return s


def roc_curve(labels: Any, scores: Any) -> tuple[np.ndarray, np.ndarray]:
    """ROC curve of rollout scores, failure positive, one point per distinct threshold, from (0, 0):
    labels (N,), scores (N,) -> fpr (K+1,), tpr (K+1,). A missing class gives a rate of 0 throughout."""
    y = _labels(labels)
    s = _rollout_scores(scores)
    _same_length(y, s, "labels", "scores")
    n_pos, n_neg = int(y.sum()), int((1 - y).sum())
    order = np.argsort(-s, kind="mergesort")
    s, y = s[order], y[order]
    # The last index of each run of tied scores: a threshold cannot separate ties.
    cut = np.r_[np.flatnonzero(np.diff(s)), len(s) - 1] if len(s) else np.zeros(0, dtype=np.int64)
    tp, fp = np.cumsum(y)[cut], np.cumsum(1 - y)[cut]
    fpr = np.r_[0.0, fp / n_neg] if n_neg else np.zeros(len(cut) + 1)
    tpr = np.r_[0.0, tp / n_pos] if n_pos else np.zeros(len(cut) + 1)
    return fpr, tpr


def roc_auc(labels: Any, scores: Any) -> float:
    """ROC-AUC of rollout scores (N,) against labels (N,), failure positive; NaN if one class is missing.

    The trapezoidal area under :func:`roc_curve` (ties form one diagonal step, i.e. count one half), which
    is sklearn.metrics.roc_auc_score and the Mann–Whitney statistic with average ranks. NaN scores raise
    DataError.
    """
    fpr, tpr = roc_curve(labels, scores)
    if fpr[-1] == 0.0 or tpr[-1] == 0.0:  # no successes or no failures: the curve is undefined
        return math.nan
    return float(np.sum(np.diff(fpr) * (tpr[1:] + tpr[:-1]) / 2.0))


def rollout_roc_auc(
    scores: Sequence[Any], labels: Any, *, mode: Mode = "end", tasks: Sequence[str] | None = None
) -> float:
    """ROC-AUC of the per-rollout max score: mode "end" over the whole rollout (paper), "early" up to the
    task's shortest rollout (SAFE's falert_early, needs `tasks`)."""
    seqs = _trajectories(scores)
    limits = _limits(seqs, mode, tasks)
    return roc_auc(labels, max_scores(seqs, limits))


#: Early detection: ROC-AUC of the per-rollout max over the first ⌈f·T⌉ calls, for each of these f.
EARLY_FRACTIONS = (0.25, 0.5, 0.75)


def prefix_length(num_calls: int, fraction: float) -> int:
    """Calls in the first `fraction` of a rollout of T calls: ⌈f·T⌉ (T = 50: 13, 25, 38 for 25/50/75 %).

    Rounded up, so every rollout keeps at least one call and f = 1 is the whole rollout; computed on the
    exact rational value of f, so 0.1 · 30 is 3, not 4.
    """
    if not 0.0 < fraction <= 1.0:
        raise DataError(f"prefix fraction: expected a value in (0, 1], found {fraction}")
    if num_calls < 1:
        raise DataError(f"prefix length: a rollout needs at least one call, found {num_calls}")
    return math.ceil(Fraction(fraction).limit_denominator(10**6) * int(num_calls))


def prefix_roc_auc(scores: Sequence[Any], labels: Any, fraction: float) -> float:
    """ROC-AUC of each rollout's max score over its first ⌈f·T_i⌉ calls: N × (T_i,), (N,) -> float."""
    seqs = _trajectories(scores)
    return roc_auc(labels, max_scores(seqs, [prefix_length(len(s), fraction) for s in seqs]))


def _limits(seqs: list[np.ndarray], mode: str, tasks: Sequence[str] | None) -> list[int] | None:
    if mode == "end":
        return None
    if mode != "early":
        raise DataError(f"metrics mode: expected 'end' or 'early', found {mode!r}")
    if tasks is None:
        raise DataError("metrics mode 'early' needs the task of every rollout (tasks=...), found none")
    return task_min_steps([len(s) for s in seqs], tasks).tolist()


# -- threshold metrics on rollout-level predictions ---------------------------------------------------


def confusion_counts(labels: Any, predicted: Any) -> dict[str, int]:
    """TP, FP, TN, FN of rollout predictions (1 = flagged as failure): (N,), (N,) -> counts."""
    y = _labels(labels)
    p = _labels(np.asarray(predicted).astype(np.int64), "predicted labels")
    _same_length(y, p, "labels", "predictions")
    return {
        "tp": int(((y == 1) & (p == 1)).sum()),
        "fp": int(((y == 0) & (p == 1)).sum()),
        "tn": int(((y == 0) & (p == 0)).sum()),
        "fn": int(((y == 1) & (p == 0)).sum()),
    }


def true_positive_rate(labels: Any, predicted: Any) -> float:
    """TPR = TP / (TP + FN): share of failures flagged; NaN without failures."""
    c = confusion_counts(labels, predicted)
    return _ratio(c["tp"], c["tp"] + c["fn"])


def true_negative_rate(labels: Any, predicted: Any) -> float:
    """TNR = TN / (TN + FP): share of successes not flagged; NaN without successes."""
    c = confusion_counts(labels, predicted)
    return _ratio(c["tn"], c["tn"] + c["fp"])


def balanced_accuracy(labels: Any, predicted: Any) -> float:
    """(TPR + TNR) / 2; NaN when either class is missing (sklearn would average the present class only)."""
    return (true_positive_rate(labels, predicted) + true_negative_rate(labels, predicted)) / 2.0


def f1_score(labels: Any, predicted: Any) -> float:
    """F1 of the failure class, 2TP / (2TP + FP + FN); 0 when there is nothing to count (sklearn's default)."""
    c = confusion_counts(labels, predicted)
    den = 2 * c["tp"] + c["fp"] + c["fn"]
    return float(2 * c["tp"] / den) if den else 0.0


def classification_metrics(labels: Any, predicted: Any) -> dict[str, float]:
    """Every rollout-level threshold metric at once: tpr, tnr, fpr, fnr, bal_acc, f1, accuracy, weighted_acc
    (TPR·share of successes + TNR·share of failures, as both references log it) and the counts."""
    c = confusion_counts(labels, predicted)
    n_pos, n_neg = c["tp"] + c["fn"], c["tn"] + c["fp"]
    n = n_pos + n_neg
    tpr, tnr = _ratio(c["tp"], n_pos), _ratio(c["tn"], n_neg)
    return {
        "tpr": tpr,
        "tnr": tnr,
        "fpr": 1.0 - tnr,
        "fnr": 1.0 - tpr,
        "bal_acc": (tpr + tnr) / 2.0,
        "f1": f1_score(labels, predicted),
        "accuracy": _ratio(c["tp"] + c["tn"], n),
        "weighted_acc": tpr * _ratio(n_neg, n) + tnr * _ratio(n_pos, n),
        **{k: float(v) for k, v in c.items()},
    }


# -- detection time ------------------------------------------------------------------------------------


def detection_time_normalized(first_alarms: Any, labels: Any, lengths: int | Sequence[int]) -> float:
    """SAFE's avg_det_time: mean over all true failures of (first alarm, or L if none) / L; NaN without failures.

    `lengths` is L per rollout (or one L for all): the padded common length in mode "end", the task's
    shortest rollout in mode "early". An undetected failure counts as 1.0.
    """
    a = _alarms(first_alarms)
    y = _labels(labels)
    _same_length(a, y, "first alarms", "labels")
    L = np.broadcast_to(np.asarray(lengths, dtype=np.float64), a.shape)
    if np.any(L <= 0):
        raise DataError("detection_time_normalized: every length L must be positive")
    fail = y == 1
    if not fail.any():
        return math.nan
    t = np.where(a[fail] >= 0, np.minimum(a[fail], L[fail]), L[fail])
    return float(np.mean(t / L[fail]))


def detection_time_detected(first_alarms: Any, labels: Any, steps_per_call: float = 1.0) -> tuple[float, float]:
    """FAIL-Detect's Detect Time: mean first alarm over detected failures only, × steps_per_call, and its
    standard error (sample std, ddof=1, / √n; FAIL-Detect does not fix ddof): -> (mean, se); NaN when no
    failure was detected (se NaN for one)."""
    a = _alarms(first_alarms)
    y = _labels(labels)
    _same_length(a, y, "first alarms", "labels")
    t = a[(y == 1) & (a >= 0)].astype(np.float64) * steps_per_call
    if t.size == 0:
        return math.nan, math.nan
    se = float(t.std(ddof=1) / math.sqrt(t.size)) if t.size > 1 else math.nan
    return float(t.mean()), se


def onset_metrics(first_alarms: Any, labels: Any, onsets: Sequence[int | None]) -> dict[str, float]:
    """Against a true failure onset (synthetic data carry one): failures with an onset only.

    delay = first alarm − onset in calls (negative: flagged before the onset, i.e. predicted);
    returns mean/median delay over flagged failures, the share flagged before the episode ends (any
    alarm), the share flagged before the onset, and the number of failures with an onset.
    """
    a = _alarms(first_alarms)
    y = _labels(labels)
    _same_length(a, y, "first alarms", "labels")
    if len(onsets) != len(a):
        raise DataError(f"{len(a)} first alarms but {len(onsets)} onsets")
    rows = [(int(al), int(on)) for al, lab, on in zip(a, y, onsets) if lab == 1 and on is not None]
    n = len(rows)
    delays = np.array([al - on for al, on in rows if al >= 0], dtype=np.float64)
    return {
        "n_failures_with_onset": float(n),
        "mean_delay": float(delays.mean()) if delays.size else math.nan,
        "median_delay": float(np.median(delays)) if delays.size else math.nan,
        "share_flagged": _ratio(sum(al >= 0 for al, _ in rows), n),
        "share_flagged_before_onset": _ratio(sum(0 <= al < on for al, on in rows), n),
    }


# -- everything for one band --------------------------------------------------------------------------


def band_metrics(
    scores: Sequence[Any],
    labels: Any,
    delta: Any,
    *,
    mode: Mode = "end",
    tasks: Sequence[str] | None = None,
    onsets: Sequence[int | None] | None = None,
    steps_per_call: float = 1.0,
) -> dict[str, float]:
    """Alarm every rollout against one band δ (L,) (held beyond L) and compute every threshold metric.

    mode "end": an alarm may come at any call of the rollout, detection time normalised by SAFE's padded
    T = the longest of calibration ∪ test, i.e. max(len(δ), longest test rollout) (δ spans the longest
    calibration success). mode "early": only calls t < the task's shortest rollout count,
    normalised by that length. Alarms only happen at real calls (SAFE also pads test rollouts with their
    last score, which can raise an alarm after the episode ended; we do not).
    """
    from foresight_pl.conformal.functional import first_alarms as _first_alarms

    seqs = _trajectories(scores)
    y = _labels(labels)
    _same_length(np.arange(len(seqs)), y, "rollouts", "labels")
    limits = _limits(seqs, mode, tasks)
    alarms = _first_alarms(seqs, delta, limits)
    if limits is None:
        L = max(len(np.atleast_1d(np.asarray(delta))), max(len(s) for s in seqs))
    else:
        L = np.asarray(limits)
    out = classification_metrics(y, alarms >= 0)
    out["det_time"] = detection_time_normalized(alarms, y, L)
    out["detect_time_steps"], out["detect_time_steps_se"] = detection_time_detected(alarms, y, steps_per_call)
    if onsets is not None:
        out.update(onset_metrics(alarms, y, onsets))
    return out
