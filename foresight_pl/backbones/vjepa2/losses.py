"""The V-JEPA 2-AC training objective (spec §5.3): the non-affine token layer norm; the teacher-forcing +
rollout L1 itself is generic and lives in :mod:`foresight_pl.backbones.objective` (re-exported here)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from foresight_pl.backbones.objective import StepFn, ac_training_losses

__all__ = ["StepFn", "ac_training_losses", "normalize_tokens"]


def normalize_tokens(tokens: torch.Tensor) -> torch.Tensor:
    """The non-affine feature layer norm (eps 1e-5) applied to targets and predictions: (..., D) -> (..., D)."""
    return F.layer_norm(tokens, (tokens.shape[-1],))
