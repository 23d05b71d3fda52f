"""The action-conditioned predictor objective of any backbone: teacher-forcing L1 + autoregressive rollout L1.

V-JEPA 2-AC defines it (spec §5.3); nothing in it is specific to V-JEPA 2, so every Backbone gets it through
:meth:`Backbone.training_losses` with its own ``predict`` as the step function.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from foresight_pl.errors import ConfigError

# step_fn(tokens (B, t, N, D), actions (B, t, Da), states (B, t, Ds) | None, extrinsics | None)
#   -> layer-normed predictions (B, t, N, D), output step i predicting frame i+1.
StepFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None], torch.Tensor]


def _prefix(x: torch.Tensor | None, n: int) -> torch.Tensor | None:
    return None if x is None else x[:, :n]


def ac_training_losses(
    step_fn: StepFn,
    targets: torch.Tensor,
    actions: torch.Tensor,
    states: torch.Tensor | None = None,
    extrinsics: torch.Tensor | None = None,
    rollout_steps: int = 2,
) -> dict[str, torch.Tensor]:
    """Teacher-forcing and rollout predictions and L1 losses over a clip of T frames.

    targets (B, T, N, D) layer-normed encoder tokens, actions (B, T-1, Da) (the action taken after each
    of the first T-1 frames), states / extrinsics (B, T, *) or None ->
    {"loss": L_tf + L_ar, "loss_tf", "loss_ar" (scalars), "loss_ar_steps" (rollout_steps,),
     "z_tf" (B, T-1, N, D), "z_ar" (B, rollout_steps, N, D)}.
    Gradients flow through the rollout (no detach), as in the reference.
    """
    b, t = targets.shape[:2]
    if t < 2:
        raise ConfigError(f"a training clip needs at least 2 frames, found {t}")
    if actions.shape[:2] != (b, t - 1):
        raise ConfigError(
            f"expected actions (B={b}, T-1={t - 1}, A) for a {t}-frame clip, found {tuple(actions.shape)}"
        )
    if not 1 <= rollout_steps <= t - 1:
        raise ConfigError(f"rollout_steps must be in [1, T-1={t - 1}] for a {t}-frame clip, found {rollout_steps}")
    # Teacher forcing: every frame but the last, with its action, predicts the next frame.
    z_tf = step_fn(targets[:, :-1], actions, _prefix(states, t - 1), _prefix(extrinsics, t - 1))
    # Rollout: start from the true first frame and the teacher-forced prediction of frame 1, then feed
    # back the predictor's own outputs (ground-truth states, as in the reference).
    z = torch.cat((targets[:, :1], z_tf[:, :1]), dim=1)
    for n in range(1, rollout_steps):
        nxt = step_fn(z, actions[:, : n + 1], _prefix(states, n + 1), _prefix(extrinsics, n + 1))[:, -1:]
        z = torch.cat((z, nxt), dim=1)
    z_ar = z[:, 1:]
    err_tf = (z_tf - targets[:, 1:]).abs()
    err_ar = (z_ar - targets[:, 1 : 1 + rollout_steps]).abs()
    loss_tf = err_tf.mean()
    loss_ar = err_ar.mean()
    return {
        "loss": loss_tf + loss_ar,
        "loss_tf": loss_tf,
        "loss_ar": loss_ar,
        "loss_ar_steps": err_ar.mean(dim=(0, 2, 3)),
        "z_tf": z_tf,
        "z_ar": z_ar,
    }
