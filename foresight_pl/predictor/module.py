"""ACPredictorModule: trains the action-conditioned predictor of a backbone on rollout clips.

The encoder is frozen (eval mode, no gradients, not in the optimiser); only the predictor learns, with
the V-JEPA 2-AC objective (teacher-forcing L1 + n-step autoregressive rollout L1 against non-affine
layer-normed encoder tokens, specs/vjepa2.md §5.3) and the paper's optimiser (AdamW, wd 0.04 except
biases and norms, linear warm-up then cosine to 0). Also here: the copy-last-frame reference loss, a
callback that records what each rank trained on, and the `foresight cache-tokens` command.
"""

from __future__ import annotations

import hashlib
import json
import math
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lightning.pytorch import Callback, LightningModule, Trainer
from torch import nn

from foresight_pl.backbones.base import Backbone
from foresight_pl.errors import CheckpointError, ConfigError

# --------------------------------------------------------------------------------------------------
# Pure maths: schedule, parameter groups, reference loss
# --------------------------------------------------------------------------------------------------


def warmup_cosine_factor(
    step: int, *, warmup_steps: int, total_steps: int, start_factor: float, final_factor: float = 0.0
) -> float:
    """LR multiplier at optimiser step `step` (0-based): linear start_factor -> 1 over `warmup_steps`,
    then half a cosine from 1 down to `final_factor` at `total_steps` (held there afterwards)."""
    if warmup_steps > 0 and step < warmup_steps:
        return start_factor + (1.0 - start_factor) * step / warmup_steps
    decay_steps = max(1, total_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / decay_steps)
    return final_factor + (1.0 - final_factor) * 0.5 * (1.0 + math.cos(math.pi * progress))


def weight_decay_groups(
    named_parameters: Iterable[tuple[str, nn.Parameter]], weight_decay: float
) -> list[dict[str, Any]]:
    """Two AdamW groups: weight decay on weight matrices, none on biases and 1-D tensors (norms).

    Frozen parameters (requires_grad False) are left out. Each group carries a "name" and the
    parameter "names" so tests and logs can check the split.
    """
    decay, no_decay = [], []
    for name, param in named_parameters:
        if not param.requires_grad:
            continue
        (no_decay if param.ndim <= 1 or name.endswith(".bias") else decay).append((name, param))
    return [
        {"name": "decay", "params": [p for _, p in decay], "names": [n for n, _ in decay],
         "weight_decay": weight_decay},
        {"name": "no_decay", "params": [p for _, p in no_decay], "names": [n for n, _ in no_decay],
         "weight_decay": 0.0},
    ]


def copy_last_losses(targets: torch.Tensor, rollout_steps: int) -> dict[str, torch.Tensor]:
    """The same losses for the predictor that copies the last frame it saw (z_{t+1} = z_t).

    targets (B, T, N, D) layer-normed tokens -> {"loss", "loss_tf", "loss_ar", "loss_ar_steps" (R,)}.
    Teacher forcing copies frame t for t+1; the rollout from frame 0 copies frame 0 for frames 1..R.
    """
    err_tf = (targets[:, :-1] - targets[:, 1:]).abs()
    err_ar = (targets[:, :1] - targets[:, 1 : 1 + rollout_steps]).abs()
    loss_tf, loss_ar = err_tf.mean(), err_ar.mean()
    return {"loss": loss_tf + loss_ar, "loss_tf": loss_tf, "loss_ar": loss_ar,
            "loss_ar_steps": err_ar.mean(dim=(0, 2, 3))}


def state_dict_digest(module: nn.Module) -> str:
    """SHA-1 over the names, shapes, dtypes and bytes of a module's state dict (order-independent of devices)."""
    digest = hashlib.sha1()
    for name, tensor in sorted(module.state_dict().items()):
        t = tensor.detach().cpu().contiguous()
        digest.update(f"{name}:{tuple(t.shape)}:{t.dtype}".encode())
        # bf16 has no numpy dtype: hash the raw bytes through a same-width integer view.
        raw = t.view(torch.int16) if t.dtype in (torch.bfloat16, torch.float16) else t
        digest.update(raw.numpy().tobytes())
    return digest.hexdigest()


