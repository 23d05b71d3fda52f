"""ACPredictorModule: trains the action-conditioned predictor of a backbone on rollout clips.

The encoder is frozen (eval mode, no gradients, not in the optimiser); only the predictor learns, with
the V-JEPA 2-AC objective (teacher-forcing L1 + n-step autoregressive rollout L1 against non-affine
layer-normed encoder tokens, V-JEPA 2 spec §5.3) and the paper's optimiser (AdamW, wd 0.04 except
biases and norms, linear warm-up then cosine to 0). The maths lives in `schedule.py` and `losses.py`,
the token cache in `tokens.py`, the TrainingTrace callback in `callbacks.py`.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch import LightningModule
from torch import nn

from foresight_pl.backbones.base import Backbone, check_states
from foresight_pl.errors import CheckpointError, ConfigError
from foresight_pl.io.checkpoints import safe_load
from foresight_pl.io.digest import state_dict_digest, tensors_digest
from foresight_pl.predictor.losses import copy_last_losses, encode_targets, predictor_losses
from foresight_pl.predictor.schedule import ScheduleFactor, weight_decay_groups
from foresight_pl.trainer.finite import check_finite_checkpoint, check_finite_loss

VAL_METRICS = ("loss", "loss_tf", "loss_ar")
ENCODER_PREFIX = "backbone.encoder."


class ACPredictorModule(LightningModule):
    """Train a backbone's AC predictor on clips (B, K, ...) from a RolloutDataModule.

    Args:
        backbone: the world model (e.g. ``VJEPA2Backbone`` by class_path); its encoder stays frozen.
        rollout_steps: n of the autoregressive rollout loss (the paper and V-JEPA 2-AC use 2).
        lr: peak learning rate after warm-up.
        start_lr: learning rate at step 0 (linear warm-up from here to `lr`).
        final_lr: learning rate at the last step (cosine from `lr`).
        warmup_epochs: warm-up length in epochs (the paper: 10 of 200); ignored if `warmup_steps` is set.
        warmup_steps: warm-up length in optimiser steps.
        weight_decay: AdamW weight decay of weight matrices (biases and norms get none).
        betas: AdamW betas.
        eps: AdamW epsilon.
        init_from: a Lightning checkpoint of this module whose predictor weights start the training
            (encoder weights in it are ignored); None trains from scratch (or from the backbone's own
            predictor checkpoint).
        preprocess_in_workers: run frame preprocessing in the loader workers (False: on the device).
        save_encoder: keep the frozen encoder's weights in checkpoints. False saves only the predictor
            (a ViT-g encoder is 4 GB per checkpoint): loading then takes the encoder from the backbone's own
            config (its `checkpoint` file) and checks that its digest equals the one recorded at save time.
    """

    def __init__(
        self,
        backbone: Backbone,
        *,
        rollout_steps: int = 2,
        lr: float = 2e-4,
        start_lr: float = 2.5e-5,
        final_lr: float = 0.0,
        warmup_epochs: float = 10.0,
        warmup_steps: int | None = None,
        weight_decay: float = 0.04,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        init_from: str | None = None,
        preprocess_in_workers: bool = True,
        save_encoder: bool = True,
    ) -> None:
        super().__init__()
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*is an instance of `nn.Module`.*")
            self.save_hyperparameters()
        # Under LightningCLI the hparams hold the backbone's config (class_path/init_args), which is what
        # load_from_checkpoint needs; built in Python they would hold the module itself: drop that.
        if isinstance(self.hparams.get("backbone"), nn.Module):
            self.hparams.pop("backbone")
        if rollout_steps < 1:
            raise ConfigError(f"rollout_steps must be >= 1, found {rollout_steps}")
        if not 0 <= start_lr <= lr or not 0 <= final_lr <= lr:
            raise ConfigError(
                f"expected 0 <= start_lr, final_lr <= lr, found start_lr={start_lr}, final_lr={final_lr}, lr={lr}"
            )
        self.backbone = backbone
        self.rollout_steps = rollout_steps
        self.lr, self.start_lr, self.final_lr = lr, start_lr, final_lr
        self.warmup_epochs, self.warmup_steps = warmup_epochs, warmup_steps
        self.weight_decay, self.betas, self.eps = weight_decay, tuple(betas), eps
        self.preprocess_in_workers = preprocess_in_workers
        self.save_encoder = save_encoder
        self.trains_encoder = bool(getattr(backbone, "trains_encoder", False))
        if self.trains_encoder and not save_encoder:
            raise ConfigError(
                f"{type(backbone).__name__} trains its encoder: save_encoder must stay true (nothing else holds it)"
            )
        self.freeze_encoder()
        if init_from is not None:
            self.load_predictor_weights(init_from)
        self._val_sums: torch.Tensor | None = None
        self.schedule: dict[str, int] = {}

    # ------------------------------------------------------------------ frozen encoder
    @property
    def encoder(self) -> nn.Module:
        """The backbone's frozen visual encoder."""
        return self.backbone.encoder

    @property
    def predictor(self) -> nn.Module | None:
        """The backbone's `predictor` module if it has one (V-JEPA 2); contract v2 does not require it."""
        return getattr(self.backbone, "predictor", None)

    def trainable(self) -> list[tuple[str, nn.Parameter]]:
        """The parameters the backbone declares trainable (`parameter_groups`), names relative to the backbone."""
        return [item for group in self.backbone.parameter_groups() for item in group["params"]]

    def freeze_encoder(self) -> None:
        """No gradients for the encoder (unless the backbone trains it); unused conditioning encoders are frozen too."""
        if not self.trains_encoder:
            self.encoder.requires_grad_(False)
            self.encoder.eval()
        # An encoder that is built but never used (the reference keeps `extrinsics_encoder` for strict
        # checkpoint loading) would get no gradient, which DDP reports as an error.
        if self.predictor is not None:
            for name in _unused_predictor_modules(self.predictor):
                getattr(self.predictor, name).requires_grad_(False)

    def train(self, mode: bool = True) -> ACPredictorModule:
        """Switch the predictor between train and eval; the encoder always stays in eval mode."""
        super().train(mode)
        if not self.trains_encoder:
            self.encoder.eval()
        return self

    def load_predictor_weights(self, path: str) -> None:
        """Copy the trained weights from a Lightning checkpoint of this module, checking every key: the
        `backbone.predictor.*` tensors for a backbone with a `predictor` module, else every declared trainable
        parameter (`parameter_groups`)."""
        ckpt = safe_load(path, "init_from predictor checkpoint")  # weights_only=True: cannot run code
        state = ckpt.get("state_dict") if isinstance(ckpt, dict) else None
        if state is None:
            keys = sorted(map(str, ckpt))[:8] if isinstance(ckpt, dict) else type(ckpt).__name__
            raise CheckpointError(f"{path} is not a Lightning checkpoint (no 'state_dict' key; found {keys})")
        if self.predictor is None or self.trains_encoder:
            self._load_trainable(state, path)
            return
        prefix = "backbone.predictor."
        found = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
        own = self.predictor.state_dict()
        missing = sorted(set(own) - set(found))
        unexpected = sorted(set(found) - set(own))
        shapes = [
            f"{k}: checkpoint {tuple(found[k].shape)} vs model {tuple(own[k].shape)}"
            for k in own
            if k in found and found[k].shape != own[k].shape
        ]
        if missing or unexpected or shapes:
            raise CheckpointError(
                f"predictor weights in {path} do not match the configured predictor: "
                f"missing {missing[:5]}, unexpected {unexpected[:5]}, shape mismatches {shapes[:5]}"
            )
        self.predictor.load_state_dict(found)

    def _load_trainable(self, state: dict[str, torch.Tensor], path: str) -> None:
        own = dict(self.trainable())
        found = {k[len("backbone.") :]: v for k, v in state.items() if k[len("backbone.") :] in own}
        missing = sorted(set(own) - set(found))
        shapes = [f"{k}: checkpoint {tuple(v.shape)} vs model {tuple(own[k].shape)}" for k, v in found.items()
                  if v.shape != own[k].shape]  # fmt: skip
        if missing or shapes:
            raise CheckpointError(
                f"trainable weights in {path} do not match the configured backbone ({type(self.backbone).__name__}): "
                f"missing {missing[:5]}, shape mismatches {shapes[:5]}"
            )
        with torch.no_grad():
            for name, value in found.items():
                own[name].copy_(value)

    # ------------------------------------------------------------------ checkpoints
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Record the encoder's digest; drop its weights (and the backbone's other rebuildable frozen weights,
        `frozen_state_prefixes`) when save_encoder is False; refuse non-finite weights."""
        check_finite_checkpoint(checkpoint, self.global_step, "AC predictor")
        checkpoint["encoder_digest"] = state_dict_digest(self.encoder)
        if not self.save_encoder:
            state = checkpoint["state_dict"]
            for key in [k for k in state if k.startswith(ENCODER_PREFIX)]:
                del state[key]
            frozen = self.backbone.frozen_state()
            if frozen:
                checkpoint["frozen_digest"] = tensors_digest(frozen)
                for key in frozen:
                    state.pop(f"backbone.{key}", None)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Re-insert the configured encoder's weights into a predictor-only checkpoint, after checking its digest
        (and the backbone's rebuildable frozen weights, after checking theirs)."""
        state = checkpoint.get("state_dict", {})
        if "frozen_digest" in checkpoint:
            rel = {k[len("backbone.") :]: v for k, v in state.items() if k.startswith("backbone.")}
            before = set(rel)
            self.backbone.restore_frozen_state(rel, checkpoint["frozen_digest"], "this checkpoint")
            state.update({f"backbone.{k}": rel[k] for k in set(rel) - before})
        if any(k.startswith(ENCODER_PREFIX) for k in state):
            return
        digest = state_dict_digest(self.encoder)
        saved = checkpoint.get("encoder_digest")
        if saved is not None and saved != digest:
            raise CheckpointError(
                f"this checkpoint was trained with an encoder of digest {saved}, but the configured encoder has "
                f"digest {digest}: point the backbone's `checkpoint` at the encoder used for training"
            )
        for key, value in self.encoder.state_dict().items():
            state[ENCODER_PREFIX + key] = value

    # ------------------------------------------------------------------ wiring with the data
    def setup(self, stage: str) -> None:
        """Check the data against the backbone before any step, and hand the preprocessing to the workers."""
        dm = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        if dm is None or not hasattr(dm, "check_compatible"):
            return
        dm.check_compatible(
            action_dim=getattr(self.backbone, "action_dim", None),
            chunk_len=getattr(self.backbone, "chunk_len", None),
            where=f"the model's backbone ({type(self.backbone).__name__})",
        )
        state_dim = getattr(self.backbone, "state_dim", None)  # the contract's declaration of states
        if state_dim is not None and not getattr(dm, "use_state", False):
            raise ConfigError(
                f"the backbone ({type(self.backbone).__name__}) declares state_dim={state_dim}, so it conditions "
                "on states, but the data module does not load them; set data.init_args.use_state: true"
            )
        if getattr(dm, "use_tokens", False) and self.trains_encoder:
            raise ConfigError(
                f"{type(self.backbone).__name__} trains its encoder, so a token cache (foresight cache-tokens) cannot "
                "train it; drop data.init_args.use_tokens"
            )
        if getattr(dm, "use_tokens", False):
            self._check_token_cache(dm.tokens_info, dm.shard_dir)
        elif self.preprocess_in_workers:
            dm.set_preprocess(frame_preprocessor(self.backbone))

    def _check_token_cache(self, info: dict[str, Any], where: Path) -> None:
        digest = state_dict_digest(self.encoder)
        if info.get("encoder_digest") != digest:
            raise ConfigError(
                f"the token cache in {where} was written by an encoder with digest {info.get('encoder_digest')} "
                f"({info.get('backbone')}), but the configured encoder has digest {digest}; "
                "re-run `foresight cache-tokens` with this config"
            )

    # ------------------------------------------------------------------ maths of one batch
    def targets(self, batch: dict[str, Any]) -> torch.Tensor:
        """Layer-normed encoder tokens of the clip (B, K, N, D), from the cache or the frozen encoder."""
        if batch.get("tokens") is not None:
            return batch["tokens"].float()
        frames = batch["frames"]
        if frames.dtype == torch.uint8:
            frames = self.backbone.preprocess(frames)
        with torch.no_grad():
            return encode_targets(self.backbone, frames)

    def losses(self, batch: dict[str, Any]) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """The backbone's `training_losses` on the clip ({"loss", *loss_keys}), and its targets (B, K, N, D)."""
        if self.trains_encoder:  # end to end: the backbone encodes the frames itself, with gradients
            frames = self.backbone.model_input(batch["frames"])
            clip = {"frames": frames, "chunks": batch["chunks"], "states": batch.get("states"), "key": batch.get("key")}
            check_states(self.backbone, clip["states"], "predictor training")
            out = predictor_losses(self.backbone, clip, rollout_steps=self.rollout_steps)
            targets = out.get("targets")
            if targets is None:
                raise ConfigError(
                    f"{type(self.backbone).__name__}.training_losses returned no 'targets' (trains_encoder)"
                )
        else:
            targets = self.targets(batch)
            clip = {
                "tokens": targets,
                "chunks": batch["chunks"],
                "states": batch.get("states"),
                "key": batch.get("key"),
            }
            check_states(self.backbone, clip["states"], "predictor training")
            out = predictor_losses(self.backbone, clip, rollout_steps=self.rollout_steps)
        missing = [k for k in ("loss", *self._loss_keys()) if k not in out]
        if missing:
            raise ConfigError(
                f"{type(self.backbone).__name__}.training_losses returned {sorted(out)}, without {missing} "
                f"(its loss_keys are {list(self._loss_keys())})"
            )
        return out, targets

    def _loss_keys(self) -> tuple[str, ...]:
        return tuple(getattr(self.backbone, "loss_keys", ("loss_tf", "loss_ar", "loss_ar_steps")))

    def _scalar_keys(self) -> list[str]:
        """Scalar entries logged as train/<key>, val/<key>: "loss" and the backbone's loss_keys not ending in _steps."""
        return ["loss", *[k for k in self._loss_keys() if not k.endswith("_steps")]]

    def _step_keys(self) -> list[str]:
        """(rollout_steps,) entries logged as val/err_step1..R (the default objective's "loss_ar_steps")."""
        return [k for k in self._loss_keys() if k.endswith("_steps")]

    # ------------------------------------------------------------------ loops
    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        """One optimiser step on a batch of clips; logs the losses and the learning rate."""
        out, _ = self.losses(batch)
        check_finite_loss(out["loss"], self.global_step, batch.get("episode_id"), "AC predictor")
        bs = batch["chunks"].shape[0]
        self.log("train/loss", out["loss"], prog_bar=True, on_step=True, on_epoch=True, batch_size=bs)
        for key in self._scalar_keys()[1:]:
            self.log(f"train/{key}", out[key], on_step=True, on_epoch=True, batch_size=bs)
        self.log("train/lr", self.optimizers().param_groups[0]["lr"], on_step=True, on_epoch=False, batch_size=bs)
        return out["loss"]

    def on_validation_epoch_start(self) -> None:
        """Reset the per-rank sums of the validation metrics."""
        self._val_sums = None

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        """Accumulate clip-weighted sums of the predictor's and the copy-last-frame losses."""
        out, targets = self.losses(batch)
        copy = copy_last_losses(targets, self.rollout_steps)
        row = torch.cat(
            [
                torch.stack([out[m].detach().float() for m in self._scalar_keys()]),
                *[out[m].detach().float().reshape(-1) for m in self._step_keys()],
                torch.stack([copy[m].float() for m in VAL_METRICS]),
                copy["loss_ar_steps"].float(),
            ]
        )
        bs = targets.shape[0]
        weighted = torch.cat([row * bs, torch.tensor([float(bs)], device=row.device)])
        self._val_sums = weighted if self._val_sums is None else self._val_sums + weighted

    def on_validation_epoch_end(self) -> None:
        """Exact clip-weighted means over all ranks (one all-reduce, so uneven per-rank counts are fine)."""
        # The layout is known from the backbone's loss_keys, so a rank without validation clips still
        # contributes a zero row of the right width to the all-reduce.
        scalars, steps = self._scalar_keys(), self._step_keys()
        width = len(scalars) + len(steps) * self.rollout_steps + len(VAL_METRICS) + self.rollout_steps + 1
        sums = self._val_sums if self._val_sums is not None else torch.zeros(width, device=self.device)
        sums = self.trainer.strategy.reduce(sums.to(self.device), reduce_op="sum")
        count = sums[-1].clamp_min(1.0)
        means = (sums[:-1] / count).tolist()
        names = [f"val/{m}" for m in scalars]
        for key in steps:
            prefix = "err_step" if key == "loss_ar_steps" else f"{key}_"
            names += [f"val/{prefix}{n + 1}" for n in range(self.rollout_steps)]
        names += [f"val/copy_{m}" for m in VAL_METRICS]
        names += [f"val/copy_err_step{n + 1}" for n in range(self.rollout_steps)]
        values = dict(zip(names, means))
        values["val/clips"] = float(sums[-1])
        # Identical on every rank after the reduce: no further syncing needed.
        self.log("val/loss", values.pop("val/loss"), prog_bar=True, sync_dist=False)
        self.log_dict(values, prog_bar=False, sync_dist=False)

    # ------------------------------------------------------------------ optimiser
    def configure_optimizers(self) -> dict[str, Any]:
        """AdamW over the backbone's declared parameter groups with a per-step warm-up + cosine schedule.

        Each declared group is split by timm's rule into decayed weight matrices and undecayed biases /
        1-D tensors; a group's own "weight_decay" replaces the module's, its "lr_scale" scales the lr.
        """
        groups = self.optimizer_groups()
        for g in groups:
            g.pop("names")
        optimizer = torch.optim.AdamW(groups, lr=self.lr, betas=self.betas, eps=self.eps)
        total, warmup = self._schedule_steps()
        self.schedule = {"total_steps": total, "warmup_steps": warmup}
        lam = ScheduleFactor(
            warmup,
            total,
            self.start_lr / self.lr if self.lr > 0 else 1.0,
            self.final_lr / self.lr if self.lr > 0 else 0.0,
        )
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lam)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step", "frequency": 1}}

    def optimizer_groups(self) -> list[dict[str, Any]]:
        """AdamW parameter groups (with "name" and parameter "names" for checks) from the declared groups."""
        declared = self.backbone.parameter_groups()
        if not declared:
            raise ConfigError(f"{type(self.backbone).__name__} declares no trainable parameters (parameter_groups)")
        encoder = {id(p) for p in self.encoder.parameters()}
        # timm's split over the whole module, then applied within each declared group.
        decayed = {
            id(p) for g in weight_decay_groups(self, self.weight_decay) if g["name"] == "decay" for p in g["params"]
        }
        out = []
        for g in declared:
            if not self.trains_encoder and any(id(p) in encoder for _, p in g["params"]):
                raise ConfigError("encoder parameters are trainable; the encoder must stay frozen")
            for kind in ("decay", "no_decay"):
                named = [(n, p) for n, p in g["params"] if (id(p) in decayed) == (kind == "decay")]
                if not named:
                    continue
                wd = g.get("weight_decay", self.weight_decay) if kind == "decay" else 0.0
                out.append({
                    "name": kind if len(declared) == 1 else f"{g['name']}/{kind}",
                    "params": [p for _, p in named], "names": [f"backbone.{n}" for n, _ in named],
                    "weight_decay": wd, "lr": self.lr * float(g.get("lr_scale", 1.0)),
                })  # fmt: skip
        return out

    def _schedule_steps(self) -> tuple[int, int]:
        total = int(self.trainer.estimated_stepping_batches)
        if total < 1 or total >= 2**62:
            raise ConfigError("the LR schedule needs a finite length: set trainer.max_epochs or trainer.max_steps")
        if self.warmup_steps is not None:
            warmup = int(self.warmup_steps)
        else:
            per_epoch = self.trainer.num_training_batches
            if not math.isfinite(per_epoch):
                raise ConfigError("warmup_epochs needs a loader with a length; set model.init_args.warmup_steps")
            accumulate = self.trainer.accumulate_grad_batches
            warmup = round(self.warmup_epochs * math.ceil(per_epoch / accumulate))
        if not 0 <= warmup <= total:
            raise ConfigError(f"warm-up of {warmup} steps does not fit in the {total} training steps")
        return total, warmup


def _unused_predictor_modules(predictor: nn.Module) -> list[str]:
    """Conditioning encoders a predictor builds but does not run (the reference's extrinsics encoder)."""
    if getattr(predictor, "extrinsics_encoder", None) is not None and not getattr(predictor, "use_extrinsics", True):
        return ["extrinsics_encoder"]
    return []


def frame_preprocessor(backbone: Backbone) -> Any:
    """The backbone's picklable preprocessing callable for loader workers (no weights travel), or None.

    None means the backbone's ``preprocess`` runs on the device inside the step.
    """
    worker = getattr(backbone, "worker_preprocessor", None)
    return worker() if worker is not None else None
