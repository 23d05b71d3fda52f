"""Cross-validated detector ensembles (`detector.ensemble: K`): K heads, each trained and selected on its own
train/val split of the round's train + val rollouts, their per-call scores averaged.

Why: with ~100 rollouts the epoch that val/auroc picks is noisy, and the val rollouts never teach. Dealing
the round's train + val pool into K label-stratified parts and letting member j validate on part j and train
on the rest uses every pool rollout for training (in K − 1 members) and averages K noisy selections. The
calibration and test parts are untouched: the bands are fitted on the ensemble's own calibration-success
curves, so the conformal guarantee is the one of a single head.

Cross-fitted calibration (`detector.cross_fit: K`) goes one step further for small data: the round's whole
non-test pool (train + val + calib) is dealt into K parts and every rollout of it is scored by the one member
that never saw it, so the band is fitted on all the pool's successes (~50 of 100 rollouts instead of the calib
part's ~12) and every rollout also trains K − 1 of the members (K − 2 without refit_on_val; docs/evaluation.md).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from foresight_pl.errors import ConfigError, DataError


def member_splits(ids: Sequence[str], labels: Sequence[int], k: int, seed: int = 0) -> list[dict[str, list[str]]]:
    """K train/val splits of a pool, val parts disjoint and label-stratified: N ids -> K × {"train", "val"}."""
    if k < 2:
        raise ConfigError(f"detector ensemble: expected K >= 2 members, found {k}")
    if len(ids) != len(labels) or len(set(ids)) != len(ids):
        raise DataError(f"detector ensemble: expected {len(ids)} distinct ids with one label each, found {len(labels)}")
    rng = np.random.default_rng(seed)
    parts: list[list[str]] = [[] for _ in range(k)]
    dealt = 0
    for label in sorted(set(int(y) for y in labels)):
        group = sorted(e for e, y in zip(ids, labels) if int(y) == label)  # ids, not input order, decide
        for e in (group[i] for i in rng.permutation(len(group))):
            parts[dealt % k].append(e)  # dealing on across labels keeps the parts' sizes within one
            dealt += 1
    label_of = {e: int(y) for e, y in zip(ids, labels)}
    short = [j for j, p in enumerate(parts) if len({label_of[e] for e in p}) < 2]
    if short:
        raise DataError(
            f"detector ensemble: K = {k} val parts of {len(ids)} pool rollouts leave parts {short} without both "
            "a success and a failure (val/auroc needs both); use a smaller K"
        )
    order = {e: i for i, e in enumerate(ids)}
    return [
        {
            "train": sorted((e for q, p in enumerate(parts) if q != j for e in p), key=order.__getitem__),
            "val": sorted(parts[j], key=order.__getitem__),
        }
        for j in range(k)
    ]


def mean_curves(member_curves: Sequence[Sequence[np.ndarray]]) -> list[np.ndarray]:
    """Per-call mean over members of every episode's score curve: K × M × (T_j,) -> M × (T_j,)."""
    if not member_curves:
        raise DataError("detector ensemble: no member scores to average")
    n = {len(c) for c in member_curves}
    if len(n) != 1:
        raise DataError(f"detector ensemble: members scored different numbers of episodes: {sorted(n)}")
    out = []
    for j, curves in enumerate(zip(*member_curves)):
        lengths = {len(c) for c in curves}
        if len(lengths) != 1:
            raise DataError(f"detector ensemble: episode {j} has curves of lengths {sorted(lengths)} across members")
        out.append(np.mean(np.stack([np.asarray(c, dtype=np.float64) for c in curves]), axis=0))
    return out


def cross_fit_parts(ids: Sequence[str], labels: Sequence[int], k: int, seed: int = 0) -> list[dict[str, list[str]]]:
    """K train/val/calib splits of a round's non-test pool: N ids -> K × {"train", "val", "calib"}.

    The pool is dealt into K label-stratified parts P_0..P_{K−1} (as member_splits deals them); member j
    calibrates on P_j (its out-of-fold part), selects its epoch on P_{j+1 mod K} and trains on the rest, so
    the K calib parts cover the pool once and no member has seen the rollouts its calib part holds.
    """
    if k < 3:
        raise ConfigError(
            f"detector cross_fit: expected K >= 3 parts (one calib, one val, at least one train), found {k}"
        )
    parts = [pair["val"] for pair in member_splits(ids, labels, k, seed=seed)]
    order = {e: i for i, e in enumerate(ids)}
    out = []
    for j in range(k):
        v = (j + 1) % k
        train = sorted((e for q, p in enumerate(parts) if q not in (j, v) for e in p), key=order.__getitem__)
        out.append({"train": train, "val": list(parts[v]), "calib": list(parts[j])})
    return out