# --------------------------------------------------------------------------------------------------
# The LightningModule
# --------------------------------------------------------------------------------------------------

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
            raise ConfigError(f"expected 0 <= start_lr, final_lr <= lr, found start_lr={start_lr}, "
                              f"final_lr={final_lr}, lr={lr}")
        self.backbone = backbone
        self.rollout_steps = rollout_steps
        self.lr, self.start_lr, self.final_lr = lr, start_lr, final_lr
        self.warmup_epochs, self.warmup_steps = warmup_epochs, warmup_steps
        self.weight_decay, self.betas, self.eps = weight_decay, tuple(betas), eps
        self.preprocess_in_workers = preprocess_in_workers
        self.save_encoder = save_encoder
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
    def predictor(self) -> nn.Module:
        """The backbone's trainable AC predictor."""
        return self.backbone.predictor

    def freeze_encoder(self) -> None:
        """No gradients for the encoder; the predictor's unused conditioning encoders are frozen too."""
        self.encoder.requires_grad_(False)
        self.encoder.eval()
        # An encoder that is built but never used (the reference keeps `extrinsics_encoder` for strict
        # checkpoint loading) would get no gradient, which DDP reports as an error.
        for name in _unused_predictor_modules(self.predictor):
            getattr(self.predictor, name).requires_grad_(False)

    def train(self, mode: bool = True) -> ACPredictorModule:
        """Switch the predictor between train and eval; the encoder always stays in eval mode."""
        super().train(mode)
        self.encoder.eval()
        return self

    def load_predictor_weights(self, path: str) -> None:
        """Copy `backbone.predictor.*` weights from a Lightning checkpoint of this module, checking every key."""
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=False)
        except (OSError, RuntimeError) as err:
            raise CheckpointError(f"cannot read predictor checkpoint {path}: {err}") from err
        state = ckpt.get("state_dict") if isinstance(ckpt, dict) else None
        if state is None:
            raise CheckpointError(f"{path} is not a Lightning checkpoint (no 'state_dict' key)")
        prefix = "backbone.predictor."
        found = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
        own = self.predictor.state_dict()
        missing = sorted(set(own) - set(found))
        unexpected = sorted(set(found) - set(own))
        shapes = [f"{k}: checkpoint {tuple(found[k].shape)} vs model {tuple(own[k].shape)}"
                  for k in own if k in found and found[k].shape != own[k].shape]
        if missing or unexpected or shapes:
            raise CheckpointError(
                f"predictor weights in {path} do not match the configured predictor: "
                f"missing {missing[:5]}, unexpected {unexpected[:5]}, shape mismatches {shapes[:5]}"
            )
        self.predictor.load_state_dict(found)

    # ------------------------------------------------------------------ checkpoints
    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Record the encoder's digest; drop its weights when save_encoder is False."""
        checkpoint["encoder_digest"] = state_dict_digest(self.encoder)
        if not self.save_encoder:
            state = checkpoint["state_dict"]
            for key in [k for k in state if k.startswith(ENCODER_PREFIX)]:
                del state[key]

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Re-insert the configured encoder's weights into a predictor-only checkpoint, after checking its digest."""
        state = checkpoint.get("state_dict", {})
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
        if getattr(self.backbone, "use_state", False) and not getattr(dm, "use_state", False):
            raise ConfigError("the backbone conditions on states (use_state: true) but the data module does not "
                              "load them; set data.init_args.use_state: true")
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
        """Teacher-forcing + rollout losses of the predictor, and the clip's targets (B, K, N, D)."""
        targets = self.targets(batch)
        out = predictor_losses(self.backbone, targets, batch["chunks"], batch.get("states"), self.rollout_steps)
        return out, targets

    # ------------------------------------------------------------------ loops
    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        """One optimiser step on a batch of clips; logs the losses and the learning rate."""
        out, _ = self.losses(batch)
        bs = batch["chunks"].shape[0]
        self.log("train/loss", out["loss"], prog_bar=True, on_step=True, on_epoch=True, batch_size=bs)
        self.log("train/loss_tf", out["loss_tf"], on_step=True, on_epoch=True, batch_size=bs)
        self.log("train/loss_ar", out["loss_ar"], on_step=True, on_epoch=True, batch_size=bs)
        self.log("train/lr", self.optimizers().param_groups[0]["lr"], on_step=True, on_epoch=False, batch_size=bs)
        return out["loss"]

    def on_validation_epoch_start(self) -> None:
        """Reset the per-rank sums of the validation metrics."""
        self._val_sums = None

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        """Accumulate clip-weighted sums of the predictor's and the copy-last-frame losses."""
        out, targets = self.losses(batch)
        copy = copy_last_losses(targets, self.rollout_steps)
        row = torch.cat([
            torch.stack([out[m].detach().float() for m in VAL_METRICS]),
            out["loss_ar_steps"].detach().float(),
            torch.stack([copy[m].float() for m in VAL_METRICS]),
            copy["loss_ar_steps"].float(),
        ])
        bs = targets.shape[0]
        weighted = torch.cat([row * bs, torch.tensor([float(bs)], device=row.device)])
        self._val_sums = weighted if self._val_sums is None else self._val_sums + weighted

    def on_validation_epoch_end(self) -> None:
        """Exact clip-weighted means over all ranks (one all-reduce, so uneven per-rank counts are fine)."""
        width = 2 * (len(VAL_METRICS) + self.rollout_steps) + 1
        sums = self._val_sums if self._val_sums is not None else torch.zeros(width, device=self.device)
        sums = self.trainer.strategy.reduce(sums.to(self.device), reduce_op="sum")
        count = sums[-1].clamp_min(1.0)
        means = (sums[:-1] / count).tolist()
        names = [f"val/{m}" for m in VAL_METRICS] + [f"val/err_step{n + 1}" for n in range(self.rollout_steps)]
        names += [f"val/copy_{m}" for m in VAL_METRICS]
        names += [f"val/copy_err_step{n + 1}" for n in range(self.rollout_steps)]
        values = dict(zip(names, means))
        values["val/clips"] = float(sums[-1])
        # Identical on every rank after the reduce: no further syncing needed.
        self.log("val/loss", values.pop("val/loss"), prog_bar=True, sync_dist=False)
        self.log_dict(values, prog_bar=False, sync_dist=False)

    # ------------------------------------------------------------------ optimiser
    def configure_optimizers(self) -> dict[str, Any]:
        """AdamW over the trainable predictor parameters with a per-step warm-up + cosine schedule."""
        groups = weight_decay_groups(self.named_parameters(), self.weight_decay)
        groups = [g for g in groups if g["params"]]
        if any(n.startswith("backbone.encoder.") for g in groups for n in g["names"]):
            raise ConfigError("encoder parameters are trainable; the encoder must stay frozen")
        for g in groups:
            g.pop("names")
        optimizer = torch.optim.AdamW(groups, lr=self.lr, betas=self.betas, eps=self.eps)
        total, warmup = self._schedule_steps()
        self.schedule = {"total_steps": total, "warmup_steps": warmup}
        lam = _ScheduleFactor(warmup, total, self.start_lr / self.lr if self.lr > 0 else 1.0,
                              self.final_lr / self.lr if self.lr > 0 else 0.0)
        scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lam)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step", "frequency": 1}}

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


