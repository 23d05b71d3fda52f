"""The functional conformal band δ_t = μ_t + q̂·σ_t (specs/baselines.md §1), as pure numpy functions.

Everything here works on numpy float64 arrays (torch tensors are accepted and converted): score
trajectories are 1-D arrays s(t), t = 0..T-1, one per calibration success; higher means more likely
to fail. The steps of :func:`fit_band`:

1. pad every trajectory with its own last value to the calibrated horizon L (the longest one);
2. split the successes into set A (``split_fraction``, default 30 %) and set B (the rest), shuffled
   with ``seed`` (or in the given order, as FAIL-Detect does, with ``shuffle=False``);
3. μ_t = mean over A; σ_t = the "Tfunc" modulation over A (or the ddof=1 std over A);
4. r_j = max_t (s_j(t) − μ_t) / σ_t over B (signed sup, upper band only);
5. q̂ = the (1 − α) quantile of r: ``finite_sample`` (the ⌈(n+1)(1−α)⌉-th smallest, which carries the
   guarantee P(a fresh success ever crosses the band) ≤ α) or ``linear`` (np.quantile, the reference
   code of FAIL-Detect and SAFE);
6. δ_t = μ_t + q̂·σ_t for t < L, held at δ_{L-1} beyond the calibrated horizon.

``scheme="jackknife"`` replaces steps 2–4 for small calibration sets (docs/conformal.md): every success
gives a score, r_i = max_t (s_i(t) − μ_t^(−i)) / σ_t^(−i) with μ, σ from the *other* successes, and μ_t, σ_t
of the band come from all of them, so no success is spent on only one of the two jobs. A fresh success
compared with μ, σ of all n is scored like each r_i (against stats of successes other than itself; the
r_i use n − 1 of them, which makes them slightly larger), so the false-alarm rate stays at about α
(measured in tests/test_conformal_jackknife.py); unlike the split it is not a finite-sample guarantee.

An alarm is the first t with s(t) ≥ δ_t (inclusive, as both references), and it latches.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, Literal

import numpy as np

from foresight_pl.conformal.alphas import check_alpha, check_alphas
from foresight_pl.errors import ConfigError, DataError

QuantileMode = Literal["finite_sample", "linear"]
Modulation = Literal["tfunc", "std"]
Scheme = Literal["split", "jackknife"]
Overflow = Literal["inf", "error"]
QUANTILE_MODES: tuple[str, ...] = ("finite_sample", "linear")
MODULATIONS: tuple[str, ...] = ("tfunc", "std")
#: split: sets A and B (the paper, finite-sample guarantee); jackknife: every success in both, leave-one-out.
SCHEMES: tuple[str, ...] = ("split", "jackknife")
#: Added to σ_t so that a step where every trajectory of A agrees does not divide by zero (as the reference).
SIGMA_EPS = 1e-8


# -- argument checks ---------------------------------------------------------------------------------


def _check_choice(value: str, choices: Sequence[str], what: str) -> str:
    if value not in choices:
        raise ConfigError(f"{what}: expected one of {list(choices)}, found {value!r}")
    return value


def as_trajectories(scores: Any, where: str = "calibration scores") -> list[np.ndarray]:
    """Score trajectories as a list of non-empty, finite 1-D float64 arrays (a 2-D array is one per row)."""
    if hasattr(scores, "detach"):  # a torch tensor
        scores = scores.detach().cpu().numpy()
    if isinstance(scores, np.ndarray):
        if scores.ndim != 2:
            raise DataError(f"{where}: expected a 2-D array (N, T) or a list of 1-D arrays, found shape {scores.shape}")
        seqs = list(scores)
    else:
        seqs = list(scores)
    out = []
    for i, s in enumerate(seqs):
        if hasattr(s, "detach"):
            s = s.detach().cpu().numpy()
        arr = np.asarray(s, dtype=np.float64)
        if arr.ndim != 1 or arr.size == 0:
            raise DataError(f"{where}: trajectory {i} must be a non-empty 1-D array (T,), found shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            bad = int(np.flatnonzero(~np.isfinite(arr))[0])
            raise DataError(f"{where}: trajectory {i} has a non-finite score {float(arr[bad])} at step {bad}")
        out.append(arr)
    return out


def successes_only(
    scores: Sequence[Any], labels: Sequence[int], where: str = "calibration split", episode_ids: Sequence[str] = ()
) -> list[np.ndarray]:
    """The trajectories whose label is 0 (success); DataError if the set is empty or has no success."""
    seqs = as_trajectories(scores, where)
    labels = [int(v) for v in labels]
    if len(labels) != len(seqs):
        raise DataError(f"{where}: {len(seqs)} score trajectories but {len(labels)} labels")
    if not seqs:
        raise DataError(f"{where}: no episodes to calibrate the band on (the split is empty)")
    bad = sorted({v for v in labels if v not in (0, 1)})
    if bad:
        raise DataError(f"{where}: labels must be 0 (success) or 1 (failure), found {bad}")
    kept = [s for s, y in zip(seqs, labels) if y == 0]
    if not kept:
        ids = f" (episodes {list(episode_ids)[:5]}{'…' if len(episode_ids) > 5 else ''})" if episode_ids else ""
        raise DataError(
            f"{where}: the band is calibrated on successful episodes (label 0), found none among "
            f"{len(seqs)} episodes, all failures{ids}"
        )
    return kept


# -- the pieces of the band --------------------------------------------------------------------------


def pad_last_value(scores: Sequence[Any], length: int | None = None) -> np.ndarray:
    """Right-pad each trajectory with its own last value: N sequences (T_i,) -> (N, L), L = length or max T_i."""
    seqs = as_trajectories(scores)
    if not seqs:
        raise DataError("pad_last_value: expected at least one trajectory, found none")
    longest = max(len(s) for s in seqs)
    if length is None:
        length = longest
    elif length < longest:
        raise ConfigError(f"pad_last_value: horizon {length} is shorter than the longest trajectory ({longest} steps)")
    out = np.empty((len(seqs), length), dtype=np.float64)
    for i, s in enumerate(seqs):
        out[i, : len(s)] = s
        out[i, len(s) :] = s[-1]
    return out


def split_calibration(
    n: int, *, split_fraction: float = 0.3, seed: int | None = 0, shuffle: bool = True, min_first: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Indices of set A (mean/modulation) and set B (scores) among n successes: -> (n1,), (n2,).

    n1 = int(split_fraction · n) as in the reference, but at least ``min_first`` (1; the std modulation asks
    for 2, the fewest a sample std needs) and at most n − 1 so neither set is empty; with a single success
    both sets are that one trajectory (as SAFE does).
    """
    if not 0.0 < float(split_fraction) < 1.0:
        raise ConfigError(f"split_fraction: expected a fraction strictly between 0 and 1, found {split_fraction!r}")
    if n < 1:
        raise DataError("split_calibration: no calibration successes to split")
    if n == 1:
        return np.array([0]), np.array([0])
    order = np.random.default_rng(seed).permutation(n) if shuffle else np.arange(n)
    n1 = min(max(min_first, int(split_fraction * n)), n - 1)
    return np.sort(order[:n1]), np.sort(order[n1:])


