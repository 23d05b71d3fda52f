"""α selection and the α grid: hand-made cases with a known answer."""

from __future__ import annotations

import math

import pytest

from foresight_pl.conformal.alphas import PAPER_ALPHAS, check_alphas
from foresight_pl.errors import ConfigError
from foresight_pl.evaluation.alpha import mean_over_folds, select_alpha


def test_paper_grid_is_the_appendix_list():
    assert PAPER_ALPHAS == (0.02, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.6, 0.7, 0.8, 0.9)


def test_select_alpha_maximises_the_fold_mean_not_a_single_fold():
    # 0.05 wins fold 0 outright (0.95) but its mean is 0.70; 0.2 never wins a fold yet has the best mean 0.80.
    bal_acc = {
        0.05: [0.95, 0.60, 0.55],
        0.10: [0.70, 0.85, 0.70],
        0.20: [0.80, 0.80, 0.80],
        0.50: [0.60, 0.60, 0.90],
    }
    assert select_alpha(bal_acc) == 0.2


def test_select_alpha_breaks_ties_towards_the_smaller_alpha():
    # Equal means (0.75) reached with a different summation order: the smaller α (tighter guarantee) wins.
    assert select_alpha({0.3: [0.7, 0.8, 0.75], 0.1: [0.8, 0.75, 0.7], 0.5: [0.5, 0.5, 0.5]}) == 0.1


def test_nan_folds_are_left_out_of_the_mean():
    # Fold 2 of α=0.1 has no failures (NaN): its mean over the two defined folds, 0.9, beats 0.85.
    assert math.isclose(mean_over_folds([0.9, 0.9, float("nan")]), 0.9)
    assert select_alpha({0.1: [0.9, 0.9, float("nan")], 0.2: [0.85, 0.85, 0.85]}) == 0.1
    assert math.isnan(mean_over_folds([float("nan"), None]))


def test_all_nan_raises_with_the_reason():
    with pytest.raises(ConfigError, match="at least one failure and one success"):
        select_alpha({0.1: [float("nan")], 0.2: [float("nan")]})
    with pytest.raises(ConfigError, match="found none"):
        select_alpha({})


@pytest.mark.parametrize(
    ("alphas", "message"),
    [([], "empty"), ([0.1, 1.0], "strictly between"), ([0.0], "strictly between"), ([0.1, 0.1], "distinct")],
)
def test_bad_alpha_grids_are_rejected(alphas, message):
    with pytest.raises(ConfigError, match=message):
        check_alphas(alphas)