class _ScheduleFactor:
    """Picklable LambdaLR function (a lambda would break checkpoint pickling of the scheduler state)."""

    def __init__(self, warmup: int, total: int, start_factor: float, final_factor: float) -> None:
        self.warmup, self.total = warmup, total
        self.start_factor, self.final_factor = start_factor, final_factor

    def __call__(self, step: int) -> float:
        return warmup_cosine_factor(step, warmup_steps=self.warmup, total_steps=self.total,
                                    start_factor=self.start_factor, final_factor=self.final_factor)


# --------------------------------------------------------------------------------------------------
# Backbone adapters (the only place that knows how a backbone exposes encoder, predictor and loss)
# --------------------------------------------------------------------------------------------------


def _unused_predictor_modules(predictor: nn.Module) -> list[str]:
    """Conditioning encoders a predictor builds but does not run (the reference's extrinsics encoder)."""
    if getattr(predictor, "extrinsics_encoder", None) is not None and not getattr(predictor, "use_extrinsics", True):
        return ["extrinsics_encoder"]
    return []


def encode_targets(backbone: Backbone, frames: torch.Tensor) -> torch.Tensor:
    """Frozen-encoder targets: frames (B, K, 3, H, W) -> layer-normed tokens (B, K, N, D).

    The Backbone contract is that ``encode`` already returns the training targets (for V-JEPA 2: the
    non-affine layer norm of each frame's tokens, spec §5.2), so nothing is normalised twice here.
    """
    return backbone.encode(frames)


