"""FailureDetectorModule: trains any registered detector head on trajectory-level labels."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal

import lightning.pytorch as pl
import numpy as np
import torch
import torch.nn.functional as F
from torchmetrics.classification import BinaryAUROC

from foresight_pl.detectors.base import DetectorHead
from foresight_pl.detectors.datamodule import pad_collate
from foresight_pl.detectors.input_transform import InputTransformHead, feature_statistics
from foresight_pl.detectors.smoothing import check_smoothing, smooth_scores
from foresight_pl.errors import ConfigError
from foresight_pl.registry import DETECTORS
from foresight_pl.trainer.finite import check_finite_checkpoint, check_finite_loss

EarlyWeight = Literal["none", "ramp", "decay"]
Optimizer = Literal["adam", "lbfgs"]


def early_detection_weights(
    mask: torch.Tensor,
    label: torch.Tensor,
    kind: EarlyWeight = "ramp",
    ramp_start: float = 0.2,
    ramp_end: float = 0.5,
    decay_gain: float = 5.0,
    decay_rate: float = 3.0,
) -> torch.Tensor:
    """Per-step loss weights over failure rollouts (successes get 1): mask (B, T), label (B,) -> (B, T).

    u = t / (T_i − 1) is the relative position in rollout i.
    ``ramp``: w = ramp_start + (1 − ramp_start)·min(u / ramp_end, 1) — early calls of a failure, which
    often still look like a success, count less; from ``ramp_end`` of the rollout on they count fully.
    ``decay``: w = 1 + decay_gain·exp(−decay_rate·u) — SAFE's optional weighting, pushing scores up early.
    ``none``: w = 1. Weights are renormalised to mean 1 over each failure rollout's real steps, so
    they move emphasis in time without changing a rollout's share of the loss. Padded steps get 0.
    """
    mask_f = mask.to(torch.float32)
    length = mask_f.sum(1, keepdim=True)
    t = torch.arange(mask.shape[1], device=mask.device, dtype=torch.float32)[None, :]
    u = t / (length - 1).clamp(min=1.0)
    if kind == "none":
        w = torch.ones_like(u)
    elif kind == "ramp":
        w = ramp_start + (1.0 - ramp_start) * (u / ramp_end).clamp(max=1.0)
    elif kind == "decay":
        w = 1.0 + decay_gain * torch.exp(-decay_rate * u)
    else:
        raise ConfigError(f"model.early_weight: expected one of ['none', 'ramp', 'decay'], found {kind!r}")
    w = w * mask_f
    w = w / (w.sum(1, keepdim=True) / length.clamp(min=1.0)).clamp(min=1e-12)
    fail = (label > 0.5)[:, None]
    return torch.where(fail, w, mask_f)


def masked_max(scores: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-episode max over real steps: (B, T), (B, T) bool -> (B,)."""
    return scores.masked_fill(~mask, float("-inf")).max(dim=1).values


