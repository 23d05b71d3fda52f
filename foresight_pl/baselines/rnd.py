"""Random network distillation (ReDiffuser; specs/baselines.md §4): the plain RND, FAIL-Detect's RND-OtAt and
SAFE's two-predictor variant (with its action-padding bug as an option)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from foresight_pl.baselines import scores as S
from foresight_pl.baselines.base import Episode, _PerCall
from foresight_pl.baselines.data import pad_chunk_length, safe_pad_actions
from foresight_pl.baselines.nets import RNDPredictor, RNDTarget, UNet1D, orthogonal_init
from foresight_pl.errors import ConfigError, DataError


class RNDBaseline(_PerCall):
    """Random network distillation on success calls: score = L2 distance of predictor to frozen target.

    ``net: mlp`` (default, ``rnd``): ReDiffuser-style MLP pair (orthogonal init, gain √2) on the features,
    optionally with the flattened action chunk appended (``use_actions``). ``net: unet`` (``rnd_otat``,
    ``safe_rnd``): FAIL-Detect's pair of ConditionalUnet1D-style nets over the action chunk A_t with O_t as
    global condition, timestep 0, the L2 over the action dim summed (``reduce: sum``) or averaged over positions.
    ``predictors: success_failure`` is SAFE's variant (score = err_success − err_failure).
    ``reproduce_padding_bug`` reproduces SAFE's pad_rollout_batch bug (actions of a batch all land in its last
    row) in batches of ``bug_batch_size`` episodes; off by default (actions are used correctly).
    """

    key, display = "rnd", "RND"

    def __init__(
        self,
        input_dim: int,
        *,
        net: str = "mlp",
        use_actions: bool = False,
        reduce: str = "sum",
        hidden_dim: int = 256,
        out_dim: int = 128,
        orthogonal: bool = True,
        down_dims: Sequence[int] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        step_embed_dim: int = 128,
        reproduce_padding_bug: bool = False,
        bug_batch_size: int = 32,
        epochs: int = 100,
        lr: float = 1e-4,
        batch_size: int = 512,
        **kwargs: Any,
    ) -> None:
        super().__init__(input_dim, epochs=epochs, lr=lr, batch_size=batch_size, **kwargs)
        if net not in ("mlp", "unet") or reduce not in ("sum", "mean"):
            raise ConfigError(
                f"baseline {self.key}: net must be mlp|unet and reduce sum|mean, found {net!r}, {reduce!r}"
            )
        self.net_kind, self.reduce = net, reduce
        self.needs_actions = net == "unet" or use_actions
        self.use_actions = self.needs_actions
        self.hidden_dim, self.out_dim, self.orthogonal = hidden_dim, out_dim, orthogonal
        self.unet_args = {"down_dims": tuple(down_dims), "kernel_size": kernel_size, "n_groups": n_groups,
                          "step_embed_dim": step_embed_dim}  # fmt: skip
        self._multiple = 2 ** (len(self.unet_args["down_dims"]) - 1)
        self.reproduce_padding_bug, self.bug_batch_size = reproduce_padding_bug, bug_batch_size
        self.action_shape: tuple[int, int] | None = None

    def _actions(self, episodes: Sequence[Episode]) -> list[torch.Tensor]:
        acts = []
        for e in episodes:
            if "actions" not in e:
                raise DataError(f"baseline {self.key}: episode {e['episode_id']!r} carries no action chunks")
            acts.append(torch.as_tensor(e["actions"], dtype=torch.float32))
        if not self.reproduce_padding_bug:
            return acts
        out = []
        for start in range(0, len(acts), self.bug_batch_size):
            group = acts[start : start + self.bug_batch_size]
            flat = safe_pad_actions([a.flatten(1) for a in group], reproduce_bug=True)
            out += [flat[i, : a.shape[0]].view_as(a) for i, a in enumerate(group)]
        return out

    def _inputs(self, episodes):
        data = super()._inputs(episodes)
        if self.use_actions:
            data["a"] = torch.cat(self._actions(episodes), dim=0)
            self.action_shape = tuple(data["a"].shape[1:])  # type: ignore[assignment]
        return data

    def _new_net(self) -> nn.Module:
        if self.net_kind == "mlp":
            d = self.input_dim + (int(np.prod(self.action_shape)) if self.use_actions else 0)
            target, pred = RNDTarget(d, self.hidden_dim, self.out_dim), RNDPredictor(d, self.hidden_dim, self.out_dim)
            if self.orthogonal:
                orthogonal_init(target), orthogonal_init(pred)
        else:
            a_dim = self.action_shape[-1]
            target = UNet1D(a_dim, self.input_dim, cond_predict_scale=True, **self.unet_args)
            pred = UNet1D(a_dim, self.input_dim, cond_predict_scale=True, **self.unet_args)
        for p in target.parameters():
            p.requires_grad_(False)  # the random target is frozen; only the predictor learns
        return _RNDPair(target, pred, self.net_kind, self._multiple)

    def _loss(self, net, batch, gen):
        return S.rnd_error(*net(batch), reduce="mean").mean()

    def _call_scores(self, net, batch):
        return S.rnd_error(*net(batch), reduce=self.reduce)


class _RNDPair(nn.Module):
    """Frozen target + trained predictor; forward gives (prediction, target) on the same inputs."""

    def __init__(self, target: nn.Module, predictor: nn.Module, kind: str, multiple: int) -> None:
        super().__init__()
        self.target, self.predictor, self.kind, self.multiple = target, predictor, kind, multiple

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        if self.kind == "mlp":
            x = batch["x"] if "a" not in batch else torch.cat([batch["x"], batch["a"].flatten(1)], dim=1)
            with torch.no_grad():
                tgt = self.target(x)
            return self.predictor(x), tgt
        a = pad_chunk_length(batch["a"], self.multiple)
        step = torch.zeros(a.shape[0], dtype=torch.long)
        with torch.no_grad():
            tgt = self.target(a, step, batch["x"])
        return self.predictor(a, step, batch["x"]), tgt