def predictor_losses(
    backbone: Backbone, targets: torch.Tensor, chunks: torch.Tensor, states: torch.Tensor | None, rollout_steps: int
) -> dict[str, torch.Tensor]:
    """V-JEPA 2-AC objective: targets (B, K, N, D), chunks (B, K, Hc, A), states (B, K, S) | None ->
    {"loss", "loss_tf", "loss_ar", "loss_ar_steps" (R,), ...}.

    Uses the backbone's own ``training_losses`` when it has one; any other Backbone gets the same
    objective with ``predict`` as the step function.
    """
    if hasattr(backbone, "training_losses"):
        return backbone.training_losses(targets, chunks, states, rollout_steps=rollout_steps)
    from foresight_pl.backbones.vjepa2.losses import ac_training_losses

    def step(tokens, chunk_prefix, state_prefix, _extrinsics):
        return backbone.predict(tokens, chunk_prefix, state_prefix)

    return ac_training_losses(step, targets, chunks[:, :-1], states, rollout_steps=rollout_steps)


class FramePreprocessor:
    """Picklable V-JEPA 2 frame preprocessing for loader workers: uint8 (K, H, W, 3) -> float (K, 3, s, s)."""

    def __init__(self, size: int, crop_ratio: float = 1.0) -> None:
        self.size, self.crop_ratio = size, crop_ratio

    def __call__(self, frames: np.ndarray) -> torch.Tensor:
        from foresight_pl.backbones.vjepa2.preprocess import preprocess_frames

        return preprocess_frames(torch.from_numpy(np.ascontiguousarray(frames)), self.size, self.crop_ratio)


def frame_preprocessor(backbone: Backbone) -> Any:
    """A small picklable preprocessing callable for the workers (no weights travel), or None.

    A backbone may provide ``worker_preprocessor()``; V-JEPA 2 gets FramePreprocessor; any other backbone
    returns None and its ``preprocess`` runs on the device inside the step.
    """
    if hasattr(backbone, "worker_preprocessor"):
        return backbone.worker_preprocessor()
    from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone

    if isinstance(backbone, VJEPA2Backbone):
        return FramePreprocessor(int(backbone.img_size), float(backbone.crop_ratio))
    return None


# --------------------------------------------------------------------------------------------------
# A callback that records what each rank trained on (DDP tests, debugging)
# --------------------------------------------------------------------------------------------------


