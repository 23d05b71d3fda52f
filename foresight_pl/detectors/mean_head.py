"""A detector of several trained heads whose failure probabilities are averaged per call (deploying an ensemble).

`foresight evaluate` with `detector.cross_fit: K` or `detector.ensemble: K` scores a rollout by the per-call
mean of K heads' probabilities; this head reproduces that online, so the monitor can run the K member
checkpoints of a fold with the band that fold's evaluation fitted on the mean (or out-of-fold) curves.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from foresight_pl.detectors.base import DetectorHead
from foresight_pl.errors import ConfigError

# Probabilities are clamped this far from 0 and 1 before the logit so that sigmoid(logit(p)) returns p
# (float32 rounds 1 − 1e-7 to 1, whose logit is inf).
_EPS = 1e-7


class MeanOfHeads(DetectorHead):
    """Per-call mean of K heads' failure probabilities, as a logit: (B, T, D) -> (B, T)."""

    name = "mean_of_heads"

    def __init__(self, heads: Sequence[DetectorHead]) -> None:
        super().__init__()
        if len(heads) < 1:
            raise ConfigError("MeanOfHeads: expected at least one detector head, found none")
        dims = sorted({int(h.input_dim) for h in heads})
        if len(dims) != 1:
            raise ConfigError(f"MeanOfHeads: every head must read features of one width, found widths {dims}")
        self.heads = nn.ModuleList(heads)
        self.input_dim = dims[0]

    @staticmethod
    def _mean_logit(logits: list[torch.Tensor]) -> torch.Tensor:
        """logit of the mean probability: K × (...) -> (...)."""
        p = torch.stack([torch.sigmoid(x) for x in logits]).mean(dim=0)
        return torch.logit(p.clamp(_EPS, 1 - _EPS))

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Logits of the mean probability: (B, T, D), mask (B, T) -> (B, T)."""
        self.check_input(x, mask)
        return self._mean_logit([h(x, mask) for h in self.heads])

    def init_state(
        self, batch_size: int, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> list[Any]:
        """One empty state per member head."""
        return [h.init_state(batch_size, device, dtype) for h in self.heads]

    def step(self, x_t: torch.Tensor, state: list[Any]) -> tuple[torch.Tensor, list[Any]]:
        """Advance every member by one call: (B, D), K states -> logits (B,), K new states."""
        self.check_step_input(x_t)  # before any member consumes its state
        out = [h.step(x_t, s) for h, s in zip(self.heads, state)]
        return self._mean_logit([logit for logit, _ in out]), [s for _, s in out]
