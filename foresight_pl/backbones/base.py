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

from foresight_pl.backbones.checkpoints import load_into, read_checkpoint
from foresight_pl.backbones.objective import ac_training_losses
from foresight_pl.errors import CheckpointError
from foresight_pl.io.digest import tensors_digest


class Backbone(nn.Module, ABC):
    """A frozen visual encoder plus an action-conditioned predictor over policy calls.

    Attributes every implementation sets in ``__init__``:
        feature_dim: width D of the tokens and of the pooled features returned by :meth:`features`.
        action_dim: width A of one action in a chunk.
        chunk_len: number Hc of actions in one chunk.
        state_dim: width S of the proprioceptive state, or None if the backbone ignores states. Not None
            declares that it conditions on states: training and extraction then refuse data without them.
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

    @property
    def pooled_dim(self) -> int:
        """Width of :meth:`pool`'s output (z_h, z_p): feature_dim for the mean over patches."""
        return int(self.feature_dim)

    def encode_frame(self, frame: torch.Tensor) -> torch.Tensor:
        """Encode one new frame per batch item (ring buffers): (B, 3, H, W) or uint8 (B, H, W, 3) -> (B, N, D)."""
        return self.encode(self.model_input(frame[:, None]))[:, 0]

    def features_from_tokens(
        self, tokens: torch.Tensor, chunks: torch.Tensor, states: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """Pooled latents of the last step from encoded tokens: (B, K, N, D), (B, K, H, A) -> 2 x (B, D)."""
        predicted = self.predict(tokens, chunks, states)
        return {"hidden": self.pool(tokens[:, -1:])[:, 0], "predicted": self.pool(predicted[:, -1:])[:, 0]}

    def features(
        self, frames: torch.Tensor, chunks: torch.Tensor, states: torch.Tensor | None = None
    ) -> dict[str, torch.Tensor]:
        """Pooled latents of the last step: (B, K, 3, H, W) or uint8 (B, K, H, W, 3), (B, K, Hc, A) -> 2 x (B, D)."""
        return self.features_from_tokens(self.encode(self.model_input(frames)), chunks, states)

    # -- contract v2: the frame rule, what trains, the objective (docs/plugins.md) -------------------------

    #: True for sampling predictors: ``predict(..., generator=None)`` then draws its noise from a fixed
    #: seed without a generator (so online equals offline) and from the generator when one is given.
    stochastic: bool = False

    #: True for world models trained end to end (LeWM): `encoder` is declared in `parameter_groups`, trains
    #: (train mode, gradients) and `training_losses(batch)` reads the clip's preprocessed "frames"
    #: (B, K, 3, H, W); its returned "targets" (B, K, N, D, detached) serve the copy-last reference.
    trains_encoder: bool = False

    #: Entries `training_losses` returns besides "loss": scalars logged as train/<key> and val/<key>; a key
    #: ending in `_steps` is a (rollout_steps,) vector logged as val/err_step1..R. The default objective's:
    loss_keys: tuple[str, ...] = ("loss_tf", "loss_ar", "loss_ar_steps")

    def model_input(self, frames: torch.Tensor) -> torch.Tensor:
        """The one frame rule: raw uint8 (..., H, W, 3) goes through :meth:`preprocess`; others pass unchanged."""
        return self.preprocess(frames) if frames.dtype == torch.uint8 else frames

    def parameter_groups(self) -> list[dict[str, Any]]:
        """What the predictor training optimises: [{"name", "params": [(name, param), ...]}] (optional keys
        "lr_scale", "weight_decay"). Default: one group "predictor" of every parameter that requires grad
        outside ``encoder``."""
        encoder = {id(p) for p in self.encoder.parameters()}
        params = [(n, p) for n, p in self.named_parameters() if p.requires_grad and id(p) not in encoder]
        return [{"name": "predictor", "params": params}] if params else []

    def training_losses(self, batch: dict[str, Any], *, rollout_steps: int = 2) -> dict[str, torch.Tensor]:
        """The training objective: batch {"tokens" (B, K, N, D), "chunks" (B, K, Hc, A), "states" (B, K, S) | None,
        "key"} -> {"loss" (backpropagated), other 0-d entries (logged as train/<key>, val/<key>), ...}.

        Default: the V-JEPA 2-AC objective (teacher-forcing + rollout L1) with ``predict`` as the step function:
        {"loss", "loss_tf", "loss_ar", "loss_ar_steps" (R,)}.
        """
        return default_training_losses(
            self, batch["tokens"], batch["chunks"], batch.get("states"), rollout_steps=rollout_steps
        )

    def worker_preprocessor(self) -> Callable[[np.ndarray], torch.Tensor] | None:
        """A small picklable callable uint8 (K, H, W, 3) -> model input (K, 3, H', W') for loader workers (no
        weights travel), or None: then ``preprocess`` runs on the device inside the step."""
        return None

    def frozen_state_prefixes(self) -> tuple[str, ...]:
        """State-dict prefixes (relative to the backbone) of frozen weights outside ``encoder`` that the
        backbone rebuilds from its own config (e.g. a 2B DiT under LoRA): with ``save_encoder: false`` they
        stay out of checkpoints like the encoder (declared trainable parameters under them are kept)."""
        return ()

    def frozen_state(self) -> dict[str, torch.Tensor]:
        """The frozen, rebuildable tensors of :meth:`frozen_state_prefixes` (trainable parameters excluded)."""
        prefixes = self.frozen_state_prefixes()
        if not prefixes:
            return {}
        trainable = {n for g in self.parameter_groups() for n, _ in g["params"]}
        return {k: v for k, v in self.state_dict().items() if k.startswith(prefixes) and k not in trainable}

    def restore_frozen_state(self, state: dict[str, torch.Tensor], saved_digest: str | None, where: str) -> None:
        """Fill `state` (backbone-relative names) with this backbone's own frozen tensors that it lacks,
        after checking their digest against the one recorded when the checkpoint was saved."""
        own = {k: v for k, v in self.frozen_state().items() if k not in state}
        if not own:
            return
        digest = tensors_digest(own)
        if saved_digest is not None and saved_digest != digest:
            raise CheckpointError(
                f"{where} was saved without the frozen weights under {list(self.frozen_state_prefixes())} (digest "
                f"{saved_digest}), but the configured backbone's are different (digest {digest}): point the "
                "backbone's checkpoint files at the weights used for training"
            )
        state.update(own)

    def load_trained_weights(self, path: str) -> None:
        """Load the weights a `foresight fit` checkpoint (ACPredictorModule) holds for this backbone, strictly:
        every ``backbone.*`` tensor; the ``backbone.encoder.*`` ones are optional (save_encoder: false drops
        them, the configured encoder is kept). No attribute name is assumed (contract v2)."""
        ckpt = read_checkpoint(path)
        state = ckpt.get("state_dict")
        if not isinstance(state, dict):
            raise CheckpointError(f"{path}: expected a Lightning checkpoint with a 'state_dict', found {sorted(ckpt)}")
        sub = {k[len("backbone.") :]: v for k, v in state.items() if k.startswith("backbone.")}
        if not any(k.startswith("encoder.") for k in sub):
            sub.update({f"encoder.{k}": v for k, v in self.encoder.state_dict().items()})
        self.restore_frozen_state(sub, ckpt.get("frozen_digest"), str(path))
        load_into(self, sub, path, "backbone (saved by `foresight fit`)")


def check_states(backbone: Backbone | Any, states: Any, where: str) -> None:
    """A backbone that declares `state_dim` must get states (B, K, S): ConfigError naming `where` otherwise."""
    from foresight_pl.errors import ConfigError

    if getattr(backbone, "state_dim", None) is not None and states is None:
        raise ConfigError(
            f"{where}: {type(backbone).__name__} declares state_dim={backbone.state_dim} (it conditions on "
            "proprioceptive states) but got no states; load them (data.init_args.use_state: true, rollouts with "
            "state.npy) or build the backbone with state_dim None"
        )


def default_training_losses(
    backbone: Backbone | Any,
    targets: torch.Tensor,
    chunks: torch.Tensor,
    states: torch.Tensor | None,
    *,
    rollout_steps: int = 2,
) -> dict[str, torch.Tensor]:
    """The AC objective of any object with ``predict`` (see :meth:`Backbone.training_losses`)."""

    def step(tokens, chunk_prefix, state_prefix, _extrinsics):
        return backbone.predict(tokens, chunk_prefix, state_prefix)

    return ac_training_losses(step, targets, chunks[:, :-1], states, rollout_steps=rollout_steps)