class TrainingTrace(Callback):
    """Write ``<dirpath>/rank<r>.json``: clip keys and batches per epoch, LR per step, final weight digest."""

    def __init__(self, dirpath: str) -> None:
        self.dirpath = Path(dirpath)
        self.keys: dict[int, list[str]] = {}
        self.batches: dict[int, int] = {}
        self.lrs: list[tuple[int, float]] = []

    def on_train_batch_start(self, trainer: Trainer, pl_module: LightningModule, batch: Any, batch_idx: int) -> None:
        """Record the clip keys of the batch and the LR its step uses (keyed by epoch: resuming mid-epoch works)."""
        epoch = int(trainer.current_epoch)
        self.keys.setdefault(epoch, []).extend(batch["key"])
        self.batches[epoch] = self.batches.get(epoch, 0) + 1
        self.lrs.append((int(trainer.global_step), float(trainer.optimizers[0].param_groups[0]["lr"])))

    def on_fit_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        """Write this rank's record."""
        self.dirpath.mkdir(parents=True, exist_ok=True)
        epochs = sorted(self.batches)
        record = {
            "rank": trainer.global_rank,
            "world_size": trainer.world_size,
            "global_step": trainer.global_step,
            "epochs": epochs,
            "batches_per_epoch": [self.batches[e] for e in epochs],
            "keys": [self.keys[e] for e in epochs],
            "lrs": self.lrs,
            "predictor_digest": state_dict_digest(pl_module.backbone.predictor),
        }
        (self.dirpath / f"rank{trainer.global_rank}.json").write_text(json.dumps(record))


# --------------------------------------------------------------------------------------------------
# `foresight cache-tokens`: precompute the frozen encoder's targets once
# --------------------------------------------------------------------------------------------------


TOKENS_FORMAT = "foresight-tokens"


def build_backbone_from_config(config: dict[str, Any]) -> Backbone:
    """Instantiate model.init_args.backbone of a predictor config (class_path/init_args), after its seed."""
    from jsonargparse import ArgumentParser
    from lightning.pytorch import seed_everything

    try:
        spec = config["model"]["init_args"]["backbone"]
    except (KeyError, TypeError):
        raise ConfigError("the config has no model.init_args.backbone (is it a configs/predictor/ file?)") from None
    parser = ArgumentParser(exit_on_error=False)
    parser.add_argument("--backbone", type=Backbone)
    namespace = parser.parse_object({"backbone": spec})
    seed = config.get("seed_everything")
    if seed is not None and not isinstance(seed, bool):  # (0 == False, so test the type, not the value)
        # The same seed as `foresight fit` right before instantiation (parsing itself draws random numbers),
        # so a randomly initialised (tiny) encoder is the same one; the cache's digest check confirms it.
        seed_everything(int(seed), verbose=False)
    return parser.instantiate_classes(namespace).backbone


