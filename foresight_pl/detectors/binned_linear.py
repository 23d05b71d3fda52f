"""Call-binned linear head: one logistic read-out per stage of the rollout, chosen by the call index.

Why: in a multi-stage task the same feature means different things at different calls (the arm over the
first object at call 5, over the last at call 40), so one read-out shared by every call (MLP, or a linear
probe over all calls) mixes stages, while a probe at a fixed call reads one stage well. This head keeps
one linear read-out per bin of calls (bin k covers calls k·bin_calls … (k+1)·bin_calls − 1, the last bin
everything after), so the logit at call t is x_t·w_{b(t)} + c_{b(t)}. It needs only t, never the episode
length, so it runs online; with few rollouts its few parameters per bin are what small data can fit.

``success_deviation`` adds, beside x_t, its squared distance from the training successes of its bin,
d_t = ((x_t − m_{b(t)}) / s_{b(t)})² per feature (m, s: the per-bin mean and std of the successes' calls,
set at fit time by :meth:`set_success_statistics`). A linear read-out of x can only ask "how far along one
direction"; a failure often shows as *something unusual anywhere* (a cube left on the table wherever it
fell, a bar lying in any direction), which moves x away from the successes of that stage in different
directions from rollout to rollout. d_t turns that into a feature a linear read-out can weigh: the logit
becomes a diagonal-Gaussian anomaly score of the stage plus the linear one (docs/results.md#opt-in-success_deviation).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from foresight_pl.detectors._checks import positive_int, probability
from foresight_pl.detectors.base import CallCountHead
from foresight_pl.errors import ConfigError, DataError


class BinnedLinearHead(CallCountHead):
    """logit_t = Dropout(x_t)·W[b(t)] + c[b(t)], b(t) = min(t // bin_calls, num_bins − 1): (B, T, D) -> (B, T).

    ``bin_calls`` None (default) is set at fit time to ⌈median training length / num_bins⌉ through
    :meth:`set_horizon` (FailureDetectorModule calls it), so the bins span a typical rollout; it is a
    buffer, saved in checkpoints.
    """

    name = "binned_linear"

    def __init__(
        self,
        input_dim: int,
        num_bins: int = 8,
        bin_calls: int | None = None,
        dropout: float = 0.0,
        success_deviation: bool = False,
        deviation_floor: float = 0.1,
    ) -> None:
        super().__init__()
        self.input_dim = positive_int(self.name, "input_dim", input_dim)
        self.num_bins = positive_int(self.name, "num_bins", num_bins)
        self.dropout = nn.Dropout(probability(self.name, "dropout", dropout))
        self.success_deviation = bool(success_deviation)
        if not (deviation_floor > 0 and math.isfinite(deviation_floor)):
            raise ConfigError(f"{self.name}: deviation_floor must be a positive number, found {deviation_floor}")
        self.deviation_floor = float(deviation_floor)
        width = self.input_dim * (2 if self.success_deviation else 1)
        # nn.Linear's default init per bin (U(±1/√D)): small logits at the start, and no two bins alike.
        bound = 1.0 / math.sqrt(width)
        self.weight = nn.Parameter(torch.empty(self.num_bins, width).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(self.num_bins).uniform_(-bound, bound))
        calls = 1 if bin_calls is None else positive_int(self.name, "bin_calls", bin_calls)
        self.register_buffer("bin_calls", torch.tensor(calls, dtype=torch.long))
        if self.success_deviation:
            # per-bin moments of the training successes (set_success_statistics); saved in checkpoints
            self.register_buffer("success_mean", torch.zeros(self.num_bins, self.input_dim))
            self.register_buffer("success_std", torch.ones(self.num_bins, self.input_dim))

    def set_horizon(self, median_length: float) -> None:
        """Spread the bins over a typical rollout: bin_calls = ⌈median_length / num_bins⌉ (at least 1)."""
        if not (median_length > 0 and math.isfinite(median_length)):
            raise ConfigError(f"{self.name}: the median training length must be > 0, found {median_length}")
        self.bin_calls.fill_(max(1, math.ceil(median_length / self.num_bins)))

    def bins(self, t: torch.Tensor) -> torch.Tensor:
        """Bin of each call index: (T,) long -> (T,) long."""
        return torch.clamp(torch.div(t, self.bin_calls, rounding_mode="floor"), max=self.num_bins - 1)

    def set_success_statistics(self, episodes: list[torch.Tensor], weights: list[float] | None = None) -> None:
        """Per-bin weighted mean and std (ddof 0, floored at deviation_floor) of success calls: N × (T_i, D).

        The inputs are what forward() receives (standardised, if the module standardises). A bin that no
        success reaches holds the statistics of the last bin before it that one does."""
        if not self.success_deviation:
            raise ConfigError(f"{self.name}: set_success_statistics needs success_deviation=True")
        if not episodes:
            raise DataError(f"{self.name}: success deviation needs training successes, found none")
        weights = [1.0] * len(episodes) if weights is None else [float(w) for w in weights]
        x = torch.cat([e.to(torch.float64) for e in episodes])
        if x.ndim != 2 or x.shape[1] != self.input_dim:
            raise DataError(f"{self.name}: success calls of width {self.input_dim} expected, found {tuple(x.shape)}")
        w = torch.cat([torch.full((len(e),), wt, dtype=torch.float64) for e, wt in zip(episodes, weights)])
        b = torch.cat([self.bins(torch.arange(len(e))) for e in episodes])
        # Calls start at 0, so the bins reached are 0 … last with no gap; the ones after hold the last's moments.
        last = int(b.max())
        mean = torch.empty(self.num_bins, self.input_dim, dtype=torch.float64)
        std = torch.empty_like(mean)
        for k in range(last + 1):
            wk, xk = w[b == k, None], x[b == k]
            mean[k] = (wk * xk).sum(0) / wk.sum()
            std[k] = ((wk * (xk - mean[k]) ** 2).sum(0) / wk.sum()).sqrt()
        mean[last + 1 :], std[last + 1 :] = mean[last], std[last]
        self.success_mean.copy_(mean.to(torch.float32))
        self.success_std.copy_(std.clamp(min=self.deviation_floor).to(torch.float32))

    def _features(self, x: torch.Tensor, b: torch.Tensor | int) -> torch.Tensor:
        # x (..., D) with bins b (T,) or one int -> (..., D) or (..., 2D) with the success deviation
        if not self.success_deviation:
            return x
        z = (x - self.success_mean[b].to(x.dtype)) / self.success_std[b].to(x.dtype)
        return torch.cat([x, z * z], dim=-1)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Per-step failure logits: (B, T, D), mask (B, T) bool -> (B, T)."""
        self.check_input(x, mask)
        b = self.bins(torch.arange(x.shape[1], device=x.device))
        # einsum contracts D per call without a (B, T, D) product tensor (full-batch fits hold every episode).
        return torch.einsum("btd,td->bt", self.dropout(self._features(x, b)), self.weight[b]) + self.bias[b][None]

    def step(self, x_t: torch.Tensor, state: int) -> tuple[torch.Tensor, int]:
        """One call: (B, D), calls seen -> logits (B,), calls seen + 1."""
        self.check_step_input(x_t)
        b = min(state // int(self.bin_calls), self.num_bins - 1)  # bins() for one call, without a tensor
        return self.dropout(self._features(x_t, b)) @ self.weight[b] + self.bias[b], state + 1
