"""The baseline interface and the shared training loop of the per-call scorers (plain torch, no Lightning).

Every method scores an episode call by call and returns one failure score per call (higher = more likely to
fail). The runner (runner.py) gives it the training episodes — successes only where ``success_only`` — and
calibrates its scores like the heads' (functional band) or with a constant threshold on running-max scores.
Training loops are plain torch: an evaluation runs dozens of fits of tiny nets on in-memory tensors, where a
Lightning Trainer's start-up would dominate.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from foresight_pl.baselines.data import Standardizer, flatten_calls
from foresight_pl.errors import ConfigError, DataError

Episode = dict[str, Any]


def _labels(episodes: Sequence[Episode]) -> torch.Tensor:
    return torch.tensor([float(e["label"]) for e in episodes])


def _val_auroc(scores: list[np.ndarray], episodes: Sequence[Episode]) -> float:
    from foresight_pl.evaluation.metrics import max_scores, roc_auc

    return roc_auc(np.array([int(e["label"]) for e in episodes]), max_scores(scores))


def _batches(n: int, batch_size: int, gen: torch.Generator) -> list[torch.Tensor]:
    return list(torch.randperm(n, generator=gen).split(batch_size))


class Baseline:
    """A baseline detector: ``fit(train, val)`` then ``score(episodes)`` -> per-call scores, one (T_i,) each.

    Class facts used by the runner and the report: ``display`` (row name), ``online`` (scores at call t use
    calls ≤ t only), ``calibration`` ("fcp": the functional band; "max": a constant threshold on the running
    max), ``success_only`` (trains on successful episodes only). ``trained_on`` records the episode ids every
    training step received, so a test can check that success-only methods never saw a failure.
    """

    key: ClassVar[str] = ""
    display: ClassVar[str] = ""
    online: ClassVar[bool] = True
    calibration: ClassVar[str] = "fcp"
    uses_val: ClassVar[bool] = False

    def __init__(self, input_dim: int, *, seed: int = 0, standardize: bool = True) -> None:
        if input_dim < 1:
            raise ConfigError(f"baseline {self.key}: input_dim must be >= 1, found {input_dim}")
        self.input_dim = int(input_dim)
        self.seed = int(seed)
        self.standardize = bool(standardize)
        self.success_only = True
        self.needs_actions = False
        self.trained_on: set[str] = set()
        self.info: dict[str, Any] = {}
        self._std: Standardizer | None = None

    # -- shared helpers --------------------------------------------------------------------------------

    def _record(self, episodes: Sequence[Episode]) -> None:
        if self.success_only:
            bad = [e["episode_id"] for e in episodes if int(e["label"]) != 0]
            if bad:
                raise DataError(
                    f"baseline {self.key} trains on successes only, but was given failure episodes {bad[:5]}"
                )
        self.trained_on.update(str(e["episode_id"]) for e in episodes)

    def _x(self, episode: Episode) -> torch.Tensor:
        x = torch.as_tensor(episode["x"], dtype=torch.float32)
        return self._std(x) if self._std is not None else x

    def _fit_std(self, episodes: Sequence[Episode]) -> None:
        self._std = Standardizer.fit(flatten_calls(episodes).float(), self.standardize)

    def fit(self, train: Sequence[Episode], val: Sequence[Episode] | None = None) -> dict[str, Any]:
        """Train on `train` (and select on `val` where the method does); returns run facts."""
        raise NotImplementedError

    def set_calibration(self, successes: Sequence[Episode]) -> None:
        """Hook before the calibration part is scored (most methods need nothing from it)."""

    def score(self, episodes: Sequence[Episode]) -> list[np.ndarray]:
        """Per-call failure scores: E episodes -> E arrays (T_i,)."""
        raise NotImplementedError

    def save(self, run_dir: Any, bands: Sequence[Any]) -> None:
        """Hook after calibration: write what the online monitor needs into the fold's run folder (most: nothing)."""


