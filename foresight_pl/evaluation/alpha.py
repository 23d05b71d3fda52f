"""Choosing the operating α: the one with the best balanced accuracy averaged over the folds."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from foresight_pl.errors import ConfigError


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
