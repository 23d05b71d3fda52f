"""Metrics against scikit-learn and hand-computed detection times."""

from __future__ import annotations

import math

import numpy as np
import pytest
from sklearn.metrics import balanced_accuracy_score, f1_score, roc_auc_score

from foresight_pl.errors import DataError
from foresight_pl.evaluation import metrics as M


def test_roc_auc_matches_sklearn_with_ties() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        n = int(rng.integers(2, 60))
        y = rng.integers(0, 2, n)
        if y.min() == y.max():
            y[0] = 1 - y[0]
        s = rng.integers(0, 6, n) / 5.0  # many ties
        assert M.roc_auc(y, s) == pytest.approx(roc_auc_score(y, s), abs=1e-12)
        s = rng.normal(size=n)
        assert M.roc_auc(y, s) == pytest.approx(roc_auc_score(y, s), abs=1e-12)
    assert math.isnan(M.roc_auc([1, 1], [0.1, 0.2]))


def test_rollout_roc_auc_end_and_early() -> None:
    scores = [np.array([0.1, 0.9]), np.array([0.2, 0.3, 0.95]), np.array([0.5]), np.array([0.6, 0.1, 0.1])]
    labels = [1, 1, 0, 0]
    tasks = ["a", "a", "b", "b"]
    # end: max = [0.9, 0.95, 0.5, 0.6] -> perfect separation
    assert M.rollout_roc_auc(scores, labels) == pytest.approx(1.0)
    # early: task a min length 2 -> [0.9, 0.3]; task b min length 1 -> [0.5, 0.6]
    np.testing.assert_array_equal(M.task_min_steps([2, 3, 1, 3], tasks), [2, 2, 1, 1])
    early_max = [0.9, 0.3, 0.5, 0.6]
    assert M.rollout_roc_auc(scores, labels, mode="early", tasks=tasks) == pytest.approx(
        roc_auc_score(labels, early_max)
    )
    with pytest.raises(DataError, match="needs the task"):
        M.rollout_roc_auc(scores, labels, mode="early")


def test_threshold_metrics_match_sklearn() -> None:
    rng = np.random.default_rng(1)
    for _ in range(50):
        n = int(rng.integers(2, 50))
        y = rng.integers(0, 2, n)
        y[0], y[-1] = 0, 1
        p = rng.integers(0, 2, n)
        m = M.classification_metrics(y, p)
        assert m["bal_acc"] == pytest.approx(balanced_accuracy_score(y, p))
        assert M.balanced_accuracy(y, p) == pytest.approx(balanced_accuracy_score(y, p))
        assert m["f1"] == pytest.approx(f1_score(y, p, zero_division=0))
        assert M.f1_score(y, p) == pytest.approx(f1_score(y, p, zero_division=0))
        tp, fn = np.sum((y == 1) & (p == 1)), np.sum((y == 1) & (p == 0))
        assert M.true_positive_rate(y, p) == pytest.approx(tp / (tp + fn))
        assert m["tpr"] + m["fnr"] == pytest.approx(1) and m["tnr"] + m["fpr"] == pytest.approx(1)


def test_undefined_rates_are_nan() -> None:
    assert math.isnan(M.true_positive_rate([0, 0], [1, 0]))
    assert M.true_negative_rate([0, 0], [1, 0]) == 0.5
    assert math.isnan(M.balanced_accuracy([0, 0], [1, 0]))
    assert M.f1_score([0, 0], [0, 0]) == 0.0


def test_detection_times_hand_computed() -> None:
    labels = [1, 1, 1, 0, 0]
    alarms = [2, -1, 5, 0, None]  # failure 2 never flagged; successes don't count
    # SAFE: all failures, undetected = L. With L = 10: (2/10 + 10/10 + 5/10) / 3 = 1.7/3
    assert M.detection_time_normalized(alarms, labels, 10) == pytest.approx(1.7 / 3)
    # Per-rollout L = [4, 8, 5, ...]: alarm 5 >= L = 5 is clipped to 1.0 -> (0.5 + 1 + 1) / 3
    assert M.detection_time_normalized(alarms, labels, [4, 8, 5, 1, 1]) == pytest.approx(2.5 / 3)
    # FAIL-Detect: detected failures only, 8 env steps per call: mean(16, 40) = 28, se = std([16, 40], ddof=1)/√2
    mean, se = M.detection_time_detected(alarms, labels, steps_per_call=8)
    assert mean == pytest.approx(28.0)
    assert se == pytest.approx(np.std([16, 40], ddof=1) / math.sqrt(2))
    assert all(math.isnan(v) for v in M.detection_time_detected([-1, 3], [1, 0]))
    assert math.isnan(M.detection_time_normalized([1], [0], 5))


