"""The DetectorHead interface: causal per-step failure logits over a sequence of features."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import torch
from torch import nn

from foresight_pl.errors import DataError


class DetectorHead(nn.Module, ABC):
    """Maps features of every policy call to a failure logit per call, causally.

    Contract every head (built in or plugin) keeps, checked by tests/test_heads.py:

    * ``forward(x (B, T, D), mask (B, T) bool) -> logits (B, T)``; the score is ``sigmoid(logit)``.
    * Causal: the logit at step t never depends on inputs after t.
    * Batches are right-padded: ``mask[b]`` is True on a prefix of real steps, False on padding.
      Padding never changes the logits of real steps; logits at padded steps are unspecified.
    * Incremental: ``state = init_state(B)``, then ``logit_t, state = step(x_t (B, D), state)`` for
      t = 0, 1, ... equals ``forward`` on the whole prefix (in eval mode; dropout makes training
      mode stochastic). A state is consumed by ``step``: keep the returned one, do not step an old
      one twice. ``step`` checks its input before touching the state, so after an error the old
      state is still valid.
    """

    #: Registry name, used in messages.
    name: str = "head"
    input_dim: int

    @abstractmethod
    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Per-step failure logits: (B, T, D), mask (B, T) bool -> (B, T)."""

    @abstractmethod
    def init_state(
        self, batch_size: int, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> Any:
        """Empty incremental state for `batch_size` streams (nothing seen yet)."""

    @abstractmethod
    def step(self, x_t: torch.Tensor, state: Any) -> tuple[torch.Tensor, Any]:
        """Advance every stream by one call: (B, D), state -> logits (B,), new state."""

    def scores(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Per-step failure scores in [0, 1]: (B, T, D), mask (B, T) -> (B, T)."""
        return torch.sigmoid(self.forward(x, mask))

    # -- input checks shared by every head -------------------------------------------------------

    def check_input(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """Validate (B, T, D) features and a right-padded (B, T) bool mask; returns the mask (all True if None)."""
        if x.ndim != 3:
            raise DataError(
                f"detector head {self.name!r} expects features of shape (B, T, D={self.input_dim}), "
                f"found shape {tuple(x.shape)}"
            )
        if x.shape[-1] != self.input_dim:
            raise DataError(
                f"detector head {self.name!r} expects features of width {self.input_dim} (input_dim), "
                f"found width {x.shape[-1]} in features of shape {tuple(x.shape)}"
            )
        batch, length = x.shape[:2]
        if mask is None:
            return torch.ones(batch, length, dtype=torch.bool, device=x.device)
        if tuple(mask.shape) != (batch, length) or mask.dtype != torch.bool:
            raise DataError(
                f"detector head {self.name!r} expects a bool mask of shape {(batch, length)}, "
                f"found {mask.dtype} of shape {tuple(mask.shape)}"
            )
        # Right padding only: a False followed by a True would let padding sit between real steps.
        if length > 1 and bool((~mask[:, :-1] & mask[:, 1:]).any()):
            rows = torch.nonzero((~mask[:, :-1] & mask[:, 1:]).any(dim=1)).flatten().tolist()
            raise DataError(
                f"detector head {self.name!r} expects right-padded masks (real steps first), "
                f"found padding before real steps in batch rows {rows[:5]}"
            )
        return mask

    def check_step_input(self, x_t: torch.Tensor) -> None:
        """Validate one call's features (B, D) before a step."""
        if x_t.ndim != 2 or x_t.shape[-1] != self.input_dim:
            raise DataError(
                f"detector head {self.name!r} step expects features of shape (B, {self.input_dim}), "
                f"found shape {tuple(x_t.shape)}"
            )


class CallCountHead(DetectorHead):
    """A head whose streaming state is only the number of calls seen (it reads call t alone, and maybe t)."""

    def init_state(
        self, batch_size: int, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> int:
        """No history is kept: the state is the number of calls seen, 0."""
        return 0
