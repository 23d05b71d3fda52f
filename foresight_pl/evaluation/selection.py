"""Choosing a method per fold without its test fold: the highest out-of-fold ROC-AUC.

Which input is best depends on the task (docs/results.md#out-of-fold-selection: the pooled frame on two sim
tasks, z on the third), and picking the best row of results.md picks it on the test folds, which flatters
it. A cross-fitted method (`detector.cross_fit: K`) scores every non-test rollout of a round with the one
member that never trained, selected or calibrated on it; the ROC-AUC of that pool (`oof_auroc` on the band lines of
scores.jsonl) ranks the methods of the round on data the test fold never entered. The "selected" row of
the report is, per fold, the test result of the method ranked first there, with the operating α chosen over
folds as for every other row.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from foresight_pl.errors import DataError


def pick_per_fold(oof: Mapping[str, Mapping[int, float | None]]) -> dict[int, str]:
    """The method with the highest out-of-fold ROC-AUC in every fold where each method has one.

    oof: {method: {fold: ROC-AUC or None}} -> {fold: method}. Folds where some method has no value (one class
    in its pool) are left out; ties go to the method whose name sorts first, so the pick never depends on
    file order.
    """
    folds = sorted({f for per in oof.values() for f in per})
    picks: dict[int, str] = {}
    for fold in folds:
        values = {m: per.get(fold) for m, per in oof.items()}
        if any(v is None or math.isnan(float(v)) for v in values.values()):
            continue
        picks[fold] = min(values, key=lambda m: (-float(values[m]), m))
    return picks


def oof_table(bands: Sequence[Any]) -> dict[str, dict[int, float | None]]:
    """{method: {fold: oof_auroc}} from scores-file bands (FoldBand) that carry one; every α of a (method, fold)
    must carry the same value (it is one number per fold, repeated on each band line)."""
    table: dict[str, dict[int, float | None]] = {}
    for band in bands:
        if "oof_auroc" not in band.extra:
            continue
        value = band.extra["oof_auroc"]
        value = None if value is None else float(value)
        seen = table.setdefault(band.method, {})
        if band.fold in seen and seen[band.fold] != value:
            raise DataError(
                f"method {band.method!r}, fold {band.fold}: band lines disagree on oof_auroc "
                f"({seen[band.fold]} and {value}); it is one value per fold"
            )
        seen[band.fold] = value
    return table
