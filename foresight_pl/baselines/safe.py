"""SAFE (Gu et al. 2025; specs/baselines.md §3): the trained per-call MLP (cumulative score) and LSTM monitors."""

from __future__ import annotations

import copy
import itertools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from foresight_pl.baselines import scores as S
from foresight_pl.baselines.base import Baseline, Episode, _batches, _labels, _val_auroc
from foresight_pl.baselines.data import pad_episodes
from foresight_pl.baselines.nets import SafeLSTM, SafeMLP
from foresight_pl.errors import ConfigError

#: SAFE's sweep grids (its run scripts): learning rate and L2 weight λ_reg.
SAFE_LR_GRID = (1e-5, 3e-5, 1e-4, 3e-4, 1e-3)
SAFE_REG_GRID = (1e-3, 1e-2, 1e-1, 1.0)


class _SafeSequence(Baseline):
    """SAFE's trained monitors (both classes), with class weights, L2 and optional (lr, λ_reg) sweep."""

    uses_val = True

    def __init__(
        self,
        input_dim: int,
        *,
        hidden_dim: int = 256,
        num_layers: int = 2,
        epochs: int = 1000,
        batch_size: int = 512,
        lr: float = 1e-3,
        lambda_reg: float = 1e-2,
        lambda_fail: float = 1.0,
        lambda_succ: float = 1.0,
        select: str = "best_val",
        eval_every: int = 25,
        sweep: bool = False,
        lr_grid: Sequence[float] = SAFE_LR_GRID,
        reg_grid: Sequence[float] = SAFE_REG_GRID,
        seed: int = 0,
        standardize: bool = True,
    ) -> None:
        super().__init__(input_dim, seed=seed, standardize=standardize)
        if select not in ("best_val", "last"):
            raise ConfigError(f"baseline {self.key} select: expected best_val or last, found {select!r}")
        if epochs < 1 or batch_size < 1 or eval_every < 1 or lr <= 0 or lambda_reg < 0:
            raise ConfigError(
                f"baseline {self.key}: epochs, batch_size, eval_every must be >= 1, lr > 0, lambda_reg >= 0; "
                f"found {epochs}, {batch_size}, {eval_every}, {lr}, {lambda_reg}"
            )
        self.success_only = False
        self.hidden_dim, self.num_layers = hidden_dim, num_layers
        self.epochs, self.batch_size, self.eval_every, self.select = epochs, batch_size, eval_every, select
        self.lambda_fail, self.lambda_succ = lambda_fail, lambda_succ
        self.grid = list(itertools.product(lr_grid, reg_grid)) if sweep else [(lr, lambda_reg)]
        self.model: nn.Module | None = None

    def _build(self) -> nn.Module:
        raise NotImplementedError

    def _sequence_loss(self, p: torch.Tensor, mask: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _score_tensor(self, p: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def _score_with(self, model: nn.Module, episodes: Sequence[Episode]) -> list[np.ndarray]:
        out: list[np.ndarray] = []
        model.eval()
        with torch.no_grad():
            for start in range(0, len(episodes), 64):
                x, mask, lengths = pad_episodes([self._x(e) for e in episodes[start : start + 64]])
                s = self._score_tensor(model(x), mask)
                out += [s[i, :n].numpy().astype(np.float64) for i, n in enumerate(lengths)]
        return out

    def _train_one(self, train: Sequence[Episode], val: Sequence[Episode] | None, lr: float, reg: float):
        torch.manual_seed(self.seed)
        gen = torch.Generator().manual_seed(self.seed)
        model = self._build()
        opt = torch.optim.Adam(model.parameters(), lr=lr)
        labels = _labels(train)
        w_succ, w_fail = S.safe_class_weights(labels)
        w_succ, w_fail = w_succ * self.lambda_succ, w_fail * self.lambda_fail
        xs = [self._x(e) for e in train]
        best = (-math.inf, None, 0)
        for epoch in range(1, self.epochs + 1):
            model.train()
            for idx in _batches(len(train), self.batch_size, gen):
                self._record([train[i] for i in idx])
                x, mask, _ = pad_episodes([xs[i] for i in idx.tolist()])
                y = labels[idx]
                per_seq = self._sequence_loss(model(x), mask, y)
                loss = S.weighted_monitor_loss(per_seq, y, w_succ, w_fail) + reg * S.l2_penalty(model)
                opt.zero_grad()
                loss.backward()
                opt.step()
            if val and (epoch % self.eval_every == 0 or epoch == self.epochs):
                auc = _val_auroc(self._score_with(model, val), val)
                keep = self.select == "last" or (not math.isnan(auc) and auc > best[0])
                if keep:
                    best = (auc if not math.isnan(auc) else -math.inf, copy.deepcopy(model.state_dict()), epoch)
        if best[1] is None:  # no validation set: the last epoch
            best = (-math.inf, copy.deepcopy(model.state_dict()), self.epochs)
        model.load_state_dict(best[1])
        return model, best[0], best[2]

    def fit(self, train: Sequence[Episode], val: Sequence[Episode] | None = None) -> dict[str, Any]:
        """Train (per sweep point), keep the epoch/sweep point with the best val ROC-AUC (or the last)."""
        self._fit_std(train)
        results = []
        for lr, reg in self.grid:
            model, auc, epoch = self._train_one(train, val, lr, reg)
            results.append((auc, -len(results), model, epoch, lr, reg))
        auc, _, self.model, epoch, lr, reg = max(results, key=lambda r: (r[0], r[1]))
        self.info = {
            "best_val_auroc": None if not math.isfinite(auc) else float(auc),
            "epochs": epoch,
            "lr": lr,
            "lambda_reg": reg,
            "n_sweep": len(self.grid),
        }
        return self.info

    def score(self, episodes: Sequence[Episode]) -> list[np.ndarray]:
        """Per-call scores of the selected model: E episodes -> E arrays (T_i,)."""
        if self.model is None:
            raise ConfigError(f"baseline {self.key}: score() before fit()")
        return self._score_with(self.model, episodes)


class SafeMLPBaseline(_SafeSequence):
    """SAFE-MLP: per-call MLP probability p(t), score = cumulative sum Σ_{τ≤t} p_τ; SAFE's cumsum losses."""

    key, display = "safe_mlp", "SAFE-MLP"

    def _build(self) -> nn.Module:
        return SafeMLP(self.input_dim, self.hidden_dim, self.num_layers)

    def _sequence_loss(self, p, mask, labels):
        return S.safe_mlp_sequence_loss(S.masked_cumsum(p, mask), mask, labels)

    def _score_tensor(self, p, mask):
        return S.masked_cumsum(p, mask)


class SafeLSTMBaseline(_SafeSequence):
    """SAFE-LSTM: 1-layer LSTM, score p(t) (no cumsum), per-call BCE against the label."""

    key, display = "safe_lstm", "SAFE-LSTM"

    def __init__(self, input_dim: int, *, num_layers: int = 1, lr: float = 3e-4, **kwargs: Any) -> None:
        super().__init__(input_dim, num_layers=num_layers, lr=lr, **kwargs)

    def _build(self) -> nn.Module:
        return SafeLSTM(self.input_dim, self.hidden_dim, self.num_layers)

    def _sequence_loss(self, p, mask, labels):
        return S.safe_lstm_sequence_loss(p, mask, labels)

    def _score_tensor(self, p, mask):
        return p
