"""The baseline detectors: thin stateful shells (fit / score) around the pure functions of scores.py and the
nets of nets.py, trained with plain torch loops (many tiny fits per evaluation; no Lightning start-up each).

Every method scores an episode call by call and returns one failure score per call (higher = more likely to
fail). The runner (runner.py) gives it the training episodes — successes only where ``success_only`` — and
calibrates its scores like the heads' (functional band) or with a constant threshold on running-max scores.
"""

from __future__ import annotations

import copy
import itertools
import math
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from foresight_pl.baselines import scores as S
from foresight_pl.baselines.data import (
    Standardizer,
    flatten_calls,
    pad_chunk_length,
    pad_episodes,
    pseudo_sequence,
    safe_pad_actions,
)
from foresight_pl.baselines.nets import (
    GaussianWorldModel,
    RNDPredictor,
    RNDTarget,
    SafeLSTM,
    SafeMLP,
    UNet1D,
    orthogonal_init,
)
from foresight_pl.errors import ConfigError, DataError

Episode = dict[str, Any]
#: SAFE's sweep grids (its run scripts): learning rate and L2 weight λ_reg.
SAFE_LR_GRID = (1e-5, 3e-5, 1e-4, 3e-4, 1e-3)
SAFE_REG_GRID = (1e-3, 1e-2, 1e-1, 1.0)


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


# -- SAFE ----------------------------------------------------------------------------------------------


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


# -- per-call density / novelty scorers ----------------------------------------------------------------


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


# -- Gauge-style ---------------------------------------------------------------------------------------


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


# -- probes (foresight_pl.baselines.probes, written on the quality branch) -------------------------------


class ProbeBaseline(Baseline):
    """A reference logistic probe of probes.PROBES, fitted on the train part (both classes).

    Fraction probes (25 / 50 / 100 %) read one call located with the episode length: **not online**.
    The standardised per-call probe takes μ_t, σ_t from the calibration successes (set_calibration).
    """

    key, display = "probe", "probe"
    online = True

    def __init__(self, input_dim: int, *, probe: str = "per-call probe, max", C: float = 1.0, **kwargs: Any) -> None:
        from foresight_pl.baselines.probes import PROBES

        super().__init__(input_dim, **kwargs)
        if probe not in PROBES:
            raise ConfigError(f"baseline probe: unknown probe {probe!r}; expected one of {list(PROBES)}")
        self.probe, self.C = probe, float(C)
        self.success_only = False
        self.online = not PROBES[probe][2]  # instance fact: fraction probes look at the end of the episode
        self._train: tuple[list[np.ndarray], np.ndarray] | None = None
        self._calib: list[np.ndarray] | None = None

    def fit(self, train: Sequence[Episode], val: Sequence[Episode] | None = None) -> dict[str, Any]:
        """Keep the training episodes (the probe's Newton solve is deterministic; it runs when scoring)."""
        self._record(train)
        self._train = ([np.asarray(e["x"], dtype=np.float64) for e in train], _labels(train).numpy())
        self.info = {"best_val_auroc": None, "epochs": None, "probe": self.probe, "C": self.C}
        return self.info

    def set_calibration(self, successes: Sequence[Episode]) -> None:
        """Calibration successes for the standardised per-call probe (ignored by the others)."""
        self._calib = [np.asarray(e["x"], dtype=np.float64) for e in successes]

    def score(self, episodes: Sequence[Episode]) -> list[np.ndarray]:
        """Probe score curves: E episodes -> E arrays (T_i,)."""
        from foresight_pl.baselines.probes import run_probe

        if self._train is None:
            raise ConfigError("baseline probe: score() before fit()")
        test = [np.asarray(e["x"], dtype=np.float64) for e in episodes]
        return run_probe(self.probe, *self._train, test, calib_successes=self._calib, C=self.C)


# -- registry ------------------------------------------------------------------------------------------

#: name -> (class, preset keyword arguments). Config `args` override the preset.
BASELINES: dict[str, tuple[type[Baseline], dict[str, Any], str]] = {
    "safe_mlp": (SafeMLPBaseline, {}, "SAFE-MLP"),
    "safe_lstm": (SafeLSTMBaseline, {}, "SAFE-LSTM"),
    "logpzo": (LogpZOBaseline, {}, "FAIL-Detect logpZO"),
    "safe_logpzo": (LogpZOBaseline, {"predictors": "success_failure", "batch_size": 32}, "SAFE logpZO"),
    "rnd_otat": (
        RNDBaseline,
        {"net": "unet", "reduce": "sum", "epochs": 200, "batch_size": 128},
        "FAIL-Detect RND-OtAt",
    ),
    "rnd": (RNDBaseline, {"net": "mlp", "reduce": "sum"}, "RND"),
    "safe_rnd": (
        RNDBaseline,
        {"net": "unet", "reduce": "mean", "predictors": "success_failure", "epochs": 200, "batch_size": 32},
        "SAFE RND",
    ),
    "gauge": (GaugeStyleBaseline, {}, "Gauge-style"),
    "probe_25": (ProbeBaseline, {"probe": "early-call probe (25 %)"}, "Probe @25 % (not online)"),
    "probe_50": (ProbeBaseline, {"probe": "mid-call probe (50 %)"}, "Probe @50 % (not online)"),
    "probe_100": (ProbeBaseline, {"probe": "last-call probe (100 %)"}, "Probe @100 % (not online)"),
    "probe_max": (ProbeBaseline, {"probe": "per-call probe, max"}, "Per-call probe, max"),
    "probe_std_max": (ProbeBaseline, {"probe": "per-call probe, standardised, max"}, "Per-call probe, std. max"),
}


def baseline_names() -> list[str]:
    """Every registered baseline name."""
    return sorted(BASELINES)


def check_baseline_name(name: str) -> None:
    """ConfigError naming the known baselines (and close matches) for an unknown name."""
    if name not in BASELINES:
        import difflib

        close = difflib.get_close_matches(name, BASELINES, n=3)
        hint = f"; did you mean {close}?" if close else ""
        raise ConfigError(f"unknown baseline {name!r}: expected one of {baseline_names()}{hint}")


def create_baseline(name: str, input_dim: int, **kwargs: Any) -> Baseline:
    """Build a registered baseline with its preset, overridden by kwargs."""
    check_baseline_name(name)
    cls, preset, _ = BASELINES[name]
    try:
        return cls(input_dim, **{**preset, **kwargs})
    except TypeError as err:
        raise ConfigError(f"baseline {name!r}: bad arguments {sorted(kwargs)}: {err}") from err


def display_name(name: str) -> str:
    """The row name of a registered baseline (e.g. 'SAFE-MLP')."""
    check_baseline_name(name)
    return BASELINES[name][2]
