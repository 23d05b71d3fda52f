"""Per-call calibrated rollout scores: z_t = (s_t − μ_t) / σ_t with μ_t, σ_t of the calibration successes.

The rollout score max_t s_t compares calls whose success scores differ in level and spread (a head is often
unsure at the first calls of every rollout); standardising each call by the calibration successes at that call
makes "how unusual is this call for a success" comparable over t. The band is transformed the same way,
δ'_t = (δ_t − μ_t) / σ_t, so every alarm (s_t ≥ δ_t ⇔ z_t ≥ δ'_t, σ_t > 0) and every threshold metric is
unchanged; only the threshold-free ROC-AUC of max_t z_t differs. Online: μ_t, σ_t are fixed before deployment.
The per-call probe standardised by calibration successes (baselines.probes) uses the same two functions.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from foresight_pl.errors import DataError


def per_call_moments(curves: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """μ_t and σ_t (ddof 0) over the curves that reach call t: K × (T_k,) -> (T_max,), (T_max,).

    σ_t below 1e-8 is raised to 1e-8 (a single curve, or identical values) so standardising never divides by 0.
    """
    if not curves:
        raise DataError("per_call_moments: expected at least one calibration success, found none")
    longest = max(len(c) for c in curves)
    stacked = np.full((len(curves), longest), np.nan)
    for i, c in enumerate(curves):
        stacked[i, : len(c)] = c
    mu = np.nanmean(stacked, axis=0)
    sigma = np.maximum(np.nanstd(stacked, axis=0), 1e-8)
    return mu, sigma


def standardise_curves(curves: Sequence[np.ndarray], mu: np.ndarray, sigma: np.ndarray) -> list[np.ndarray]:
    """(s_t − μ_t) / σ_t, holding the last μ, σ beyond the calibrated horizon: M × (T_j,) -> M × (T_j,)."""
    out = []
    for c in curves:
        idx = np.minimum(np.arange(len(c)), len(mu) - 1)
        out.append((np.asarray(c, dtype=np.float64) - mu[idx]) / sigma[idx])
    return out


def calibrate_curves(
    success_scores: Sequence[np.ndarray], curves: Sequence[np.ndarray], bands: Sequence[np.ndarray]
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Standardise score curves and bands by the successes' per-call moments: -> (M × (T_j,), K × (L_k,)).

    success_scores: calibration successes' curves (T_i,); μ_t, σ_t (ddof 0, σ ≥ 1e-8) over those reaching t,
    held at their last value beyond the longest. +inf band values stay +inf.
    """
    mu, sigma = per_call_moments([np.asarray(s, dtype=np.float64) for s in success_scores])
    z = standardise_curves(curves, mu, sigma)
    out_bands = []
    for delta in bands:
        d = np.asarray(delta, dtype=np.float64)
        finite = standardise_curves([np.where(np.isinf(d), 0.0, d)], mu, sigma)[0]
        out_bands.append(np.where(np.isinf(d), d, finite))
    return z, out_bands
