"""Reference probes: our Newton logistic regression against sklearn, call selection, per-call probes, pixels."""

from __future__ import annotations

import numpy as np
import pytest

from foresight_pl.baselines import probes
from foresight_pl.conformal.calibration import per_call_moments, standardise_curves
from foresight_pl.errors import ConfigError, DataError
from foresight_pl.features.pixels import pooled_pixels

sk_lm = pytest.importorskip("sklearn.linear_model")
sk_pre = pytest.importorskip("sklearn.preprocessing")


def _data(n=120, d=12, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, d)) * rng.uniform(0.001, 3.0, size=d) + rng.normal(size=d)
    logit = x[:, :3] @ np.array([1.5, -2.0, 0.7]) / x[:, :3].std(0).mean()
    y = (rng.uniform(size=n) < 1 / (1 + np.exp(-logit))).astype(int)
    return x, y


@pytest.mark.parametrize("C", [0.05, 1.0, 20.0])
def test_logistic_equals_sklearn_on_standardised_features(C):
    x, y = _data()
    w = probes.class_balanced_weights(y)
    ours = probes.fit_logistic(x, y, C=C, sample_weight=w)
    xs = sk_pre.StandardScaler().fit(x).transform(x)
    ref = sk_lm.LogisticRegression(C=C, class_weight="balanced", tol=1e-12, max_iter=10_000).fit(xs, y)
    np.testing.assert_allclose(ours.coef, ref.coef_[0], rtol=1e-4, atol=1e-5)
    assert ours.intercept == pytest.approx(ref.intercept_[0], rel=1e-4, abs=1e-5)
    np.testing.assert_allclose(ours.predict_proba(x), ref.predict_proba(xs)[:, 1], atol=1e-6)


def test_logistic_without_standardisation_and_with_sample_weights():
    x, y = _data(seed=1)
    sw = np.random.default_rng(3).uniform(0.1, 2.0, size=len(y))
    ours = probes.fit_logistic(x, y, C=0.3, sample_weight=sw, standardize=False)
    ref = sk_lm.LogisticRegression(C=0.3, tol=1e-12, max_iter=10_000).fit(x, y, sample_weight=sw)
    np.testing.assert_allclose(ours.decision_function(x), ref.decision_function(x), rtol=1e-4, atol=1e-4)


def test_standardisation_statistics_are_the_training_rows():
    x, _ = _data()
    mean, std = probes.standardisation(x)
    np.testing.assert_allclose(mean, x.mean(0))
    np.testing.assert_allclose(std, x.std(0))
    x[:, 4] = 7.0  # a constant feature scales by 1, not by 0
    assert probes.standardisation(x)[1][4] == 1.0


def test_call_at_fraction_and_features_at_fraction():
    assert [probes.call_at_fraction(50, f) for f in (0.0, 0.25, 0.5, 1.0)] == [0, 12, 25, 49]
    assert probes.call_at_fraction(1, 0.5) == 0
    eps = [np.arange(5 * 2).reshape(5, 2), np.arange(3 * 2).reshape(3, 2) + 100]
    np.testing.assert_array_equal(probes.features_at_fraction(eps, 1.0), [[8, 9], [104, 105]])
    np.testing.assert_array_equal(probes.features_at_fraction(eps, 0.5), [[4, 5], [102, 103]])
    with pytest.raises(ConfigError, match="fraction"):
        probes.call_at_fraction(5, 1.5)


