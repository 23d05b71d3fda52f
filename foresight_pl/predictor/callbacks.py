"""Callbacks of predictor training: TrainingTrace records what each rank trained on (DDP tests, debugging)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from lightning.pytorch import Callback, LightningModule, Trainer

from foresight_pl.predictor.tokens import trainable_digest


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
            "predictor_digest": trainable_digest(pl_module.backbone),
        }
        (self.dirpath / f"rank{trainer.global_rank}.json").write_text(json.dumps(record))
