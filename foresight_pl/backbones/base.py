"""The Backbone interface every world model (built in or plugin) implements.

A backbone maps the observations and action chunks of a window of K policy calls to latents:

* ``encode(frames (B, K, 3, H, W)) -> tokens (B, K, N, D)``: the frozen visual encoder, one frame per step;
* ``predict(tokens, chunks (B, K, Hc, A), states (B, K, S) | None) -> (B, K, N, D)``: output step k is the
  predicted latent of the observation *after* executing chunk k, given steps <= k only (causal);
* ``features(frames, chunks, states) -> {"hidden": (B, D), "predicted": (B, D)}``: patch-pooled latents of
  the *last* step of the window (the encoder latent of the last frame, and the prediction after the last
  chunk).

Plugin authors implement ``encode`` and ``predict``, set the attributes listed on :class:`Backbone`, and
override :meth:`Backbone.tiny_for_tests` so that the shared contract test
(:func:`foresight_pl.testing.check_backbone_contract`) can build a small instance. Everything else
(``pool``, ``encode_frame``, ``features_from_tokens``, ``features``) has a default built on those two.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import nn


class Backbone(nn.Module, ABC):
    """A frozen visual encoder plus an action-conditioned predictor over policy calls.

    Attributes every implementation sets in ``__init__``:
        feature_dim: width D of the tokens and of the pooled features returned by :meth:`features`.
        action_dim: width A of one action in a chunk.
        chunk_len: number Hc of actions in one chunk.
        state_dim: width S of the proprioceptive state, or None if the backbone ignores states.
        context_len: number K of policy calls the predictor is meant to see at once (the window).
        image_size: (H, W) of the preprocessed frames :meth:`encode` expects.
        tokens_per_frame: number N of tokens one frame is encoded to.
        encoder: the frozen ``nn.Module`` (no gradients, always in eval mode).
    """

    feature_dim: int
    action_dim: int
    chunk_len: int
    state_dim: int | None
    context_len: int
    image_size: tuple[int, int]
    tokens_per_frame: int
    encoder: nn.Module

    @abstractmethod
    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        """Encode preprocessed frames, one per step: (B, K, 3, H, W) -> (B, K, N, D)."""

    @abstractmethod
    def predict(self, tokens: torch.Tensor, chunks: torch.Tensor, states: torch.Tensor | None = None) -> torch.Tensor:
        """Predict the latent after each chunk: (B, K, N, D), (B, K, H, A), (B, K, S) -> (B, K, N, D)."""

    @classmethod
    def tiny_for_tests(cls) -> Backbone:
        """A small, fast instance for the contract test and CPU smoke runs; plugins must override this."""
        raise NotImplementedError(f"{cls.__qualname__} does not define tiny_for_tests()")

    def preprocess(self, frames: torch.Tensor) -> torch.Tensor:
        """Raw uint8 frames (B, K, H, W, 3) -> model input (B, K, 3, H', W'); the default only permutes/scales."""
        return frames.permute(0, 1, 4, 2, 3).float().div(255.0)

    def pool(self, tokens: torch.Tensor) -> torch.Tensor:
        """Mean over patches: (B, K, N, D) -> (B, K, D)."""
        return tokens.mean(dim=-2)

    def encode_frame(self, frame: torch.Tensor) -> torch.Tensor:
        """Encode one new frame per batch item (for a ring buffer of tokens): (B, 3, H, W) -> (B, N, D)."""
        return self.encode(frame[:, None])[:, 0]

    def features_from_tokens(
        self, tokens: torch.Tensor, chunks: torch.Tensor, states: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """Pooled latents of the last step from encoded tokens: (B, K, N, D), (B, K, H, A) -> 2 x (B, D)."""
        predicted = self.predict(tokens, chunks, states)
        return {"hidden": self.pool(tokens[:, -1:])[:, 0], "predicted": self.pool(predicted[:, -1:])[:, 0]}

    def features(
        self, frames: torch.Tensor, chunks: torch.Tensor, states: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """Pooled latents of the last step: (B, K, 3, H, W), (B, K, H, A) -> {"hidden", "predicted"}: (B, D)."""
        return self.features_from_tokens(self.encode(frames), chunks, states)

    # -- training and loading hooks (defaults work for any backbone; V-JEPA 2 overrides them) ---------------

    def training_losses(
        self, targets: torch.Tensor, chunks: torch.Tensor, states: torch.Tensor | None = None, *, rollout_steps: int = 2
    ) -> dict[str, torch.Tensor]:
        """AC objective: targets (B, K, N, D), chunks (B, K, Hc, A), states (B, K, S) | None ->
        {"loss", "loss_tf", "loss_ar", "loss_ar_steps" (R,), ...}, with ``predict`` as the step function."""
        return default_training_losses(self, targets, chunks, states, rollout_steps=rollout_steps)

    def worker_preprocessor(self) -> Callable[[np.ndarray], torch.Tensor] | None:
        """A small picklable callable uint8 (K, H, W, 3) -> model input (K, 3, H', W') for loader workers (no
        weights travel), or None: then ``preprocess`` runs on the device inside the step."""
        return None

    def load_trained_weights(self, path: str) -> None:
        """Load the weights a `foresight fit` checkpoint (ACPredictorModule) holds for this backbone, strictly:
        its ``backbone.predictor.*`` tensors, and ``backbone.encoder.*`` when the encoder was saved too."""
        from foresight_pl.backbones.checkpoints import load_into, read_checkpoint
        from foresight_pl.errors import CheckpointError

        ckpt = read_checkpoint(path)
        state = ckpt.get("state_dict")
        if not isinstance(state, dict):
            raise CheckpointError(f"{path}: expected a Lightning checkpoint with a 'state_dict', found {sorted(ckpt)}")
        for part in ("predictor", "encoder"):
            prefix = f"backbone.{part}."
            sub = {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}
            if sub or part == "predictor":  # the encoder is optional (save_encoder: false drops it)
                load_into(getattr(self, part), sub, path, f"{part} (saved by `foresight fit`)")


def default_training_losses(
    backbone: Backbone | Any,
    targets: torch.Tensor,
    chunks: torch.Tensor,
    states: torch.Tensor | None,
    *,
    rollout_steps: int = 2,
) -> dict[str, torch.Tensor]:
    """The AC objective of any object with ``predict`` (see :meth:`Backbone.training_losses`)."""
    from foresight_pl.backbones.objective import ac_training_losses

    def step(tokens, chunk_prefix, state_prefix, _extrinsics):
        return backbone.predict(tokens, chunk_prefix, state_prefix)

    return ac_training_losses(step, targets, chunks[:, :-1], states, rollout_steps=rollout_steps)
