"""The functional band: hand-computed fixture, an independent reference, Monte-Carlo coverage, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from foresight_pl.conformal.functional import (
    Band,
    alarm_sequence,
    conformal_quantile,
    finite_sample_rank,
    first_alarm,
    first_alarms,
    fit_band,
    fit_bands,
    pad_last_value,
    split_calibration,
    successes_only,
)
from foresight_pl.errors import ConfigError, DataError

# Hand-computed fixture: n = 9 successes, T = 3, no shuffle, split_fraction 0.34 -> A = first 3, B = last 6.
# A: mu = [1, 2, 1]; |s - mu| = [1,2,1], [2,2,2], [1,4,1]; sup deviations D = 2, 2, 4.
SET_A = [[0, 0, 0], [3, 0, 3], [0, 6, 0]]
# B: b4 and b5 are short, padded with their last value to [0,0,0] and [1,5,5].
SET_B = [[1, 2, 1], [3, 2, 1], [1, 8, 1], [0], [1, 5], [2, 3, 4]]
FIXTURE = [np.array(s, dtype=float) for s in SET_A + SET_B]
KW = {"split_fraction": 0.34, "shuffle": False}

# alpha = 0.5: k1 = ceil(4 * 0.5) = 2 -> gamma = 2nd smallest D = 2 -> keep the first two -> sigma = [2, 2, 2].
#   r = max_t (s - mu)/sigma over B = [0, 1, 3, -0.5, 2, 1.5]; sorted [-0.5, 0, 1, 1.5, 2, 3].
#   finite: k = ceil(7 * 0.5) = 4 -> q = 1.5, delta = [4, 5, 4].
#   linear: position 5 * 0.5 = 2.5 -> 1 + 0.5 * (1.5 - 1) = 1.25, delta = [3.5, 4.5, 3.5].
# alpha = 0.2: k1 = ceil(4 * 0.8) = 4 > 3 -> keep all -> sigma = [2, 4, 2].
#   r = [0, 1, 1.5, -0.5, 2, 1.5]; sorted [-0.5, 0, 1, 1.5, 1.5, 2].
#   finite: k = ceil(7 * 0.8) = 6 -> q = 2, delta = [5, 10, 5].  linear: position 4 -> 1.5, delta = [4, 8, 4].
# alpha = 0.1: finite k = ceil(7 * 0.9) = 7 > 6 -> q = inf; linear: position 4.5 -> 1.75.
HAND = {
    (0.5, "finite_sample"): ([2, 2, 2], 1.5, [4, 5, 4]),
    (0.5, "linear"): ([2, 2, 2], 1.25, [3.5, 4.5, 3.5]),
    (0.2, "finite_sample"): ([2, 4, 2], 2.0, [5, 10, 5]),
    (0.2, "linear"): ([2, 4, 2], 1.5, [4, 8, 4]),
    (0.1, "linear"): ([2, 4, 2], 1.75, [4.5, 9, 4.5]),
}


@pytest.mark.parametrize(("alpha", "mode"), list(HAND))
def test_hand_computed_fixture(alpha: float, mode: str) -> None:
    sigma, q_hat, delta = HAND[(alpha, mode)]
    band = fit_band(FIXTURE, alpha, quantile=mode, **KW)
    assert (band.n_calib, band.n_mean, band.n_score) == (9, 3, 6)
    np.testing.assert_allclose(band.mu, [1, 2, 1], atol=1e-12)
    np.testing.assert_allclose(band.sigma, sigma, atol=2e-8)
    assert band.q_hat == pytest.approx(q_hat, abs=1e-7)
    np.testing.assert_allclose(band.delta, delta, atol=1e-7)
    assert band.horizon == 3


def test_hand_fixture_infinite_band_when_rank_exceeds_n() -> None:
    band = fit_band(FIXTURE, 0.1, **KW)
    assert band.q_hat == math.inf and not band.is_finite
    assert np.all(np.isinf(band.delta))
    assert first_alarm([1e9, 1e9], band) is None
    with pytest.raises(ConfigError, match=r"rank ceil\(\(n\+1\)\(1-alpha\)\)=7 of n=6.*alpha >= 1/\(n\+1\) = 0.1429"):
        fit_band(FIXTURE, 0.1, overflow="error", **KW)


def test_hand_fixture_std_modulation() -> None:
    band = fit_band(FIXTURE, 0.5, modulation="std", **KW)
    np.testing.assert_allclose(band.sigma, [math.sqrt(3), math.sqrt(12), math.sqrt(3)], atol=1e-7)
    # r over B with sigma = [√3, √12, √3]: b3 -> 6/√12 = √3, b5 -> 4/√3 (max), b6 -> 3/√3 = √3, b2 -> 2/√3.
    r = sorted([0.0, 2 / math.sqrt(3), math.sqrt(3), -1 / math.sqrt(3), 4 / math.sqrt(3), math.sqrt(3)])
    assert band.q_hat == pytest.approx(r[3], abs=1e-7)  # k = 4


def test_band_held_beyond_horizon_and_alarm_latches() -> None:
    band = fit_band(FIXTURE, 0.5, **KW)  # delta = [4, 5, 4]
    np.testing.assert_allclose(band.threshold(6), [4, 5, 4, 4, 4, 4], atol=1e-7)
    np.testing.assert_allclose(band.threshold(2), [4, 5], atol=1e-7)
    scores = np.array([0.0, 5.0, 0.0, 1.0])  # reaches delta exactly at t = 1 (inclusive)
    assert first_alarm(scores, band.delta - 1e-6) == 1
    assert first_alarm(scores, band.delta - 1e-6, limit=1) is None
    np.testing.assert_array_equal(alarm_sequence(scores, band.delta - 1e-6), [False, True, True, True])
    assert first_alarm([0, 0, 0, 0, 4.5], band) == 4  # beyond the horizon, against the held last value
    np.testing.assert_array_equal(first_alarms([[0, 0], [9], [0, 0, 0, 4.2]], band), [-1, 0, 3])
    assert first_alarm([0, 0, 4.2], band, limit=2) is None


def test_inclusive_threshold() -> None:
    assert first_alarm([0.0, 0.5], np.array([0.5, 0.5])) == 1
    assert first_alarm([0.0, 0.4999], np.array([0.5, 0.5])) is None


def test_pad_last_value() -> None:
    out = pad_last_value([np.array([1.0, 2.0]), np.array([5.0]), np.array([3.0, 4.0, 7.0])])
    np.testing.assert_array_equal(out, [[1, 2, 2], [5, 5, 5], [3, 4, 7]])
    np.testing.assert_array_equal(pad_last_value([[1.0]], length=3), [[1, 1, 1]])
    with pytest.raises(ConfigError, match="horizon 2 is shorter than the longest trajectory \\(3 steps\\)"):
        pad_last_value([[1, 2, 3]], length=2)


def test_split_is_seeded_disjoint_and_covers() -> None:
    a, b = split_calibration(20, seed=3)
    assert len(a) == 6 and len(b) == 14
    assert sorted(np.concatenate([a, b]).tolist()) == list(range(20))
    a2, b2 = split_calibration(20, seed=3)
    np.testing.assert_array_equal(a, a2)
    np.testing.assert_array_equal(b, b2)
    a3, _ = split_calibration(20, seed=4)
    assert not np.array_equal(a, a3)
    a, b = split_calibration(1)
    assert a.tolist() == b.tolist() == [0]
    a, b = split_calibration(2)
    assert len(a) == 1 and len(b) == 1  # int(0.6) = 0 is raised to 1 so A is never empty
    a, b = split_calibration(10, shuffle=False)
    assert a.tolist() == [0, 1, 2] and b.tolist() == list(range(3, 10))
    a, b = split_calibration(3, split_fraction=0.5, min_first=2)
    assert len(a) == 2 and len(b) == 1  # int(1.5) = 1 is raised to the 2 a sample std needs


def test_std_band_takes_two_successes_for_its_std_when_there_are_three() -> None:
    succ = [np.array([0.1, 0.2]), np.array([0.3, 0.1]), np.array([0.2, 0.5])]
    band = fit_band(succ, 0.5, quantile="linear", modulation="std", split_fraction=0.5, shuffle=False)
    assert (band.n_mean, band.n_score) == (2, 1)
    # by hand: A = the first two, μ = (0.2, 0.15), σ = ddof-1 std = (0.1414.., 0.0707..), B's sup-score is q̂
    sigma = np.array([np.std([0.1, 0.3], ddof=1), np.std([0.2, 0.1], ddof=1)]) + 1e-8
    np.testing.assert_allclose(band.sigma, sigma)
    assert band.q_hat == pytest.approx(max(abs(0.2 - 0.2) / sigma[0], abs(0.5 - 0.15) / sigma[1]))
    with pytest.raises(DataError, match=r"modulation .std. needs at least 2 trajectories .* found 1"):
        fit_band(succ[:2], 0.5, quantile="linear", modulation="std", split_fraction=0.5)


def test_single_success_uses_it_for_both_parts() -> None:
    band = fit_band([np.array([0.1, 0.4, 0.2])], 0.5, quantile="linear")
    np.testing.assert_allclose(band.mu, [0.1, 0.4, 0.2])
    assert band.q_hat == pytest.approx(0.0, abs=1e-6)


def _reference_linear_band(succ: list[np.ndarray], alpha: float, n1: int) -> tuple[np.ndarray, float, np.ndarray]:
    """specs/baselines.md §1 written out with loops, independently of the package."""
    length = max(len(s) for s in succ)
    padded = [list(s) + [s[-1]] * (length - len(s)) for s in succ]
    set_a, set_b = padded[:n1], padded[n1:]
    mu = [sum(row[t] for row in set_a) / len(set_a) for t in range(length)]
    dev = [[abs(row[t] - mu[t]) for t in range(length)] for row in set_a]
    sup = [max(d) for d in dev]
    k1 = int(np.ceil((n1 + 1) * (1 - alpha)))
    if k1 > n1:
        kept = list(range(n1))
    else:
        gamma = sorted(sup)[k1 - 1]
        kept = [i for i in range(n1) if sup[i] <= gamma]
    sigma = [max(dev[i][t] for i in kept) + 1e-8 for t in range(length)]
    r = sorted(max((row[t] - mu[t]) / sigma[t] for t in range(length)) for row in set_b)
    # numpy's default "linear" quantile: h = (n - 1) p, interpolate between the floor and ceil order stats.
    h = (len(r) - 1) * (1 - alpha)
    lo = math.floor(h)
    hi = min(lo + 1, len(r) - 1)
    q = r[lo] + (h - lo) * (r[hi] - r[lo])
    return np.array(mu), q, np.array(mu) + q * np.array(sigma)


def test_linear_matches_independent_reference_on_random_cases() -> None:
    rng = np.random.default_rng(0)
    for _ in range(60):
        n = int(rng.integers(2, 40))
        alpha = float(rng.choice([0.02, 0.05, 0.1, 0.25, 0.45, 0.5, 0.7, 0.9]))
        succ = [rng.gamma(2.0, size=int(rng.integers(1, 15))) for _ in range(n)]
        band = fit_band(succ, alpha, quantile="linear", shuffle=False)
        mu, q, delta = _reference_linear_band(succ, alpha, band.n_mean)
        np.testing.assert_allclose(band.mu, mu, rtol=0, atol=1e-12)
        assert band.q_hat == pytest.approx(q, rel=1e-12, abs=1e-12)
        np.testing.assert_allclose(band.delta, delta, rtol=1e-12, atol=1e-12)


def test_finite_sample_quantile_is_the_rank_statistic() -> None:
    rng = np.random.default_rng(1)
    for _ in range(100):
        n = int(rng.integers(1, 300))
        alpha = float(rng.choice([0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.45, 0.5, 0.9]))
        r = rng.normal(size=n)
        q = conformal_quantile(r, alpha)
        # Independent reference: the inverted-CDF (1-α) quantile of the scores plus one +inf.
        ref = float(np.quantile(np.append(r, np.inf), 1 - alpha, method="inverted_cdf"))
        if (n + 1) * alpha != round((n + 1) * alpha):  # away from the float-rounding pitfall
            assert q == ref
    # The pitfall of specs/baselines.md §1.4: exact rank 55 here, float arithmetic says 56.
    assert int(np.ceil(100 * (1 - 0.45))) == 56
    assert finite_sample_rank(99, 0.45) == 55
    assert conformal_quantile(np.arange(1.0, 100.0), 0.45) == 55.0
    assert finite_sample_rank(9, 0.1) == 9 and conformal_quantile(np.arange(9.0), 0.1) == 8.0


@pytest.mark.parametrize("alpha", [0.05, 0.1, 0.2])
def test_monte_carlo_false_alarm_rate_of_finite_sample_band(alpha: float) -> None:
    """Exchangeable success trajectories: a fresh success crosses the band with probability ≈ α, at most α."""
    rng = np.random.default_rng(int(alpha * 1000))
    reps, n_calib, n_test, length = 150, 120, 400, 15

    def trajectories(n: int) -> np.ndarray:
        # AR(1) paths with a per-trajectory scale: heavy enough tails that μ + q̂σ is not trivially loose.
        eps = rng.normal(size=(n, length)) * rng.gamma(3.0, 1 / 3.0, size=(n, 1))
        out = np.empty_like(eps)
        out[:, 0] = eps[:, 0]
        for t in range(1, length):
            out[:, t] = 0.7 * out[:, t - 1] + eps[:, t]
        return out + np.linspace(0.0, 1.0, length)

    rates = []
    for rep in range(reps):
        band = fit_band(trajectories(n_calib), alpha, seed=rep)
        fresh = trajectories(n_test)
        rates.append(np.mean((fresh >= band.delta[None]).any(axis=1)))
    rate = float(np.mean(rates))
    assert alpha - 0.05 <= rate <= alpha + 0.02, rate
    # Set B has 84 scores here, so the guarantee reads α − 1/85 ≤ E[rate] ≤ α; leave Monte-Carlo slack.
    assert rate <= alpha + 0.01


def test_fit_bands_share_the_split() -> None:
    rng = np.random.default_rng(2)
    succ = [rng.normal(size=10) for _ in range(30)]
    bands = fit_bands(succ, [0.1, 0.3], seed=5)
    singles = [fit_band(succ, a, seed=5) for a in (0.1, 0.3)]
    for b, s in zip(bands, singles):
        np.testing.assert_array_equal(b.delta, s.delta)
    np.testing.assert_array_equal(bands[0].mu, bands[1].mu)  # same set A
    # Tfunc's σ depends on α (which trajectories of A are kept), so q̂ itself need not be monotone in α.
    assert not np.array_equal(bands[0].sigma, bands[1].sigma)


def test_band_json_round_trip(tmp_path) -> None:
    for alpha in (0.5, 0.1):  # 0.1 has an infinite band
        band = fit_band(FIXTURE, alpha, **KW)
        path = tmp_path / f"band{alpha}.json"
        text = band.to_json(path)
        assert "Infinity" not in text  # strict JSON
        for back in (Band.from_json(text), Band.from_json(path)):
            assert back.alpha == band.alpha and back.q_hat == band.q_hat and back.quantile == band.quantile
            np.testing.assert_array_equal(back.delta, band.delta)
            np.testing.assert_array_equal(back.mu, band.mu)
            np.testing.assert_array_equal(back.sigma, band.sigma)
            assert (back.n_calib, back.n_mean, back.n_score, back.seed) == (9, 3, 6, 0)
    with pytest.raises(DataError, match="missing key 'delta'"):
        Band.from_dict({"alpha": 0.1, "mu": [1], "sigma": [1], "q_hat": 1})


@pytest.mark.parametrize("alpha", [0.0, 1.0, -0.1, 1.5, float("nan"), "x"])
def test_alpha_outside_unit_interval(alpha) -> None:
    with pytest.raises(ConfigError, match=r"between 0 and 1|in \(0, 1\)"):
        fit_band(FIXTURE, alpha)
    with pytest.raises(ConfigError):
        conformal_quantile(np.arange(3.0), alpha)


def test_bad_calibration_sets() -> None:
    with pytest.raises(DataError, match="empty"):
        fit_band([], 0.1)
    with pytest.raises(DataError, match="no episodes"):
        successes_only([], [])
    with pytest.raises(DataError, match=r"found none among 3 episodes, all failures \(episodes \['a', 'b', 'c'\]\)"):
        successes_only([[0.1], [0.2], [0.3]], [1, 1, 1], episode_ids=["a", "b", "c"])
    kept = successes_only([[0.1], [0.2], [0.3]], [1, 0, 0])
    assert [k.tolist() for k in kept] == [[0.2], [0.3]]
    with pytest.raises(DataError, match="trajectory 1 has a non-finite score nan at step 2"):
        fit_band([[0.1, 0.2], [0.1, 0.2, np.nan]], 0.1)
    with pytest.raises(DataError, match="trajectory 0 must be a non-empty 1-D array"):
        fit_band([[]], 0.1)
    with pytest.raises(DataError, match="at least 2 trajectories in the mean part"):
        fit_band([[0.1], [0.2]], 0.5, modulation="std")  # A can take 1 of 2 (B must keep one)
    with pytest.raises(ConfigError, match="quantile: expected one of"):
        fit_band(FIXTURE, 0.1, quantile="nearest")
    with pytest.raises(ConfigError, match="split_fraction"):
        fit_band(FIXTURE, 0.1, split_fraction=1.0)
