"""The jackknife band scheme: leave-one-out scores against hand loops, its false-alarm rate, its errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from foresight_pl.conformal.functional import Band, fit_band, fit_bands
from foresight_pl.errors import ConfigError, DataError


def _hand_std(rows: list[list[float]], t: int) -> tuple[float, float]:
    """Mean and ddof-1 std of column t, by plain Python sums."""
    col = [r[t] for r in rows]
    m = sum(col) / len(col)
    return m, math.sqrt(sum((v - m) ** 2 for v in col) / (len(col) - 1))


def test_jackknife_band_equals_a_hand_loop_over_leave_one_out_parts():
    rng = np.random.default_rng(3)
    curves = rng.normal(size=(6, 4)).round(3)
    rows = curves.tolist()
    alpha = 0.3  # k = ceil(7 * 0.7) = 5 of the 6 scores
    r = []
    for i in range(6):
        others = rows[:i] + rows[i + 1 :]
        r.append(max((rows[i][t] - _hand_std(others, t)[0]) / (_hand_std(others, t)[1] + 1e-8) for t in range(4)))
    q_hat = sorted(r)[4]
    band = fit_band(list(curves), alpha, modulation="std", scheme="jackknife")
    assert band.scheme == "jackknife" and band.n_mean == band.n_score == band.n_calib == 6
    assert band.q_hat == pytest.approx(q_hat, abs=1e-12)
    for t in range(4):
        m, sd = _hand_std(rows, t)
        assert band.mu[t] == pytest.approx(m, abs=1e-12)
        assert band.delta[t] == pytest.approx(m + q_hat * (sd + 1e-8), abs=1e-10)


def test_jackknife_with_tfunc_uses_each_parts_own_tfunc_width():
    curves = np.array([[0.1, 0.4, 0.2], [0.3, 0.1, 0.5], [0.2, 0.2, 0.2], [0.6, 0.3, 0.1], [0.0, 0.5, 0.4]])
    alpha = 0.5  # k1 over 4 others = ceil(5 * 0.5) = 3: the 3 least deviating of the others set σ
    r = []
    for i in range(5):
        others = np.delete(curves, i, axis=0)
        mu = others.mean(0)
        dev = np.abs(others - mu)
        keep = np.argsort(dev.max(1), kind="stable")[:3]
        sigma = dev[keep].max(0) + 1e-8
        r.append(((curves[i] - mu) / sigma).max())
    band = fit_band(curves, alpha, modulation="tfunc", scheme="jackknife")
    assert band.q_hat == pytest.approx(sorted(r)[2], abs=1e-12)  # k = ceil(6 * 0.5) = 3


def test_jackknife_false_alarm_rate_stays_at_alpha_on_exchangeable_successes():
    # 12 calibration successes (what ~25 calibration rollouts hold), random-walk score curves; the share of
    # fresh successes that ever cross the band must stay near α (it is not a finite-sample guarantee).
    rng = np.random.default_rng(0)
    alpha, reps, crossed = 0.2, 1500, {"split": 0, "jackknife": 0}
    for _ in range(reps):
        walks = np.cumsum(rng.normal(size=(13, 15)), axis=1) * np.linspace(0.5, 2.0, 15)
        calib, fresh = walks[:12], walks[12]
        for scheme in crossed:
            band = fit_band(list(calib), alpha, modulation="std", split_fraction=0.5, scheme=scheme)
            crossed[scheme] += int(np.any(fresh >= band.delta))
    rate = {k: v / reps for k, v in crossed.items()}
    se = math.sqrt(alpha * (1 - alpha) / reps)
    assert rate["jackknife"] <= alpha + 3 * se, rate
    assert rate["jackknife"] >= alpha / 2, rate  # conservative (n − 1 stats in r_i), not so much it never alarms
    assert rate["split"] <= alpha + 3 * se, rate


def test_jackknife_uses_every_success_for_the_quantile():
    # With 12 successes the split's 6 scores give +inf at α = 0.1 (k = 7 > 6); the jackknife's 12 do not.
    curves = list(np.random.default_rng(1).normal(size=(12, 5)))
    split = fit_band(curves, 0.1, modulation="std", split_fraction=0.5)
    jack = fit_band(curves, 0.1, modulation="std", scheme="jackknife")
    assert not split.is_finite and jack.is_finite


def test_jackknife_band_round_trips_and_old_records_read_as_split():
    band = fit_bands(list(np.random.default_rng(2).normal(size=(5, 3))), [0.5], modulation="std", scheme="jackknife")[0]
    again = Band.from_dict(band.to_dict())
    assert again.scheme == "jackknife"
    np.testing.assert_array_equal(again.delta, band.delta)
    old = band.to_dict()
    del old["scheme"]
    assert Band.from_dict(old).scheme == "split"


def test_jackknife_needs_three_successes_with_std_and_names_the_scheme():
    with pytest.raises(DataError, match=r"jackknife.*at least 3 calibration successes, found 2"):
        fit_band([np.zeros(3), np.ones(3)], 0.5, modulation="std", scheme="jackknife")
    with pytest.raises(ConfigError, match="scheme"):
        fit_band([np.zeros(3)] * 4, 0.5, scheme="loo")  # type: ignore[arg-type]


def test_the_callback_refuses_an_unknown_scheme_by_name():
    from foresight_pl.conformal.callback import ConformalCalibration

    expected = r"ConformalCalibration: scheme must be one of \['split', 'jackknife'\], found 'loo'"
    with pytest.raises(ConfigError, match=expected):
        ConformalCalibration(scheme="loo")
