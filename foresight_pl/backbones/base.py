"""The Backbone interface every world model (built in or plugin) implements."""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch
from torch import nn


class Backbone(nn.Module, ABC):
    """A frozen visual encoder plus an action-conditioned predictor over policy calls.

    Attributes every implementation sets in ``__init__``:
        feature_dim: width D of the pooled features returned by :meth:`features`.
        action_dim: width A of one action in a chunk.
        context_len: number K of policy calls the predictor sees at once.
    """

    feature_dim: int
    action_dim: int
    context_len: int

    @abstractmethod
    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """Encode preprocessed frames, one per step: (B, K, 3, H, W) -> (B, K, N, D)."""

    @abstractmethod
    def predict(
        self, tokens: torch.Tensor, chunks: torch.Tensor, states: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Predict the latent after each chunk: (B, K, N, D), (B, K, H, A), (B, K, S) -> (B, K, N, D)."""

    @abstractmethod
    def features(
        self, frames: torch.Tensor, chunks: torch.Tensor, states: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """Pooled latents of the last step: (B, K, 3, H, W), (B, K, H, A) -> {"hidden", "predicted"}: (B, D)."""
