"""The DetectorHead interface: causal per-step failure logits over a sequence of features."""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch
from torch import nn


class DetectorHead(nn.Module, ABC):
    """Maps features of every policy call to a failure logit per call, causally.

    The logit at step t never depends on inputs after t, and padded steps never change real ones.
    """

    input_dim: int

    @abstractmethod
    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Per-step failure logits: (B, T, D), mask (B, T) bool -> (B, T)."""
