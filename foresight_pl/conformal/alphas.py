"""Significance levels α: the paper's grid and the one check every stage uses for a level or a grid."""

from __future__ import annotations

import math
from collections.abc import Sequence

from foresight_pl.errors import ConfigError

# The candidate set of the paper (appendix "Selection of α"): the default of calibration and evaluation.
PAPER_ALPHAS: tuple[float, ...] = (
    0.02, 0.05, 0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40, 0.45, 0.50, 0.60, 0.70, 0.80, 0.90,
)  # fmt: skip


def check_alpha(alpha: float, where: str = "alpha") -> float:
    """α as a float strictly inside (0, 1), or a ConfigError."""
    try:
        value = float(alpha)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"{where}: expected a significance level α in (0, 1), found {alpha!r}") from err
    if not 0.0 < value < 1.0 or math.isnan(value):
        raise ConfigError(f"{where}: expected a significance level α strictly between 0 and 1, found {alpha!r}")
    return value


def check_alphas(alphas: Sequence[float], where: str = "alphas") -> tuple[float, ...]:
    """An α grid: non-empty, every value strictly inside (0, 1), no duplicates (bands are looked up by α)."""
    values = tuple(check_alpha(a, where) for a in alphas)
    if not values:
        raise ConfigError(f"{where}: expected at least one significance level α in (0, 1), found an empty list")
    if len(set(values)) != len(values):
        raise ConfigError(f"{where}: α values must be distinct, found {list(values)}")
    return values
