"""Reference probes on per-call features: what a linear read-out of the features already holds.

All functions are pure (numpy, float64). Episodes are lists of per-call feature arrays (T_i, D); labels
are 1 = failure, 0 = success. A probe returns, per test episode, a score curve (T_i,) so the rollout score
and ROC-AUC are computed exactly as for the detector heads (max over the rollout).

Probes, and whether they could run online (alarm at call t from calls 0..t only):

| probe | reads | online |
|---|---|---|
| ``fraction`` (25 / 50 / 100 %) | one call at round(f·(T−1)) | no: locating it needs T, known at the end |
| ``per_call_max`` | every call, one shared model, max_t s_t | yes (causal: s_t reads call t only) |
| ``per_call_std_max`` | as above, s_t standardised per call | yes (μ_t, σ_t from calibration successes) |
| ``length`` | the number of calls T only | no: T is known at the end |

The logistic regression is our own Newton solver of sklearn's objective (tested against
``sklearn.linear_model.LogisticRegression``): minimise Σ_i w_i·log(1 + exp(−ỹ_i(x_i·β + b))) + ‖β‖²/(2C),
intercept b not penalised. Features are standardised with the training rows' mean and std first, so C
means the same for every feature kind (z_h varies little around large offsets, pixels are in [0, 1]).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from foresight_pl.conformal.calibration import per_call_moments, standardise_curves
from foresight_pl.errors import ConfigError, DataError

ProbeKind = Literal["fraction", "per_call_max", "per_call_std_max", "length"]

#: Named probes of the benchmark: name -> (kind, fraction or None, looks at the end of the episode).
PROBES: dict[str, tuple[ProbeKind, float | None, bool]] = {
    "early-call probe (25 %)": ("fraction", 0.25, True),
    "mid-call probe (50 %)": ("fraction", 0.5, True),
    "last-call probe (100 %)": ("fraction", 1.0, True),
    "per-call probe, max": ("per_call_max", None, False),
    "per-call probe, standardised, max": ("per_call_std_max", None, False),
    # Not a feature probe: how much the episode length alone says (a fraction probe also "knows" T).
    "episode length only": ("length", None, True),
}


@dataclass(frozen=True)
class LogisticModel:
    """A fitted binary logistic regression on standardised features: p = σ(((x − mean) / scale)·coef + intercept)."""

    coef: np.ndarray  # (D,)
    intercept: float
    mean: np.ndarray  # (D,) training mean
    scale: np.ndarray  # (D,) training std (1 where a feature is constant)
    n_iter: int

    def decision_function(self, x: np.ndarray) -> np.ndarray:
        """Logits: (N, D) -> (N,)."""
        x = _as_matrix(x, "decision_function input")
        if x.shape[1] != self.coef.shape[0]:
            raise DataError(f"logistic probe: fitted on D={self.coef.shape[0]} features, found D={x.shape[1]}")
        return ((x - self.mean) / self.scale) @ self.coef + self.intercept

    def predict_proba(self, x: np.ndarray) -> np.ndarray:
        """Failure probability: (N, D) -> (N,)."""
        return _sigmoid(self.decision_function(x))


def _sigmoid(z: np.ndarray) -> np.ndarray:
    return np.exp(-np.logaddexp(0.0, -z))


def _as_matrix(x: Any, where: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] == 0 or a.shape[1] == 0:
        raise DataError(f"{where}: expected a non-empty (N, D) array, found shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise DataError(f"{where}: expected finite values, found NaN or inf")
    return a


def standardisation(x: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(Weighted) per-feature mean and std (ddof 0) of training rows; std 1 where constant: (N, D) -> (D,), (D,)."""
    x = _as_matrix(x, "standardisation input")
    w = np.ones(len(x)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    mean = w @ x
    std = np.sqrt(np.maximum(w @ (x - mean) ** 2, 0.0))
    # A constant feature carries nothing; scaling it by 1 keeps it at 0 instead of dividing by 0.
    std = np.where(std > 1e-12 * (1.0 + np.abs(mean)), std, 1.0)
    return mean, std


def class_balanced_weights(y: np.ndarray) -> np.ndarray:
    """sklearn's class_weight="balanced": w_i = N / (2·n_{y_i}): (N,) -> (N,)."""
    y = np.asarray(y)
    n, n_pos = len(y), int((y == 1).sum())
    n_neg = n - n_pos
    if n_pos == 0 or n_neg == 0:
        raise DataError(f"logistic probe: training labels need both classes, found {n_pos} failures, {n_neg} successes")
    return np.where(y == 1, n / (2.0 * n_pos), n / (2.0 * n_neg))


def fit_logistic(
    x: Any,
    y: Any,
    *,
    C: float = 1.0,
    sample_weight: Any = None,
    standardize: bool = True,
    max_iter: int = 100,
    tol: float = 1e-10,
) -> LogisticModel:
    """L2 logistic regression by damped Newton steps: x (N, D), y (N,) in {0, 1} -> LogisticModel.

    Objective (sklearn's, lbfgs solver): Σ w_i·softplus(−ỹ_i·z_i) + ‖β‖²/(2C), ỹ = 2y − 1, z = xβ + b.
    Strictly convex for C < ∞, so Newton with step halving converges to the unique optimum; the Hessian
    is (D+1)², fine for D up to a few thousand.
    """
    x = _as_matrix(x, "fit_logistic features")
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    if len(y) != len(x):
        raise DataError(f"fit_logistic: {len(x)} feature rows but {len(y)} labels")
    if not np.all((y == 0) | (y == 1)):
        raise DataError(f"fit_logistic: labels must be 0 or 1, found {sorted(set(y.tolist()))[:5]}")
    if not (C > 0 and math.isfinite(C)):
        raise ConfigError(f"fit_logistic: C (inverse L2 strength) must be a positive finite number, found {C}")
    w = np.ones(len(y)) if sample_weight is None else np.asarray(sample_weight, dtype=np.float64).reshape(-1)
    if len(w) != len(y) or np.any(w < 0) or not np.all(np.isfinite(w)):
        raise DataError(f"fit_logistic: sample_weight must be {len(y)} finite non-negative values")
    if standardize:
        mean, scale = standardisation(x)
    else:
        mean, scale = np.zeros(x.shape[1]), np.ones(x.shape[1])
    xs = np.hstack([(x - mean) / scale, np.ones((len(x), 1))])  # last column: intercept
    d = x.shape[1]
    reg = np.full(d + 1, 1.0 / C)
    reg[-1] = 0.0  # the intercept is not penalised
    ys = 2.0 * y - 1.0

    def objective(beta: np.ndarray) -> float:
        return float(w @ np.logaddexp(0.0, -ys * (xs @ beta)) + 0.5 * (reg * beta) @ beta)

    beta = np.zeros(d + 1)
    f = objective(beta)
    n_iter = 0
    while n_iter < max_iter:
        n_iter += 1
        z = xs @ beta
        p = _sigmoid(z)
        grad = xs.T @ (w * (p - y)) + reg * beta
        hess = (xs * (w * p * (1.0 - p))[:, None]).T @ xs + np.diag(reg)
        hess[-1, -1] += 1e-12 * max(1.0, w.sum())  # keeps separable data with an unpenalised intercept solvable
        step = np.linalg.solve(hess, grad)
        decrement = float(grad @ step)
        t = 1.0
        while True:  # backtracking: Newton steps can overshoot far from the optimum
            cand = beta - t * step
            f_new = objective(cand)
            if f_new <= f - 0.25 * t * decrement or t < 1e-10:
                break
            t *= 0.5
        beta, f = cand, f_new
        if decrement / 2.0 <= tol * max(1.0, abs(f)):
            break
    return LogisticModel(coef=beta[:-1], intercept=float(beta[-1]), mean=mean, scale=scale, n_iter=n_iter)


# -- selecting calls ---------------------------------------------------------------------------------


def _episodes(features: Sequence[Any], where: str) -> list[np.ndarray]:
    eps = [np.asarray(f, dtype=np.float64) for f in features]
    if not eps:
        raise DataError(f"{where}: expected at least one episode, found none")
    dims = {e.shape[1] if e.ndim == 2 else None for e in eps}
    if any(e.ndim != 2 or len(e) == 0 for e in eps) or len(dims) != 1:
        shapes = sorted({e.shape for e in eps}, key=str)[:4]
        raise DataError(f"{where}: expected non-empty (T_i, D) arrays of one width D, found shapes {shapes}")
    return eps


def call_at_fraction(num_calls: int, fraction: float) -> int:
    """The call index round(f·(T − 1)) (0 = first call, T − 1 = last): ints -> int."""
    if not 0.0 <= fraction <= 1.0:
        raise ConfigError(f"probe fraction must be in [0, 1], found {fraction}")
    if num_calls < 1:
        raise DataError(f"probe: an episode needs at least one call, found {num_calls}")
    return math.floor(fraction * (num_calls - 1) + 0.5)


def features_at_fraction(features: Sequence[Any], fraction: float) -> np.ndarray:
    """Each episode's feature at call round(f·(T_i − 1)): N × (T_i, D) -> (N, D)."""
    eps = _episodes(features, "features_at_fraction")
    return np.stack([e[call_at_fraction(len(e), fraction)] for e in eps])


def _labels(labels: Any, n: int, where: str) -> np.ndarray:
    y = np.asarray(labels, dtype=np.float64).reshape(-1)
    if len(y) != n:
        raise DataError(f"{where}: {n} episodes but {len(y)} labels")
    return y


# -- the probes ----------------------------------------------------------------------------------------


def fraction_probe(
    train: Sequence[Any], train_labels: Any, test: Sequence[Any], fraction: float, *, C: float = 1.0
) -> list[np.ndarray]:
    """Logistic regression on one call per episode at fraction f; test curves are constant at that probability.

    (N, T_i, D), (N,), (M, T_j, D) -> M × (T_j,). Not online: locating the call needs the episode length.
    The curve is constant so that its max is the probe's probability, and the rollout ROC-AUC is computed as
    for the heads.
    """
    x = features_at_fraction(train, fraction)
    y = _labels(train_labels, len(x), "fraction_probe")
    model = fit_logistic(x, y, C=C, sample_weight=class_balanced_weights(y))
    test_eps = _episodes(test, "fraction_probe test")
    p = model.predict_proba(np.stack([e[call_at_fraction(len(e), fraction)] for e in test_eps]))
    return [np.full(len(e), pi) for e, pi in zip(test_eps, p)]


def length_probe(train: Sequence[Any], train_labels: Any, test: Sequence[Any], *, C: float = 1.0) -> list[np.ndarray]:
    """Logistic regression on the episode length alone, features (T, T²); constant test curves: -> M × (T_j,).

    The reference for what a probe that locates its call by T can learn from T itself. T² lets it say "too
    short or too long" (failures that end early and time-outs), which T alone cannot.
    """

    def feats(eps: list[np.ndarray]) -> np.ndarray:
        return np.array([[len(e), len(e) ** 2] for e in eps], dtype=np.float64)

    x = feats(_episodes(train, "length_probe"))
    y = _labels(train_labels, len(x), "length_probe")
    model = fit_logistic(x, y, C=C, sample_weight=class_balanced_weights(y))
    test_eps = _episodes(test, "length_probe test")
    p = model.predict_proba(feats(test_eps))
    return [np.full(len(e), pi) for e, pi in zip(test_eps, p)]


def _per_call_model(train: Sequence[Any], train_labels: Any, C: float) -> LogisticModel:
    eps = _episodes(train, "per-call probe")
    y_ep = _labels(train_labels, len(eps), "per-call probe")
    x = np.concatenate(eps)
    y = np.concatenate([np.full(len(e), yi) for e, yi in zip(eps, y_ep)])
    # Every episode counts once whatever its length (weight 1/T_i), then classes are balanced over episodes,
    # as in the detector's loss.
    w_ep = class_balanced_weights(y_ep)
    w = np.concatenate([np.full(len(e), wi / len(e)) for e, wi in zip(eps, w_ep)])
    return fit_logistic(x, y, C=C, sample_weight=w * len(eps) / w.sum())


def per_call_probe(train: Sequence[Any], train_labels: Any, test: Sequence[Any], *, C: float = 1.0) -> list[np.ndarray]:
    """One logistic regression over every call, each call labelled with its episode: -> M × (T_j,) probabilities.

    Online: s_t reads call t only; the rollout score is max_t s_t.
    """
    model = _per_call_model(train, train_labels, C)
    return [model.predict_proba(e) for e in _episodes(test, "per_call_probe test")]


def per_call_standardised_probe(
    train: Sequence[Any],
    train_labels: Any,
    calib_successes: Sequence[Any],
    test: Sequence[Any],
    *,
    C: float = 1.0,
) -> list[np.ndarray]:
    """Per-call probe whose logit at call t is standardised by the calibration successes at t: -> M × (T_j,).

    Online: μ_t, σ_t come from held-out successes before deployment, s_t reads call t only.
    """
    model = _per_call_model(train, train_labels, C)
    calib = [model.decision_function(e) for e in _episodes(calib_successes, "per_call_standardised_probe calib")]
    mu, sigma = per_call_moments(calib)
    test_logits = [model.decision_function(e) for e in _episodes(test, "per_call_standardised_probe test")]
    return standardise_curves(test_logits, mu, sigma)


def run_probe(
    name: str,
    train: Sequence[Any],
    train_labels: Any,
    test: Sequence[Any],
    *,
    calib_successes: Sequence[Any] | None = None,
    C: float = 1.0,
) -> list[np.ndarray]:
    """Run a probe of :data:`PROBES` by name: -> M × (T_j,) score curves (rollout score = max)."""
    if name not in PROBES:
        raise ConfigError(f"unknown probe {name!r}; expected one of {list(PROBES)}")
    kind, fraction, _ = PROBES[name]
    if kind == "fraction":
        return fraction_probe(train, train_labels, test, float(fraction), C=C)
    if kind == "per_call_max":
        return per_call_probe(train, train_labels, test, C=C)
    if kind == "length":
        return length_probe(train, train_labels, test, C=C)
    if not calib_successes:
        raise DataError(f"probe {name!r} needs calibration successes, found none")
    return per_call_standardised_probe(train, train_labels, calib_successes, test, C=C)
