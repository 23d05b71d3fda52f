"""Call-binned linear head: one logistic read-out per stage of the rollout, chosen by the call index.

Why: in a multi-stage task the same feature means different things at different calls (the arm over the
first object at call 5, over the last at call 40), so one read-out shared by every call (MLP, or a linear
probe over all calls) mixes stages, while a probe at a fixed call reads one stage well. This head keeps
one linear read-out per bin of calls (bin k covers calls k·bin_calls … (k+1)·bin_calls − 1, the last bin
everything after), so the logit at call t is x_t·w_{b(t)} + c_{b(t)}. It needs only t, never the episode
length, so it runs online; with few rollouts its few parameters per bin are what small data can fit.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from foresight_pl.detectors._checks import positive_int, probability
from foresight_pl.detectors.base import CallCountHead
from foresight_pl.errors import ConfigError


class BinnedLinearHead(CallCountHead):
    """logit_t = Dropout(x_t)·W[b(t)] + c[b(t)], b(t) = min(t // bin_calls, num_bins − 1): (B, T, D) -> (B, T).

    ``bin_calls`` None (default) is set at fit time to ⌈median training length / num_bins⌉ through
    :meth:`set_horizon` (FailureDetectorModule calls it), so the bins span a typical rollout; it is a
    buffer, saved in checkpoints.
    """

    name = "binned_linear"

    def __init__(self, input_dim: int, num_bins: int = 8, bin_calls: int | None = None, dropout: float = 0.0) -> None:
        super().__init__()
        self.input_dim = positive_int(self.name, "input_dim", input_dim)
        self.num_bins = positive_int(self.name, "num_bins", num_bins)
        self.dropout = nn.Dropout(probability(self.name, "dropout", dropout))
        # nn.Linear's default init per bin (U(±1/√D)): small logits at the start, and no two bins alike.
        bound = 1.0 / math.sqrt(self.input_dim)
        self.weight = nn.Parameter(torch.empty(self.num_bins, self.input_dim).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(self.num_bins).uniform_(-bound, bound))
        calls = 1 if bin_calls is None else positive_int(self.name, "bin_calls", bin_calls)
        self.register_buffer("bin_calls", torch.tensor(calls, dtype=torch.long))

    def set_horizon(self, median_length: float) -> None:
        """Spread the bins over a typical rollout: bin_calls = ⌈median_length / num_bins⌉ (at least 1)."""
        if not (median_length > 0 and math.isfinite(median_length)):
            raise ConfigError(f"{self.name}: the median training length must be > 0, found {median_length}")
        self.bin_calls.fill_(max(1, math.ceil(median_length / self.num_bins)))

    def bins(self, t: torch.Tensor) -> torch.Tensor:
        """Bin of each call index: (T,) long -> (T,) long."""
        return torch.clamp(torch.div(t, self.bin_calls, rounding_mode="floor"), max=self.num_bins - 1)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Per-step failure logits: (B, T, D), mask (B, T) bool -> (B, T)."""
        self.check_input(x, mask)
        b = self.bins(torch.arange(x.shape[1], device=x.device))
        # einsum contracts D per call without a (B, T, D) product tensor (full-batch fits hold every episode).
        return torch.einsum("btd,td->bt", self.dropout(x), self.weight[b]) + self.bias[b][None]

    def step(self, x_t: torch.Tensor, state: int) -> tuple[torch.Tensor, int]:
        """One call: (B, D), calls seen -> logits (B,), calls seen + 1."""
        self.check_step_input(x_t)
        b = min(state // int(self.bin_calls), self.num_bins - 1)  # bins() for one call, without a tensor
        return self.dropout(x_t) @ self.weight[b] + self.bias[b], state + 1
