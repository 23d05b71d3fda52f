"""Conformal thresholding: the functional band (pure maths) and the Lightning callback that fits it."""

from foresight_pl.conformal.functional import (
    Band,
    alarm_sequence,
    conformal_quantile,
    first_alarm,
    first_alarms,
    fit_band,
    fit_bands,
    pad_last_value,
    successes_only,
)

__all__ = [
    "Band",
    "alarm_sequence",
    "conformal_quantile",
    "first_alarm",
    "first_alarms",
    "fit_band",
    "fit_bands",
    "pad_last_value",
    "successes_only",
]
