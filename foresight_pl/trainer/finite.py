"""Stop training at the first non-finite loss, and never write a checkpoint with non-finite weights."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch

from foresight_pl.errors import TrainingError
from foresight_pl.io.checkpoints import nonfinite_tensors

SHOW = 5  # episode ids / tensor names an error lists


def _ids(episodes: Sequence[Any] | None) -> str:
    ids = [str(e) for e in (episodes or [])]
    unique = list(dict.fromkeys(ids))
    more = f", ... ({len(unique) - SHOW} more)" if len(unique) > SHOW else ""
    return ", ".join(unique[:SHOW]) + more if unique else "unknown"


def check_finite_loss(loss: torch.Tensor, step: int, episodes: Sequence[Any] | None, what: str) -> None:
    """TrainingError naming the step and the batch's episodes when the scalar `loss` is NaN or infinite."""
    if not bool(torch.isfinite(loss.detach()).all()):
        raise TrainingError(
            f"{what}: the training loss is {float(loss.detach().float()):g} at step {step} on a batch of episodes "
            f"{_ids(episodes)}; training stopped before any checkpoint with non-finite weights was written "
            "(lower the learning rate, check the data with `foresight data validate`, or use 32-true precision)"
        )


def check_finite_checkpoint(checkpoint: Mapping[str, Any], step: int, what: str) -> None:
    """TrainingError instead of saving a checkpoint whose state_dict holds NaN or infinite tensors."""
    bad = nonfinite_tensors(checkpoint.get("state_dict", {}))
    if bad:
        raise TrainingError(
            f"{what}: {len(bad)} weight tensor(s) are non-finite at step {step} ({', '.join(bad[:SHOW])}); "
            "the checkpoint was not written"
        )