def mean_function(scores_a: np.ndarray) -> np.ndarray:
    """Pointwise mean μ_t over set A: (n1, T) -> (T,)."""
    return np.asarray(scores_a, dtype=np.float64).mean(axis=0)


def tfunc_modulation(scores_a: np.ndarray, mu: np.ndarray, alpha: float) -> np.ndarray:
    """Tfunc σ_t: pointwise max |s_i − μ| over the trajectories of A whose sup deviation is within rank k1.

    (n1, T), (T,) -> (T,). k1 = ceil((n1+1)(1−α)) with the reference's float expression; if k1 > n1
    every trajectory of A is kept.
    """
    dev = np.abs(np.asarray(scores_a, dtype=np.float64) - mu[None, :])  # R_i(t)
    sup = dev.max(axis=1)  # D_i
    n1 = len(sup)
    k1 = int(np.ceil((n1 + 1) * (1 - alpha)))
    keep = np.ones(n1, dtype=bool) if k1 > n1 else sup <= np.sort(sup)[k1 - 1]
    return dev[keep].max(axis=0) + SIGMA_EPS


def std_modulation(scores_a: np.ndarray) -> np.ndarray:
    """Pointwise sample std (ddof=1) over set A, + 1e-8: (n1, T) -> (T,); needs n1 ≥ 2."""
    a = np.asarray(scores_a, dtype=np.float64)
    if a.shape[0] < 2:
        raise DataError(
            f"modulation 'std' needs at least 2 trajectories in the mean part (set A), found {a.shape[0]}; "
            "use modulation 'tfunc' or more calibration successes"
        )
    return a.std(axis=0, ddof=1) + SIGMA_EPS