def _check_predictors(key: str, predictors: str) -> None:
    if predictors not in ("success", "success_failure"):
        raise ConfigError(f"baseline {key} predictors: expected success or success_failure, found {predictors!r}")


class _PerCall(Baseline):
    """Shared loop of the per-call scorers: minibatches of calls (features, optionally action chunks)."""

    def __init__(
        self,
        input_dim: int,
        *,
        epochs: int,
        lr: float,
        batch_size: int,
        predictors: str = "success",
        seed: int = 0,
        standardize: bool = True,
    ) -> None:
        super().__init__(input_dim, seed=seed, standardize=standardize)
        _check_predictors(self.key, predictors)
        if epochs < 1 or batch_size < 1 or lr <= 0:
            raise ConfigError(
                f"baseline {self.key}: epochs and batch_size must be >= 1 and lr > 0, "
                f"found {epochs}, {batch_size}, {lr}"
            )
        self.epochs, self.lr, self.batch_size = epochs, lr, batch_size
        self.predictors = predictors
        self.success_only = predictors == "success"
        self.nets: dict[str, nn.Module] = {}

    def _inputs(self, episodes: Sequence[Episode]) -> dict[str, torch.Tensor]:
        return {"x": torch.cat([self._x(e) for e in episodes], dim=0)}

    def _new_net(self) -> nn.Module:
        raise NotImplementedError

    def _loss(self, net: nn.Module, batch: dict[str, torch.Tensor], gen: torch.Generator) -> torch.Tensor:
        raise NotImplementedError

    def _call_scores(self, net: nn.Module, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        raise NotImplementedError

    def _train_net(self, episodes: Sequence[Episode], seed: int) -> nn.Module:
        self._record(episodes)
        torch.manual_seed(seed)
        gen = torch.Generator().manual_seed(seed)
        data = self._inputs(episodes)  # first: it fixes the action shape the nets are sized by
        net = self._new_net()
        params = [p for p in net.parameters() if p.requires_grad]
        opt = torch.optim.Adam(params, lr=self.lr)
        n = next(iter(data.values())).shape[0]
        for _ in range(self.epochs):
            net.train()
            for idx in _batches(n, self.batch_size, gen):
                loss = self._loss(net, {k: v[idx] for k, v in data.items()}, gen)
                opt.zero_grad()
                loss.backward()
                opt.step()
        net.eval()
        return net

    def fit(self, train: Sequence[Episode], val: Sequence[Episode] | None = None) -> dict[str, Any]:
        """Fit the success net (and, for SAFE's variant, a failure net); the last epoch is kept."""
        succ = [e for e in train if int(e["label"]) == 0]
        fail = [e for e in train if int(e["label"]) == 1]
        if not succ or (self.predictors == "success_failure" and not fail):
            raise DataError(
                f"baseline {self.key}: needs successful{' and failed' if not self.success_only else ''} training "
                f"episodes, found {len(succ)} successes and {len(fail)} failures"
            )
        self._fit_std(succ)  # statistics of successes only: a success-only method never reads a failure
        self.nets = {"success": self._train_net(succ, self.seed)}
        if self.predictors == "success_failure":
            self.nets["failure"] = self._train_net(fail, self.seed + 1)
        self.info = {"best_val_auroc": None, "epochs": self.epochs, "n_train_calls": sum(len(e["x"]) for e in succ)}
        return self.info

    def score(self, episodes: Sequence[Episode]) -> list[np.ndarray]:
        """Per-call score (success − failure error for SAFE's variant): E episodes -> E arrays (T_i,)."""
        if not self.nets:
            raise ConfigError(f"baseline {self.key}: score() before fit()")
        out = []
        with torch.no_grad():
            for e in episodes:
                data = self._inputs([e])
                s = self._call_scores(self.nets["success"], data)
                if "failure" in self.nets:
                    s = s - self._call_scores(self.nets["failure"], data)
                out.append(s.numpy().astype(np.float64))
        return out
