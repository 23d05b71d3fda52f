"""FAIL-Detect's logpZO (Xu et al. 2025; specs/baselines.md §2.2) and SAFE's success/failure adaptation (§4.3)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from foresight_pl.baselines import scores as S
from foresight_pl.baselines.base import _PerCall
from foresight_pl.baselines.data import pseudo_sequence
from foresight_pl.baselines.nets import UNet1D


class LogpZOBaseline(_PerCall):
    """FAIL-Detect's logpZO: a rectified-flow net on the observation embedding O_t (as a pseudo-sequence);
    score ‖O + v̂(O, 0)‖². ``predictors: success_failure`` is SAFE's adaptation (score_s − score_f)."""

    key, display = "logpzo", "FAIL-Detect logpZO"

    def __init__(
        self,
        input_dim: int,
        *,
        in_dim: int = 10,
        down_dims: Sequence[int] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        step_embed_dim: int = 128,
        epochs: int = 200,
        lr: float = 1e-4,
        batch_size: int = 128,
        **kwargs: Any,
    ) -> None:
        super().__init__(input_dim, epochs=epochs, lr=lr, batch_size=batch_size, **kwargs)
        self.in_dim = in_dim
        self.unet_args = {"down_dims": tuple(down_dims), "kernel_size": kernel_size, "n_groups": n_groups,
                          "step_embed_dim": step_embed_dim}  # fmt: skip
        self._multiple = 2 ** (len(self.unet_args["down_dims"]) - 1)

    def _new_net(self) -> nn.Module:
        return UNet1D(self.in_dim, 0, cond_predict_scale=False, **self.unet_args)

    def _seq(self, x: torch.Tensor) -> torch.Tensor:
        return pseudo_sequence(x, self.in_dim, self._multiple)

    def _loss(self, net, batch, gen):
        x0 = self._seq(batch["x"])
        noise = torch.randn(x0.shape, generator=gen)
        t = torch.rand(x0.shape[0], generator=gen)
        xt, v = S.flow_matching_pair(x0, noise, t)
        return ((net(xt, (t * 100).long()) - v) ** 2).mean()

    def _call_scores(self, net, batch):
        x0 = self._seq(batch["x"])
        return S.logpzo_score(x0, net(x0, torch.zeros(x0.shape[0], dtype=torch.long)))
