"""Causal exponential smoothing of per-call failure scores, s̃_t = a·s_t + (1 − a)·s̃_{t−1}, s̃_0 = s_0.

Why: a per-call score is noisy from call to call (one linear read-out of one frame's latent), and the
rollout score and the band's alarm take a max over calls, which a single noisy call dominates. Averaging the
recent calls keeps the score online (it uses only calls ≤ t) while a failure, which stays unusual for many
calls, still rises. The band must be fitted on the same smoothed scores it is compared with, so the factor is
a hyper-parameter of the detector module, recorded with the bands and applied by the online monitor too
(docs/detectors.md#score-smoothing). a = 1 is no smoothing.
"""

from __future__ import annotations

import math

import torch

from foresight_pl.errors import ConfigError


def check_smoothing(factor: float | None, where: str = "model.score_smoothing") -> float | None:
    """The smoothing factor a if it lies in (0, 1], None for none; ConfigError otherwise."""
    if factor is None:
        return None
    if isinstance(factor, bool) or not isinstance(factor, (int, float)) or not (0.0 < factor <= 1.0):
        raise ConfigError(f"{where}: expected a smoothing factor in (0, 1] or null (no smoothing), found {factor!r}")
    return float(factor)


def smooth_scores(scores: torch.Tensor, factor: float | None) -> torch.Tensor:
    """Causal EMA along time: (B, T) -> (B, T); None or 1 returns the scores unchanged.

    Padded steps after an episode's end only receive later values, so the real steps of a padded batch
    equal those of the episode scored alone.
    """
    factor = check_smoothing(factor)
    if factor is None or factor == 1.0 or scores.shape[-1] == 0:
        return scores
    out = torch.empty_like(scores)
    state = scores[..., 0]
    out[..., 0] = state
    for t in range(1, scores.shape[-1]):
        state = factor * scores[..., t] + (1.0 - factor) * state
        out[..., t] = state
    return out


def smooth_step(score: float, previous: float | None, factor: float | None) -> float:
    """One online step of :func:`smooth_scores`: s_t, s̃_{t−1} (None at t = 0) -> s̃_t."""
    if factor is None or previous is None or factor == 1.0:
        return score
    if not math.isfinite(score):
        return score  # a non-finite score stays visible (the monitor's on_nonfinite decides)
    return factor * score + (1.0 - factor) * previous