def nonconformity_scores(scores_b: np.ndarray, mu: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Signed sup-normalised scores r_j = max_t (s_j(t) − μ_t)/σ_t: (n2, T), (T,), (T,) -> (n2,)."""
    return ((np.asarray(scores_b, dtype=np.float64) - mu[None, :]) / sigma[None, :]).max(axis=1)


def finite_sample_rank(n: int, alpha: float) -> int:
    """k = ⌈(n+1)(1−α)⌉ computed exactly (α read as the decimal it was written as), not in float.

    In float arithmetic (n+1)(1−α) lands just above an integer for some pairs (α = 0.45, n = 99 gives
    56 instead of 55; specs/baselines.md §1.4), which would make the band needlessly conservative.
    """
    exact = Fraction(str(float(alpha)))
    return math.ceil((n + 1) * (1 - exact))


def conformal_quantile(
    r: np.ndarray, alpha: float, mode: QuantileMode = "finite_sample", overflow: Overflow = "inf"
) -> float:
    """The (1 − α) quantile q̂ of nonconformity scores: (n,) -> float.

    ``finite_sample``: the k-th smallest, k = ⌈(n+1)(1−α)⌉. When k > n (α < 1/(n+1): too few scores
    for the requested level) no finite threshold carries the guarantee; ``overflow="inf"`` returns
    +inf (the band never alarms), ``overflow="error"`` raises a ConfigError.
    ``linear``: np.quantile(r, 1 − α) with linear interpolation (the reference code), always finite.
    """
    alpha = check_alpha(alpha)
    _check_choice(mode, QUANTILE_MODES, "quantile")
    _check_choice(overflow, ("inf", "error"), "overflow")
    r = np.asarray(r, dtype=np.float64)
    if r.ndim != 1 or r.size == 0:
        raise DataError(f"conformal_quantile: expected a non-empty 1-D array of scores, found shape {r.shape}")
    if mode == "linear":
        return float(np.quantile(r, 1 - alpha))
    n = r.size
    k = finite_sample_rank(n, alpha)
    if k > n:
        if overflow == "error":
            raise ConfigError(
                f"finite-sample quantile at alpha={alpha} needs rank ceil((n+1)(1-alpha))={k} of n={n} "
                f"calibration scores; use alpha >= 1/(n+1) = {1 / (n + 1):.4f} or more calibration successes"
            )
        return math.inf
    return float(np.sort(r)[max(k, 1) - 1])


# -- the band ----------------------------------------------------------------------------------------


def _enc(x: float) -> float | str:
    # JSON has no inf/nan; write them as strings so strict readers (jq, JS) still parse the file.
    return x if math.isfinite(x) else str(x)


def _dec(x: float | str) -> float:
    return float(x)


@dataclass
class Band:
    """A fitted one-sided functional band: mu, sigma, delta are (L,) over the calibrated horizon L.

    Beyond L the band holds delta[-1] (:meth:`threshold`). ``q_hat`` is +inf when the finite-sample
    rank exceeded the number of scores (see :func:`conformal_quantile`); then delta is +inf too.
    """

    alpha: float
    mu: np.ndarray
    sigma: np.ndarray
    q_hat: float
    delta: np.ndarray
    quantile: str = "finite_sample"
    modulation: str = "tfunc"
    n_calib: int = 0
    n_mean: int = 0
    n_score: int = 0
    split_fraction: float = 0.3
    seed: int | None = 0
    shuffle: bool = True
    scheme: str = "split"
    extra: dict = field(default_factory=dict)

    @property
    def horizon(self) -> int:
        """Number of calibrated steps L."""
        return len(self.delta)

    @property
    def is_finite(self) -> bool:
        """False when q̂ = +inf (too few calibration successes for this α): the band never alarms."""
        return math.isfinite(self.q_hat)

    def threshold(self, length: int) -> np.ndarray:
        """δ_t for t = 0..length-1, held at its last value beyond the calibrated horizon: -> (length,)."""
        return band_at(self.delta, length)

    def first_alarm(self, scores: Any, limit: int | None = None) -> int | None:
        """First call t (< limit, if given) with s(t) ≥ δ_t, or None: (T,) -> int | None."""
        return first_alarm(scores, self.delta, limit=limit)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (non-finite floats become the strings 'inf' / 'nan')."""
        return {
            "alpha": self.alpha,
            "quantile": self.quantile,
            "modulation": self.modulation,
            "q_hat": _enc(self.q_hat),
            "n_calib": self.n_calib,
            "n_mean": self.n_mean,
            "n_score": self.n_score,
            "split_fraction": self.split_fraction,
            "seed": self.seed,
            "shuffle": self.shuffle,
            "scheme": self.scheme,
            "horizon": self.horizon,
            "mu": [float(v) for v in self.mu],
            "sigma": [float(v) for v in self.sigma],
            "delta": [_enc(float(v)) for v in self.delta],
            "extra": self.extra,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Band:
        """Inverse of :meth:`to_dict`; DataError on missing keys or inconsistent lengths."""
        try:
            band = cls(
                alpha=float(d["alpha"]),
                mu=np.asarray(d["mu"], dtype=np.float64),
                sigma=np.asarray(d["sigma"], dtype=np.float64),
                q_hat=_dec(d["q_hat"]),
                delta=np.asarray([_dec(v) for v in d["delta"]], dtype=np.float64),
                quantile=d.get("quantile", "finite_sample"),
                modulation=d.get("modulation", "tfunc"),
                n_calib=int(d.get("n_calib", 0)),
                n_mean=int(d.get("n_mean", 0)),
                n_score=int(d.get("n_score", 0)),
                split_fraction=float(d.get("split_fraction", 0.3)),
                seed=d.get("seed"),
                shuffle=bool(d.get("shuffle", True)),
                scheme=str(d.get("scheme", "split")),
                extra=dict(d.get("extra", {})),
            )
        except KeyError as err:
            raise DataError(f"band record is missing key {err}") from err
        if not (len(band.mu) == len(band.sigma) == len(band.delta) > 0):
            raise DataError(
                f"band record: mu, sigma and delta must have one equal, non-zero length, found "
                f"{len(band.mu)}, {len(band.sigma)}, {len(band.delta)}"
            )
        return band

    @classmethod
    def from_delta(cls, alpha: float, delta: Any, extra: dict | None = None) -> Band:
        """A band known only by its thresholds δ (L,) (as `scores.jsonl` stores it): μ = δ, σ = 0.

        q̂ is +inf when δ is (the band of an α with too few calibration successes), else 0, so
        δ = μ + q̂·σ still holds wherever it is finite.
        """
        delta = np.asarray(delta, dtype=np.float64)
        q_hat = math.inf if delta.size and np.all(np.isposinf(delta)) else 0.0
        return cls(
            alpha=float(alpha),
            mu=delta.copy(),
            sigma=np.zeros_like(delta),
            q_hat=q_hat,
            delta=delta,
            extra=dict(extra or {}),
        )

    def to_json(self, path: str | Path | None = None) -> str:
        """The band as a JSON string, also written to `path` if given."""
        text = json.dumps(self.to_dict(), allow_nan=False)
        if path is not None:
            Path(path).write_text(text)
        return text

    @classmethod
    def from_json(cls, text_or_path: str | Path) -> Band:
        """Read a band from a JSON string or a file path."""
        text = str(text_or_path)
        if not text.lstrip().startswith("{"):
            text = Path(text_or_path).read_text()
        return cls.from_dict(json.loads(text))


def fit_band(
    success_scores: Any,
    alpha: float,
    *,
    quantile: QuantileMode = "finite_sample",
    modulation: Modulation = "tfunc",
    split_fraction: float = 0.3,
    seed: int | None = 0,
    shuffle: bool = True,
    horizon: int | None = None,
    overflow: Overflow = "inf",
    scheme: Scheme = "split",
) -> Band:
    """Fit δ_t on calibration successes: N trajectories (T_i,) (or an (N, T) array) -> Band over L = max T_i.

    ``horizon`` pads the calibration trajectories further (SAFE pads to the longest of calibration and
    test); it may not be shorter than the longest trajectory.
    """
    return fit_bands(
        success_scores,
        [alpha],
        quantile=quantile,
        modulation=modulation,
        split_fraction=split_fraction,
        seed=seed,
        shuffle=shuffle,
        horizon=horizon,
        overflow=overflow,
        scheme=scheme,
    )[0]


def fit_bands(
    success_scores: Any,
    alphas: Sequence[float],
    *,
    quantile: QuantileMode = "finite_sample",
    modulation: Modulation = "tfunc",
    split_fraction: float = 0.3,
    seed: int | None = 0,
    shuffle: bool = True,
    horizon: int | None = None,
    overflow: Overflow = "inf",
    scheme: Scheme = "split",
) -> list[Band]:
    """One band per α, all from the same A/B split of the same successes (see :func:`fit_band`)."""
    alphas = list(check_alphas(alphas, "alphas"))
    _check_choice(quantile, QUANTILE_MODES, "quantile")
    _check_choice(modulation, MODULATIONS, "modulation")
    _check_choice(scheme, SCHEMES, "scheme")
    seqs = as_trajectories(success_scores)
    if not seqs:
        raise DataError("calibration successes: no trajectories to fit the band on (the set is empty)")
    padded = pad_last_value(seqs, horizon)
    if scheme == "jackknife":
        return _jackknife_bands(padded, alphas, quantile, modulation, overflow, [len(x) for x in seqs])
    # std needs two trajectories in A: with few successes (n = 3, f = 0.5 gives n1 = 1) A takes a second one.
    min_first = 2 if modulation == "std" else 1
    idx_a, idx_b = split_calibration(
        len(seqs), split_fraction=split_fraction, seed=seed, shuffle=shuffle, min_first=min_first
    )
    set_a, set_b = padded[idx_a], padded[idx_b]
    mu = mean_function(set_a)
    bands = []
    for alpha in alphas:
        sigma = tfunc_modulation(set_a, mu, alpha) if modulation == "tfunc" else std_modulation(set_a)
        r = nonconformity_scores(set_b, mu, sigma)
        q_hat = conformal_quantile(r, alpha, quantile, overflow)
        delta = mu + q_hat * sigma if math.isfinite(q_hat) else np.full_like(mu, math.inf)
        bands.append(
            Band(
                alpha=alpha,
                mu=mu,
                sigma=sigma,
                q_hat=q_hat,
                delta=delta,
                quantile=quantile,
                modulation=modulation,
                n_calib=len(seqs),
                n_mean=len(idx_a),
                n_score=len(idx_b),
                split_fraction=float(split_fraction),
                seed=seed,
                shuffle=shuffle,
                extra={"calib_lengths": {"min": min(map(len, seqs)), "max": max(map(len, seqs))}},
            )
        )
    return bands


def _modulation(set_a: np.ndarray, mu: np.ndarray, modulation: str, alpha: float) -> np.ndarray:
    """σ_t of one mean part: (n1, T), (T,) -> (T,)."""
    return tfunc_modulation(set_a, mu, alpha) if modulation == "tfunc" else std_modulation(set_a)


def jackknife_scores(padded: np.ndarray, modulation: str, alpha: float) -> np.ndarray:
    """Leave-one-out scores r_i = max_t (s_i − μ^(−i)) / σ^(−i): (n, T) -> (n,); μ, σ over the other n − 1."""
    n = padded.shape[0]
    r = np.empty(n, dtype=np.float64)
    for i in range(n):
        others = np.delete(padded, i, axis=0)
        mu = mean_function(others)
        r[i] = nonconformity_scores(padded[i : i + 1], mu, _modulation(others, mu, modulation, alpha))[0]
    return r


def _jackknife_bands(
    padded: np.ndarray, alphas: list[float], quantile: str, modulation: str, overflow: str, lengths: list[int]
) -> list[Band]:
    """Bands of scheme ``jackknife``: q̂ from the leave-one-out scores, μ and σ over all successes."""
    n = padded.shape[0]
    fewest = 3 if modulation == "std" else 2  # each leave-one-out part needs what its modulation needs
    if n < fewest:
        raise DataError(
            f"band scheme 'jackknife' with modulation {modulation!r} needs at least {fewest} calibration "
            f"successes, found {n}"
        )
    mu = mean_function(padded)
    # std does not depend on α: one set of leave-one-out scores and one σ serve the whole grid (Tfunc does).
    fixed = (jackknife_scores(padded, modulation, 0.5), std_modulation(padded)) if modulation == "std" else None
    bands = []
    for alpha in alphas:
        r, sigma = fixed or (jackknife_scores(padded, modulation, alpha), tfunc_modulation(padded, mu, alpha))
        q_hat = conformal_quantile(r, alpha, quantile, overflow)  # type: ignore[arg-type]
        delta = mu + q_hat * sigma if math.isfinite(q_hat) else np.full_like(mu, math.inf)
        bands.append(
            Band(
                alpha=alpha, mu=mu, sigma=sigma, q_hat=q_hat, delta=delta, quantile=quantile,
                modulation=modulation, n_calib=n, n_mean=n, n_score=n, split_fraction=0.0, seed=None,
                shuffle=False, scheme="jackknife",
                extra={"calib_lengths": {"min": min(lengths), "max": max(lengths)}},
            )
        )  # fmt: skip
    return bands


# -- using the band ----------------------------------------------------------------------------------


def band_at(delta: Any, length: int) -> np.ndarray:
    """A band over `length` steps, truncated or held at its last value: (L,) -> (length,)."""
    delta = np.asarray(delta, dtype=np.float64)
    if delta.ndim != 1 or delta.size == 0:
        raise DataError(f"band: expected a non-empty 1-D threshold array, found shape {delta.shape}")
    if length <= delta.size:
        return delta[:length]
    return np.concatenate([delta, np.full(length - delta.size, delta[-1])])


def _delta_of(band: Band | Any) -> np.ndarray:
    return band.delta if isinstance(band, Band) else np.asarray(band, dtype=np.float64)


def exceedances(scores: Any, band: Band | Any) -> np.ndarray:
    """Pointwise s(t) ≥ δ_t (not latched): (T,), band -> bool (T,)."""
    s = as_trajectories([scores], "scores")[0]
    return s >= band_at(_delta_of(band), len(s))


def first_alarm(scores: Any, band: Band | Any, limit: int | None = None) -> int | None:
    """First call t with s(t) ≥ δ_t, looking only at t < limit if given; None if the band is never reached."""
    hits = exceedances(scores, band)
    if limit is not None:
        hits = hits[: max(int(limit), 0)]
    idx = np.flatnonzero(hits)
    return int(idx[0]) if idx.size else None


def alarm_sequence(scores: Any, band: Band | Any) -> np.ndarray:
    """The latched alarm: False before the first crossing, True from it on: (T,) -> bool (T,)."""
    return np.maximum.accumulate(exceedances(scores, band))


def first_alarms(scores: Sequence[Any], band: Band | Any, limits: Sequence[int | None] | None = None) -> np.ndarray:
    """First alarm of each of N trajectories, -1 where none: N × (T_i,) -> int64 (N,)."""
    seqs = list(scores)
    if limits is None:
        limits = [None] * len(seqs)
    if len(limits) != len(seqs):
        raise DataError(f"first_alarms: {len(seqs)} trajectories but {len(limits)} limits")
    out = [first_alarm(s, band, lim) for s, lim in zip(seqs, limits)]
    return np.array([-1 if a is None else a for a in out], dtype=np.int64)