def test_onset_metrics_hand_computed() -> None:
    labels = [1, 1, 1, 1, 0]
    alarms = [7, 3, -1, 9, 2]
    onsets = [5, 6, 4, None, None]  # the 4th failure has no onset: left out
    m = M.onset_metrics(alarms, labels, onsets)
    assert m["n_failures_with_onset"] == 3
    assert m["mean_delay"] == pytest.approx((2 + -3) / 2)
    assert m["median_delay"] == pytest.approx(-0.5)
    assert m["share_flagged"] == pytest.approx(2 / 3)
    assert m["share_flagged_before_onset"] == pytest.approx(1 / 3)


def test_band_metrics_end_and_early() -> None:
    delta = np.array([0.5, 0.5, 0.8])  # held at 0.8 beyond t = 2
    scores = [
        np.array([0.1, 0.6, 0.2, 0.2]),  # failure, alarm at 1
        np.array([0.1, 0.1, 0.1, 0.9]),  # failure, alarm at 3 (0.9 >= 0.8)
        np.array([0.1, 0.2]),  # success, no alarm
        np.array([0.1, 0.1, 0.85]),  # success, false alarm at 2
    ]
    labels = [1, 1, 0, 0]
    tasks = ["a", "a", "b", "b"]
    m = M.band_metrics(scores, labels, delta, onsets=[0, 2, None, None], steps_per_call=8)
    assert (m["tp"], m["fn"], m["tn"], m["fp"]) == (2, 0, 1, 1)
    assert m["bal_acc"] == pytest.approx(0.75)
    assert m["det_time"] == pytest.approx((1 / 4 + 3 / 4) / 2)  # L = longest rollout = 4
    assert m["detect_time_steps"] == pytest.approx(16.0)
    assert m["mean_delay"] == pytest.approx(1.0)  # (1 - 0 + 3 - 2) / 2
    # early: task a stops at 4 calls (both have 4), task b at 2 -> the false alarm at 2 is discarded.
    e = M.band_metrics(scores, labels, delta, mode="early", tasks=tasks)
    assert (e["tp"], e["fp"]) == (2, 0) and e["bal_acc"] == pytest.approx(1.0)


def test_bad_inputs() -> None:
    with pytest.raises(DataError, match=r"labels must be 0 \(success\) or 1 \(failure\), found \[2.0\]"):
        M.roc_auc([0, 2], [0.1, 0.2])
    with pytest.raises(DataError, match="2 labels but 3 scores"):
        M.roc_auc([0, 1], [0.1, 0.2, 0.3])
    # A NaN score used to sort last and give AUC 1.0 here; docs/metrics.md promises a DataError.
    with pytest.raises(DataError, match="must not be NaN, found NaN at index 1"):
        M.roc_auc([0, 1, 0, 1], [0.1, float("nan"), 0.3, 0.4])
    with pytest.raises(DataError, match="rollout 1: expected a non-empty"):
        M.max_scores([[0.1], []])


def test_end_mode_det_time_uses_safe_padded_length() -> None:
    # SAFE pads calibration and test to their common longest length: the band spans 6 calls (the longest
    # calibration success), the test rollouts 3, so L = 6 and the alarm at call 2 gives 2/6, not 2/3.
    scores = [np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 0.0])]
    m = M.band_metrics(scores, [1, 0], np.full(6, 0.5))
    assert m["det_time"] == pytest.approx(2 / 6)
    # A test rollout longer than the band sets L instead.
    m = M.band_metrics([np.array([0.0, 0.0, 1.0, 0.0])], [1], np.full(2, 0.5))
    assert m["det_time"] == pytest.approx(2 / 4)