def _episodes(n=60, t=10, d=4, seed=0):
    """Failures carry a signal in dim 0 from the middle on; successes are noise."""
    rng = np.random.default_rng(seed)
    y = np.arange(n) % 2
    eps = []
    for yi in y:
        e = rng.normal(size=(t, d))
        if yi:
            e[t // 2 :, 0] += 3.0
        eps.append(e)
    return eps, y


def test_fraction_probe_finds_the_signal_only_where_it_is():
    from foresight_pl.evaluation.metrics import rollout_roc_auc

    tr, ytr = _episodes(seed=0)
    te, yte = _episodes(seed=1)
    late = probes.fraction_probe(tr, ytr, te, 1.0)
    early = probes.fraction_probe(tr, ytr, te, 0.0)
    assert all(np.ptp(c) == 0 and len(c) == 10 for c in late)  # constant curves, one probability each
    assert rollout_roc_auc(late, yte) > 0.95
    assert rollout_roc_auc(early, yte) < 0.75


def test_per_call_probe_equals_a_weighted_sklearn_fit_on_all_calls():
    tr, ytr = _episodes(seed=2, t=8)
    tr[0] = tr[0][:5]  # uneven lengths: every episode still counts once
    te, _ = _episodes(seed=3, n=6)
    curves = probes.per_call_probe(tr, ytr, te, C=0.5)
    x = np.concatenate(tr)
    y = np.concatenate([np.full(len(e), yi) for e, yi in zip(tr, ytr)])
    w_ep = np.where(ytr == 1, len(ytr) / (2 * ytr.sum()), len(ytr) / (2 * (1 - ytr).sum()))
    w = np.concatenate([np.full(len(e), wi / len(e)) for e, wi in zip(tr, w_ep)])
    w = w * len(tr) / w.sum()
    scaler = sk_pre.StandardScaler().fit(x)
    ref = sk_lm.LogisticRegression(C=0.5, tol=1e-12, max_iter=10_000).fit(scaler.transform(x), y, sample_weight=w)
    for c, e in zip(curves, te):
        np.testing.assert_allclose(c, ref.predict_proba(scaler.transform(e))[:, 1], atol=1e-6)


def test_per_call_standardisation_by_calibration_successes():
    curves = [np.array([1.0, 2.0, 3.0]), np.array([3.0, 4.0])]
    mu, sigma = per_call_moments(curves)
    np.testing.assert_allclose(mu, [2.0, 3.0, 3.0])
    np.testing.assert_allclose(sigma, [1.0, 1.0, 1e-8])
    out = standardise_curves([np.array([2.0, 5.0, 3.0, 3.5])], mu[:2], sigma[:2])[0]
    np.testing.assert_allclose(out, [0.0, 2.0, 0.0, 0.5])  # beyond the horizon: the last μ, σ
    tr, ytr = _episodes(seed=4)
    te, yte = _episodes(seed=5)
    calib = [e for e, yi in zip(*_episodes(seed=6)) if yi == 0]
    z = probes.run_probe("per-call probe, standardised, max", tr, ytr, te, calib_successes=calib)
    assert np.mean([c.max() for c, yi in zip(z, yte) if yi == 0]) < np.mean([c.max() for c, yi in zip(z, yte) if yi])
    with pytest.raises(DataError, match="calibration successes"):
        probes.run_probe("per-call probe, standardised, max", tr, ytr, te)


def test_probe_table_marks_which_probes_look_at_the_end():
    assert {n: end for n, (_, _, end) in probes.PROBES.items()} == {
        "early-call probe (25 %)": True,
        "mid-call probe (50 %)": True,
        "last-call probe (100 %)": True,
        "per-call probe, max": False,
        "per-call probe, standardised, max": False,
        "episode length only": True,
    }


def test_pooled_pixels_are_block_means():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(2, 32, 64, 3), dtype=np.uint8)
    out = pooled_pixels(frames, size=16)
    assert out.shape == (2, 16 * 16 * 3)
    ref = frames.astype(np.float64).reshape(2, 16, 2, 16, 4, 3).mean(axis=(2, 4)) / 255.0
    np.testing.assert_allclose(out, ref.reshape(2, -1), atol=1e-6)
    gray = pooled_pixels(frames, size=16, gray=True)
    np.testing.assert_allclose(gray, (ref @ np.array([0.299, 0.587, 0.114])).reshape(2, -1), atol=1e-6)
    with pytest.raises(DataError, match=r"\(T, H, W, 3\)"):
        pooled_pixels(frames[..., 0])


def test_bad_inputs_raise_named_errors():
    x, y = _data()
    with pytest.raises(DataError, match="both classes"):
        probes.class_balanced_weights(np.zeros(5))
    with pytest.raises(ConfigError, match="C"):
        probes.fit_logistic(x, y, C=0.0)
    with pytest.raises(DataError, match="finite"):
        probes.fit_logistic(np.full((3, 2), np.nan), [0, 1, 0])
    with pytest.raises(DataError, match="D=12"):
        probes.fit_logistic(x, y).decision_function(x[:, :3])


def test_length_probe_reads_the_length_only():
    from foresight_pl.evaluation.metrics import rollout_roc_auc

    rng = np.random.default_rng(0)
    lengths = [int(n) for n in rng.integers(5, 40, size=60)]
    labels = np.array([int(n < 12 or n > 30) for n in lengths])  # too short or too long: failures
    eps = [rng.normal(size=(n, 3)) for n in lengths]
    curves = probes.run_probe("episode length only", eps[:40], labels[:40], eps[40:])
    assert rollout_roc_auc(curves, labels[40:]) == 1.0
    assert all(np.ptp(c) == 0 for c in curves)
