"""The predictor's objective: encoder targets, teacher-forcing + rollout L1, the copy-last-frame reference."""

from __future__ import annotations

from typing import Any

import torch

from foresight_pl.backbones.base import Backbone, default_training_losses


def encode_targets(backbone: Backbone, frames: torch.Tensor) -> torch.Tensor:
    """Frozen-encoder targets: frames (B, K, 3, H, W) -> layer-normed tokens (B, K, N, D).

    The Backbone contract is that ``encode`` already returns the training targets (for V-JEPA 2: the
    non-affine layer norm of each frame's tokens, spec §5.2), so nothing is normalised twice here.
    """
    return backbone.encode(frames)


def predictor_losses(
    backbone: Backbone,
    targets: torch.Tensor | dict[str, Any],
    chunks: torch.Tensor | None = None,
    states: torch.Tensor | None = None,
    rollout_steps: int = 2,
) -> dict[str, torch.Tensor]:
    """The backbone's objective on a clip: {"tokens" (B, K, N, D), "chunks" (B, K, Hc, A), "states"} (contract v2),
    or targets, chunks, states positionally -> {"loss", ...} (the default: "loss_tf", "loss_ar", "loss_ar_steps").

    Calls the backbone's ``training_losses(clip)`` (the Backbone default runs the generic objective with
    ``predict`` as the step function); an object with only ``predict`` gets that default too.
    """
    clip = targets if isinstance(targets, dict) else {"tokens": targets, "chunks": chunks, "states": states}
    if hasattr(backbone, "training_losses"):
        return backbone.training_losses(clip, rollout_steps=rollout_steps)
    return default_training_losses(
        backbone, clip["tokens"], clip["chunks"], clip.get("states"), rollout_steps=rollout_steps
    )


def copy_last_losses(targets: torch.Tensor, rollout_steps: int) -> dict[str, torch.Tensor]:
    """The same losses for the predictor that copies the last frame it saw (z_{t+1} = z_t).

    targets (B, T, N, D) layer-normed tokens -> {"loss", "loss_tf", "loss_ar", "loss_ar_steps" (R,)}.
    Teacher forcing copies frame t for t+1; the rollout from frame 0 copies frame 0 for frames 1..R.
    """
    err_tf = (targets[:, :-1] - targets[:, 1:]).abs()
    err_ar = (targets[:, :1] - targets[:, 1 : 1 + rollout_steps]).abs()
    loss_tf, loss_ar = err_tf.mean(), err_ar.mean()
    return {
        "loss": loss_tf + loss_ar,
        "loss_tf": loss_tf,
        "loss_ar": loss_ar,
        "loss_ar_steps": err_ar.mean(dim=(0, 2, 3)),
    }