def cache_tokens(
    backbone: Backbone,
    shards: str | Path,
    out_dir: str | Path,
    *,
    batch_frames: int = 64,
    device: str = "cpu",
    overwrite: bool = False,
    backbone_spec: Any = None,
) -> Path:
    """Encode every frame of a rollout shard directory once and write a token cache with the same layout.

    Each call sample keeps its key and gets ``tokens.npy`` (float16 (N, D), the layer-normed encoder
    tokens = the training targets), ``chunk.npy``, ``state.npy`` (if any) and ``meta.json``. The cache has
    the source's index.json (same shards and episodes), its splits.json, and ``tokens.json`` recording the
    encoder's digest so a model with another encoder refuses to train on it.
    """
    import webdataset as wds

    from foresight_pl.data.shards import decode_call, iter_raw_samples, read_index
    from foresight_pl.predictor.datamodule import TOKENS_FILE

    src, out = Path(shards), Path(out_dir)
    index = read_index(src)
    if out.resolve() == src.resolve():
        raise ConfigError(f"the token cache must go to another directory than the rollout shards ({src})")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise ConfigError(f"{out} is not empty; choose an empty directory or pass --overwrite")
    out.mkdir(parents=True, exist_ok=True)
    backbone = backbone.to(device).eval()

    def flush(pending: list[dict[str, Any]], writer: Any) -> None:
        frames = torch.from_numpy(np.stack([c["frame"] for c in pending]))[:, None]  # (n, 1, H, W, 3)
        with torch.no_grad():
            tokens = backbone.encode(backbone.preprocess(frames.to(device)))[:, 0]  # (n, N, D)
        for call, tok in zip(pending, tokens.float().cpu().numpy().astype(np.float16)):
            sample = {"__key__": call["key"], "tokens.npy": tok, "chunk.npy": call["chunk"],
                      "meta.json": {"episode_id": call["episode_id"], "t": call["t"],
                                    "num_calls": call["num_calls"], "label": call["label"]}}
            if call["state"] is not None:
                sample["state.npy"] = call["state"]
            writer.write(sample)
        pending.clear()

    for shard in index.shards:
        path = out / shard.name
        with wds.TarWriter(str(path)) as writer:
            pending: list[dict[str, Any]] = []
            for raw in iter_raw_samples(src / shard.name):
                pending.append(decode_call(raw, index))
                if len(pending) >= batch_frames:
                    flush(pending, writer)
            if pending:
                flush(pending, writer)
        shard.num_bytes = path.stat().st_size
    index.to_path(out)
    if (src / "splits.json").is_file():
        (out / "splits.json").write_bytes((src / "splits.json").read_bytes())
    first = backbone.encode(backbone.preprocess(torch.zeros(1, 1, *index.image_size, 3, dtype=torch.uint8)
                                                .to(device)))
    info = {
        "format": TOKENS_FORMAT,
        "version": 1,
        "source": str(src.resolve()),
        "backbone": backbone_spec if backbone_spec is not None else type(backbone).__qualname__,
        "encoder_digest": state_dict_digest(backbone.encoder),
        "tokens_per_frame": int(first.shape[2]),
        "feature_dim": int(first.shape[3]),
        "dtype": "float16",
    }
    (out / TOKENS_FILE).write_text(json.dumps(info, indent=1) + "\n")
    return out


def cache_tokens_main(argv: Sequence[str] = ()) -> int:
    """`foresight cache-tokens`: precompute the frozen encoder's tokens of a rollout shard directory."""
    import argparse

    import yaml

    parser = argparse.ArgumentParser(
        prog="foresight cache-tokens",
        description="Encode every frame of rollout shards once with the frozen encoder of a predictor config, so "
        "`foresight fit` trains on the cached tokens (--data.shards OUT) without running the encoder.",
    )
    parser.add_argument("--config", required=True, help="predictor config (configs/predictor/*.yaml)")
    parser.add_argument("--shards", help="rollout shard directory (default: data.init_args.shards of the config)")
    parser.add_argument("--out", required=True, help="output directory of the token cache")
    parser.add_argument("--batch-frames", type=int, default=64, help="frames encoded at once (default 64)")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda (default cpu)")
    parser.add_argument("--overwrite", action="store_true", help="write into a non-empty --out")
    args = parser.parse_args(list(argv))
    try:
        config = yaml.safe_load(Path(args.config).read_text())
    except (OSError, yaml.YAMLError) as err:
        raise ConfigError(f"cannot read config {args.config}: {err}") from err
    shards = args.shards or (config.get("data") or {}).get("init_args", {}).get("shards")
    if not shards:
        raise ConfigError("no rollout shards given: pass --shards or set data.init_args.shards in the config")
    backbone = build_backbone_from_config(config)
    out = cache_tokens(backbone, shards, args.out, batch_frames=args.batch_frames, device=args.device,
                       overwrite=args.overwrite, backbone_spec=config["model"]["init_args"]["backbone"])
    print(f"wrote token cache {out} (train with --data.shards {out})")
    return 0
