"""Gauge-style detector (in the spirit of Ho et al. 2026; specs/baselines.md §5; no public code)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from foresight_pl.baselines import scores as S
from foresight_pl.baselines.base import Baseline, Episode, _batches
from foresight_pl.baselines.data import pad_episodes
from foresight_pl.baselines.nets import GaussianWorldModel
from foresight_pl.errors import ConfigError


class GaugeStyleBaseline(Baseline):
    """Gauge-style (in the spirit of Ho et al. 2026; no public code): a success-only, history-conditioned
    Gaussian world model over the latents; per-call surprise = NLL of z_t given z_<t; the score is its running
    max, thresholded by a constant split-CP threshold on the calibration successes' max scores."""

    key, display = "gauge", "Gauge-style"
    calibration = "max"

    def __init__(
        self,
        input_dim: int,
        *,
        hidden_dim: int = 128,
        epochs: int = 100,
        lr: float = 1e-3,
        batch_size: int = 16,
        seed: int = 0,
        standardize: bool = True,
    ) -> None:
        super().__init__(input_dim, seed=seed, standardize=standardize)
        if epochs < 1 or batch_size < 1 or lr <= 0:
            raise ConfigError(f"baseline gauge: epochs, batch_size >= 1 and lr > 0, found {epochs}, {batch_size}, {lr}")
        self.hidden_dim, self.epochs, self.lr, self.batch_size = hidden_dim, epochs, lr, batch_size
        self.model: GaussianWorldModel | None = None

    def fit(self, train: Sequence[Episode], val: Sequence[Episode] | None = None) -> dict[str, Any]:
        """Fit the world model by Gaussian NLL on successful episodes (last epoch kept)."""
        self._record(train)
        self._fit_std(train)
        torch.manual_seed(self.seed)
        gen = torch.Generator().manual_seed(self.seed)
        self.model = GaussianWorldModel(self.input_dim, self.hidden_dim)
        opt = torch.optim.Adam(self.model.parameters(), lr=self.lr)
        xs = [self._x(e) for e in train]
        for _ in range(self.epochs):
            self.model.train()
            for idx in _batches(len(train), self.batch_size, gen):
                x, mask, _ = pad_episodes([xs[i] for i in idx.tolist()])
                loss = S.masked_mean(S.gaussian_nll(x, *self.model(x)), mask).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()
        self.model.eval()
        self.info = {"best_val_auroc": None, "epochs": self.epochs}
        return self.info

    def score(self, episodes: Sequence[Episode]) -> list[np.ndarray]:
        """Running max of the per-call surprise: E episodes -> E arrays (T_i,)."""
        if self.model is None:
            raise ConfigError("baseline gauge: score() before fit()")
        out = []
        with torch.no_grad():
            for e in episodes:
                x = self._x(e)[None]
                nll = S.gaussian_nll(x, *self.model(x))[0]
                out.append(S.running_max(nll).numpy().astype(np.float64))
        return out
