"""A FailureMonitor scoring surprise online: the AC predictor + a fold's ``surprise.json`` (baselines/surprise.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from foresight_pl.baselines.surprise import FEATURES, load_surprise
from foresight_pl.monitor.failure_monitor import FailureMonitor, load_backbone


def surprise_monitor(
    predictor_ckpt: str | Path | None,
    profile: str | Path,
    alpha: float | None = 0.1,
    *,
    backbone: Any = None,
    **monitor_kwargs: Any,
) -> Any:
    """A FailureMonitor scoring surprise: the AC predictor checkpoint (or ``backbone``) + a fold's ``surprise.json``.

    ``monitor_kwargs`` go to :class:`FailureMonitor` (device, dtype, frame_size, record_timings, on_nonfinite).
    """
    head, delta = load_surprise(profile, alpha)
    bb = load_backbone(predictor_ckpt, backbone)
    return FailureMonitor(bb, head, delta, feature_kind=FEATURES, **monitor_kwargs)