class FailureDetectorModule(pl.LightningModule):
    """A detector head trained with per-step BCE on the rollout label; validation by ROC-AUC of max scores.

    Args:
        head: name of the head in the ``foresight_pl.detectors`` registry (built in: mlp, lstm,
            transformer; plugins register under the same entry-point group).
        head_kwargs: keyword arguments of the head besides input_dim (hidden_dim, num_layers, ...).
        input_dim: feature width D; None (default) takes it from the datamodule's ``feature_dim`` in
            ``setup`` and records it in the hyper-parameters, so checkpoints reload without a datamodule.
        lr: Adam learning rate (paper: 1e-4).
        weight_decay: L2 regularisation λ as Adam's (coupled) weight decay on weight matrices; biases
            and LayerNorm parameters are not decayed (paper: 1e-2).
        class_balance: weight rollouts by N / (2·n_class) of the training split, so failures and
            successes count equally whatever the success rate.
        early_weight, early_ramp_start, early_ramp_end, early_decay_gain, early_decay_rate: the
            early-detection weighting of failure rollouts, see :func:`early_detection_weights`.
        standardize: standardise every feature with the mean and std of the training split's calls
            (computed in ``setup("fit")``, stored in the head's buffers, so checkpoints and the monitor
            apply them too). Off by default: the paper feeds raw latents.
        call_feature: append the call index t / (median training length) as one more input (online:
            it needs no episode length).
        max_loss_weight: λ in (1 − λ)·per-call loss + λ·BCE(max_t logit_t, y), class-weighted. The
            rollout score is the max over calls, so λ > 0 trains what is evaluated (a failure needs one
            high call, a success none). 0 (default) is the paper's per-call loss.
        optimizer: ``adam`` (paper) or ``lbfgs``: full-batch L-BFGS (strong Wolfe line search) on the
            training loss + (weight_decay / 2)·Σ‖W‖² over the weight matrices, the objective that Adam's
            coupled weight decay descends, solved towards its optimum instead of stopped early. For
            convex heads (binned_linear) that optimum is unique, so the fit no longer depends on which
            epoch a small val split happens to favour (docs/results.md#the-binned_linear-head). Needs every training
            episode in one batch (data.batch_size ≥ training episodes); one epoch = one L-BFGS step; ``lr`` is
            not used (the line search sets the step).
        lbfgs_iterations: L-BFGS iterations (closure evaluations bound ×1.25) per epoch.
        score_smoothing: factor a of a causal EMA over the per-call failure probabilities,
            s̃_t = a·s_t + (1 − a)·s̃_{t−1} (:mod:`foresight_pl.detectors.smoothing`), applied wherever scores
            come out (``score_episodes``, ``predict_step``, the bands, the online monitor); training and the
            val/auroc that selects the epoch are unchanged (they read the per-call score).
            None (default) = the paper's raw per-call score; cpu_small uses 0.3 (docs/results.md#the-band).
    """

    def __init__(
        self,
        head: str = "transformer",
        head_kwargs: dict[str, Any] | None = None,
        input_dim: int | None = None,
        lr: float = 1e-4,
        weight_decay: float = 1e-2,
        class_balance: bool = True,
        early_weight: EarlyWeight = "ramp",
        early_ramp_start: float = 0.2,
        early_ramp_end: float = 0.5,
        early_decay_gain: float = 5.0,
        early_decay_rate: float = 3.0,
        standardize: bool = False,
        call_feature: bool = False,
        max_loss_weight: float = 0.0,
        optimizer: Optimizer = "adam",
        lbfgs_iterations: int = 20,
        score_smoothing: float | None = None,
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        if early_weight not in ("none", "ramp", "decay"):
            raise ConfigError(f"model.early_weight: expected one of ['none', 'ramp', 'decay'], found {early_weight!r}")
        if not 0.0 <= early_ramp_start <= 1.0 or not 0.0 < early_ramp_end <= 1.0:
            raise ConfigError(
                f"model.early_ramp_start must be in [0, 1] and early_ramp_end in (0, 1], "
                f"found {early_ramp_start}, {early_ramp_end}"
            )
        if not 0.0 <= max_loss_weight <= 1.0:
            raise ConfigError(f"model.max_loss_weight: expected a value in [0, 1], found {max_loss_weight}")
        if optimizer not in ("adam", "lbfgs"):
            raise ConfigError(f"model.optimizer: expected 'adam' or 'lbfgs', found {optimizer!r}")
        if lbfgs_iterations < 1:
            raise ConfigError(f"model.lbfgs_iterations: expected a positive integer, found {lbfgs_iterations}")
        check_smoothing(score_smoothing)
        if not (math.isfinite(lr) and lr > 0) or not (math.isfinite(weight_decay) and weight_decay >= 0):
            raise ConfigError(
                f"model.lr must be finite and > 0 and weight_decay finite and >= 0, found {lr}, {weight_decay}"
            )
        DETECTORS.get(head)  # fail early, with "did you mean", on an unknown head name
        self.head: DetectorHead | None = None
        if input_dim is not None:
            self._build(input_dim)
        # (w_success, w_failure); set from the training split in setup("fit"), saved in checkpoints.
        self.register_buffer("class_weights", torch.ones(2))
        self.val_auroc = BinaryAUROC()
        self.test_auroc = BinaryAUROC()
        #: Conformal bands fitted at the end of fit (ConformalCalibration), or read from a checkpoint.
        self.bands: dict[str, Any] | None = None
        # what the head reads: feature kind and the model that made its features (monitor checks both)
        self.features_info: dict[str, Any] | None = None

    # -- construction ----------------------------------------------------------------------------------

    def _build(self, input_dim: int) -> None:
        kwargs = dict(self.hparams.head_kwargs or {})
        if "input_dim" in kwargs:
            raise ConfigError("model.head_kwargs must not contain input_dim; set model.input_dim instead")
        hp = self.hparams
        standardize, call_feature = bool(hp.get("standardize", False)), bool(hp.get("call_feature", False))
        try:
            inner = DETECTORS.create(hp.head, input_dim=int(input_dim) + int(call_feature), **kwargs)
        except TypeError as err:  # an option the head does not take, or a value of the wrong type
            raise ConfigError(f"model.head_kwargs {kwargs} do not fit head {hp.head!r}: {err}") from None
        if standardize or call_feature:
            inner = InputTransformHead(inner, int(input_dim), standardize=standardize, call_feature=call_feature)
        self.head = inner
        self.hparams["input_dim"] = int(input_dim)

    def setup(self, stage: str) -> None:
        """Size the head from the datamodule (if input_dim was not given) and set the class weights."""
        dm = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        dim = getattr(dm, "feature_dim", None)
        if self.head is None:
            if dim is None:
                raise ConfigError(
                    "model.input_dim is not set and the datamodule has no feature_dim to take it from; "
                    "set model.input_dim or use foresight_pl.detectors.datamodule.FeatureDataModule"
                )
            self._build(dim)
        elif dim is not None and dim != self.head.input_dim:
            raise ConfigError(
                f"model.input_dim is {self.head.input_dim} but the datamodule's {getattr(dm, 'kind', '')} "
                f"features have width {dim}"
            )
        if stage == "fit" and hasattr(dm, "episodes"):
            items = dm.episodes("train")
            train = [it["x"] for it in items]
            self._fit_training_statistics(train)
            self._fit_success_statistics(items)
            batch_size = getattr(dm, "batch_size", None)
            if self._lbfgs and batch_size is not None and batch_size < len(train):
                raise ConfigError(
                    f"model.optimizer lbfgs trains on the whole training split in one batch: expected "
                    f"data.batch_size >= {len(train)} training episodes, found {batch_size}"
                )
        if stage == "fit" and self.hparams.class_balance and hasattr(dm, "class_counts"):
            # weighted counts: a down-weighted episode counts as that fraction of one (1 each by default)
            n_succ, n_fail = dm.class_weight_sums("train") if hasattr(dm, "class_weight_sums") else dm.class_counts()
            n = n_succ + n_fail
            self.class_weights.copy_(torch.tensor([n / (2.0 * n_succ), n / (2.0 * n_fail)]))

    def _fit_training_statistics(self, train: list[torch.Tensor]) -> None:
        """Give the head what it takes from the training calls: N × (T_i, D) features (setup("fit") only)."""
        median_length = float(np.median([len(x) for x in train]))
        if hasattr(self.head, "set_statistics"):
            mean, std = feature_statistics(train)
            self.head.set_statistics(mean, std, call_scale=median_length)
        inner = getattr(self.head, "inner", self.head)  # InputTransformHead wraps the registered head
        if hasattr(inner, "set_horizon"):
            # Heads that read the call index (binned_linear) size their stages by a typical training rollout.
            inner.set_horizon(median_length)

    def _fit_success_statistics(self, items: list[dict[str, Any]]) -> None:
        """Per-stage moments of the training successes, for a head that reads its deviation from them
        (binned_linear's success_deviation), in the inputs it sees (after the input transform), each success
        weighted by its loss weight (a train-only rollout of another task counts as detector.train_only_weight)."""
        inner = getattr(self.head, "inner", self.head)
        if not getattr(inner, "success_deviation", False):
            return
        successes = [it for it in items if int(it["label"]) == 0]
        with torch.no_grad():
            calls = []
            for it in successes:
                x = it["x"].to(torch.float32)
                t = torch.arange(len(x))
                calls.append(self.head._transform(x, t) if inner is not self.head else x)
        inner.set_success_statistics(calls, [float(it.get("weight", 1.0)) for it in successes])

    @property
    def _lbfgs(self) -> bool:
        # hparams.get: checkpoints written before the option existed load as Adam fits.
        return self.hparams.get("optimizer", "adam") == "lbfgs"

    def _decayed(self) -> list[torch.nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad and p.ndim >= 2]

    def configure_optimizers(self) -> torch.optim.Optimizer:
        """Adam with L2 (weight_decay) on weight matrices only, or full-batch L-BFGS (see ``optimizer``)."""
        if self._lbfgs:
            iters = int(self.hparams.get("lbfgs_iterations", 20))
            return torch.optim.LBFGS(
                [p for p in self.parameters() if p.requires_grad],
                lr=1.0,  # the line search picks the step
                max_iter=iters,
                history_size=20,
                line_search_fn="strong_wolfe",
            )
        decay = self._decayed()
        no_decay = [p for p in self.parameters() if p.requires_grad and p.ndim < 2]
        return torch.optim.Adam(
            [
                {"params": decay, "weight_decay": self.hparams.weight_decay},
                {"params": no_decay, "weight_decay": 0.0},
            ],
            lr=self.hparams.lr,
        )

    # -- maths -------------------------------------------------------------------------------------------

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Per-step failure logits: (B, T, D), (B, T) -> (B, T)."""
        if self.head is None:
            raise ConfigError("the detector head is not built yet: set model.input_dim or call trainer.fit first")
        return self.head(x, mask)

    def scores(self, logits: torch.Tensor) -> torch.Tensor:
        """Failure scores from logits: sigmoid, then the causal score smoothing if set: (B, T) -> (B, T)."""
        return smooth_scores(torch.sigmoid(logits), self.hparams.get("score_smoothing"))

    def loss(self, logits: torch.Tensor, batch: dict[str, Any]) -> torch.Tensor:
        """Class-weighted mean over rollouts of the (early-weighted) masked mean BCE: (B, T) -> ().

        A batch ``weight`` (B,) (per-episode loss weights) makes it the weighted mean; absent, all are 1."""
        mask, label = batch["mask"], batch["label"].to(logits.dtype)
        hp = self.hparams
        w = early_detection_weights(
            mask,
            label,
            hp.early_weight,
            hp.early_ramp_start,
            hp.early_ramp_end,
            hp.early_decay_gain,
            hp.early_decay_rate,
        )
        bce = F.binary_cross_entropy_with_logits(logits, label[:, None].expand_as(logits), reduction="none")
        per_rollout = (bce * w).sum(1) / mask.sum(1).clamp(min=1)
        lam = float(hp.get("max_loss_weight", 0.0))
        if lam > 0:
            top = masked_max(logits, mask)
            per_rollout = (1.0 - lam) * per_rollout + lam * F.binary_cross_entropy_with_logits(
                top, label, reduction="none"
            )
        weight = batch.get("weight")
        if weight is None:
            return (self.class_weights[label.long()] * per_rollout).mean()
        weight = weight.to(per_rollout)
        return (weight * self.class_weights[label.long()] * per_rollout).sum() / weight.sum()

    # -- loops -------------------------------------------------------------------------------------------

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        """One batch of padded episodes -> loss (with L-BFGS: loss + (weight_decay / 2)·Σ‖W‖²)."""
        loss = self.loss(self(batch["x"], batch["mask"]), batch)
        check_finite_loss(loss, self.global_step, batch.get("episode_id"), "failure detector")
        self.log("train/loss", loss, on_step=False, on_epoch=True, batch_size=len(batch["label"]), sync_dist=True)
        if self._lbfgs and self.hparams.weight_decay > 0:
            # L-BFGS has no weight decay of its own: the L2 term joins the objective it minimises.
            loss = loss + 0.5 * self.hparams.weight_decay * sum((p * p).sum() for p in self._decayed())
        return loss

    def _eval_step(self, batch: dict[str, Any], prefix: str, metric: BinaryAUROC) -> None:
        logits = self(batch["x"], batch["mask"])
        loss = self.loss(logits, batch)
        # Selection reads the unsmoothed per-call score: a smoothed val/auroc peaked after the first L-BFGS step on
        # every fold of the sim sets (an underfit head; docs/results.md#score-smoothing), so smoothing is
        # post-processing.
        metric.update(masked_max(torch.sigmoid(logits), batch["mask"]), batch["label"].long())
        bs = len(batch["label"])
        self.log(f"{prefix}/loss", loss, on_step=False, on_epoch=True, batch_size=bs, sync_dist=True)
        self.log(f"{prefix}/auroc", metric, on_step=False, on_epoch=True, batch_size=bs)

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        """Validation loss and ROC-AUC of the per-episode max score (logged as val/auroc)."""
        self._eval_step(batch, "val", self.val_auroc)

    def test_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        """Test loss and ROC-AUC of the per-episode max score (test/auroc)."""
        self._eval_step(batch, "test", self.test_auroc)

    def predict_step(self, batch: dict[str, Any], batch_idx: int) -> list[dict[str, Any]]:
        """Per-episode scores: one dict per episode with episode_id, label and scores (T_i,) numpy."""
        scores = self.scores(self(batch["x"], batch["mask"])).detach().cpu()
        return [
            {"episode_id": e, "label": int(y), "scores": scores[i, :n].numpy()}
            for i, (e, y, n) in enumerate(zip(batch["episode_id"], batch["label"], batch["length"].tolist()))
        ]

    @torch.no_grad()
    def score_episodes(self, episodes: Sequence[dict[str, Any]], batch_size: int = 64) -> list[np.ndarray]:
        """Failure scores of in-memory episodes (dicts with x (T_i, D)), in eval mode: -> list of (T_i,) float64."""
        was_training = self.training
        self.eval()
        out: list[np.ndarray] = []
        try:
            for start in range(0, len(episodes), batch_size):
                batch = pad_collate(episodes[start : start + batch_size])
                scores = self.scores(self(batch["x"].to(self.device), batch["mask"].to(self.device)))
                scores = scores.to(torch.float64).cpu().numpy()
                out += [scores[i, :n] for i, n in enumerate(batch["length"].tolist())]
        finally:
            self.train(was_training)
        return out

    # -- checkpoints -------------------------------------------------------------------------------------

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Refuse to write a checkpoint of diverged (non-finite) weights: the monitor would never alarm; record
        the feature kind and the model that made the features (the monitor refuses another)."""
        check_finite_checkpoint(checkpoint, self.global_step, "failure detector")
        info = self.features_info or features_info(
            getattr(self._trainer, "datamodule", None) if self._trainer else None
        )
        if info is not None:
            checkpoint["foresight_features"] = info

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Build the head before the weights arrive (input_dim is in the saved hyper-parameters); read bands."""
        if self.head is None:
            dim = checkpoint.get("hyper_parameters", {}).get("input_dim")
            if dim is not None and not (isinstance(dim, float) and math.isnan(dim)):
                self._build(int(dim))
        self.bands = checkpoint.get("foresight_bands")
        self.features_info = checkpoint.get("foresight_features")


def features_info(dm: Any) -> dict[str, Any] | None:
    """{"feature_kind", "backbone"} of a FeatureDataModule (None for another data module): what the head reads
    and the backbone record of the features (its predictor checkpoint's sha256), stored with the detector."""
    index = getattr(dm, "index", None)
    if index is None or not hasattr(dm, "kind"):
        return None
    return {"feature_kind": dm.kind, "backbone": dict(index.backbone)}
