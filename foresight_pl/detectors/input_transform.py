"""InputTransformHead: standardise features with training statistics and/or add the call index, around any head.

Why a head and not a data transform: the transform must travel with the checkpoint, so that
`score_episodes`, the conformal calibration and the online FailureMonitor (which steps ``module.head``)
all see exactly the inputs the head was trained on. The statistics are buffers, saved in state_dict.
"""

from __future__ import annotations

from typing import Any

import torch

from foresight_pl.detectors.base import DetectorHead
from foresight_pl.errors import ConfigError, DataError


def feature_statistics(episodes: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and std (ddof 0) over every call of the given episodes: N × (T_i, D) -> (D,), (D,).

    Each call counts once (long episodes weigh more, as they do in a per-call loss's inputs); a constant
    feature gets std 1 so it maps to 0 instead of dividing by 0.
    """
    if not episodes:
        raise DataError("feature standardisation: expected at least one training episode, found none")
    x = torch.cat([e.to(torch.float64) for e in episodes])
    mean = x.mean(0)
    std = x.std(0, unbiased=False)
    std = torch.where(std > 1e-12 * (1.0 + mean.abs()), std, torch.ones_like(std))
    return mean.to(torch.float32), std.to(torch.float32)


class InputTransformHead(DetectorHead):
    """(x − mean) / std, optionally with the call index t / call_scale appended, then the inner head.

    (B, T, D) -> (B, T). The inner head is built with input_dim D + 1 when ``call_feature``. The call
    index is online (it needs no episode length), unlike episode progress t / (T − 1).
    """

    name = "input-transform"

    def __init__(self, inner: DetectorHead, input_dim: int, standardize: bool = True, call_feature: bool = False):
        super().__init__()
        expected = input_dim + int(call_feature)
        if inner.input_dim != expected:
            raise ConfigError(
                f"InputTransformHead: the inner head {inner.name!r} has input_dim {inner.input_dim}, "
                f"expected {expected} (features {input_dim} + call feature {int(call_feature)})"
            )
        self.inner = inner
        self.name = f"{inner.name}+input-transform"
        self.input_dim = int(input_dim)
        self.standardize = bool(standardize)
        self.call_feature = bool(call_feature)
        self.register_buffer("mean", torch.zeros(input_dim))
        self.register_buffer("std", torch.ones(input_dim))
        self.register_buffer("call_scale", torch.ones(()))

    def set_statistics(self, mean: torch.Tensor, std: torch.Tensor, call_scale: float = 1.0) -> None:
        """Store training statistics: mean (D,), std (D,) > 0, call_scale > 0 (e.g. the median episode length)."""
        if tuple(mean.shape) != (self.input_dim,) or tuple(std.shape) != (self.input_dim,):
            raise DataError(
                f"InputTransformHead: statistics of width {self.input_dim} expected, "
                f"found mean {tuple(mean.shape)} and std {tuple(std.shape)}"
            )
        if not bool((std > 0).all()) or not call_scale > 0:
            raise DataError(f"InputTransformHead: std and call_scale must be positive, found call_scale {call_scale}")
        self.mean.copy_(mean)
        self.std.copy_(std)
        self.call_scale.fill_(float(call_scale))

    def _transform(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        # x (..., D), t (...) call indices -> (..., D [+ 1])
        if self.standardize:
            # x·(1/std) − mean/std in one fused pass: full-batch fits (L-BFGS) run this on every episode per step.
            scale = 1.0 / self.std.to(x.dtype)
            x = torch.addcmul(-self.mean.to(x.dtype) * scale, x, scale)
        if self.call_feature:
            x = torch.cat([x, (t.to(x.dtype) / self.call_scale.to(x.dtype))[..., None]], dim=-1)
        return x

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Per-step failure logits: (B, T, D), mask (B, T) bool -> (B, T)."""
        mask = self.check_input(x, mask)
        t = torch.arange(x.shape[1], device=x.device).expand(x.shape[0], -1)
        return self.inner(self._transform(x, t), mask)

    def init_state(
        self, batch_size: int, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> tuple[Any, int]:
        """The inner head's state and the number of calls seen."""
        return self.inner.init_state(batch_size, device=device, dtype=dtype), 0

    def step(self, x_t: torch.Tensor, state: tuple[Any, int]) -> tuple[torch.Tensor, tuple[Any, int]]:
        """One call: (B, D), state -> logits (B,), new state."""
        self.check_step_input(x_t)
        inner_state, t = state
        calls = torch.full(x_t.shape[:1], t, device=x_t.device)
        logit, inner_state = self.inner.step(self._transform(x_t, calls), inner_state)
        return logit, (inner_state, t + 1)
