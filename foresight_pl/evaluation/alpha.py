"""Choosing the operating α: the one with the best balanced accuracy averaged over the folds."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from foresight_pl.errors import ConfigError

# The candidate set of the paper (appendix "Selection of α").
PAPER_ALPHAS: tuple[float, ...] = (
    0.02, 0.05, 0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40, 0.45, 0.50, 0.60, 0.70, 0.80, 0.90,
)  # fmt: skip


def check_alphas(alphas: Sequence[float], where: str = "alphas") -> tuple[float, ...]:
    """Validate an α grid: non-empty, every value strictly inside (0, 1), no duplicates."""
    values = tuple(float(a) for a in alphas)
    if not values:
        raise ConfigError(f"{where}: expected at least one significance level α in (0, 1), found an empty list")
    bad = [a for a in values if not 0.0 < a < 1.0 or math.isnan(a)]
    if bad:
        raise ConfigError(f"{where}: every α must lie strictly between 0 and 1, found {bad}")
    if len(set(values)) != len(values):
        raise ConfigError(f"{where}: α values must be distinct, found {list(values)}")
    return values


def mean_over_folds(per_fold: Sequence[float]) -> float:
    """Mean of the finite values of one metric over folds; NaN when no fold has a value."""
    finite = [float(v) for v in per_fold if v is not None and not math.isnan(float(v))]
    return sum(finite) / len(finite) if finite else math.nan


def select_alpha(bal_acc: Mapping[float, Sequence[float]]) -> float:
    """The α whose balanced accuracy, averaged over folds, is highest: {α: [fold values]} -> α.

    A fold whose test set lacks one class has an undefined (NaN) balanced accuracy and is left out of
    that mean. Ties go to the smaller α, the one with the tighter false-alarm guarantee.
    """
    if not bal_acc:
        raise ConfigError("select_alpha: expected balanced accuracies for at least one α, found none")
    best_alpha, best_value = None, -math.inf
    for alpha in sorted(bal_acc):
        value = mean_over_folds(bal_acc[alpha])
        # A margin keeps float noise in the mean (summation order) from breaking a tie.
        if not math.isnan(value) and value > best_value + 1e-12:
            best_alpha, best_value = alpha, value
    if best_alpha is None:
        raise ConfigError(
            f"select_alpha: balanced accuracy is undefined (NaN) in every fold for every α {sorted(bal_acc)}; "
            "each test fold needs at least one failure and one success"
        )
    return float(best_alpha)
