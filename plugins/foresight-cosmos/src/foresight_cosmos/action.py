"""Action conditioning of the AC model: two MLPs whose outputs are added to the timestep embedding (spec §1.2, §3.2).

The official AC DiT has no action tokens: `action_embedder_B_D` (-> D) is added to the sinusoidal timestep
embedding before its RMSNorm, `action_embedder_B_3D` (-> 3D) to the AdaLN-LoRA embedding. Both are
Linear -> GELU(tanh) -> Linear with the official child names (`fc1`, `activation`, `fc2`), so the released
tensors load key for key. `ActionCosmosEmbedding` subclasses diffusers' `CosmosEmbedding`, so its own
children (`time_proj`, `t_embedder`, `norm`) keep diffusers' names and keys.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Literal

import torch
from diffusers.models.transformers.transformer_cosmos import CosmosEmbedding
from torch import nn

Variant = Literal["chunk", "global"]


class ActionMLP(nn.Module):
    """Linear(in, 4D) -> GELU(tanh) -> Linear(4D, out): (..., in) -> (..., out)."""

    def __init__(self, in_features: int, hidden_features: int, out_features: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features)
        self.activation = nn.GELU(approximate="tanh")
        self.fc2 = nn.Linear(hidden_features, out_features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(..., in) -> (..., out)."""
        return self.fc2(self.activation(self.fc1(x)))


def action_rows(actions: torch.Tensor, variant: Variant, per_latent: int) -> torch.Tensor:
    """Action MLP inputs: (B, Hc, A) -> chunk (B, Hc/per_latent, per_latent*A) or global (B, 1, Hc*A)."""
    b, hc, a = actions.shape
    if variant == "chunk":
        return actions.reshape(b, hc // per_latent, per_latent * a)
    return actions.reshape(b, 1, hc * a)


class ActionCosmosEmbedding(CosmosEmbedding):
    """diffusers' timestep embedding plus the AC model's two action MLPs.

    The DiT calls this module with one sigma per (sample, latent frame), flattened b-major (B*T,). The
    actions for that call are set with :meth:`conditioned`; outside it the module is the plain
    diffusers embedding (zero action embedding), which is what the base Video2World model computes.
    """

    def __init__(self, embedding_dim: int, condition_dim: int, action_in: int, variant: Variant) -> None:
        super().__init__(embedding_dim, condition_dim)
        self.variant = variant
        self.action_embedder_B_D = ActionMLP(action_in, 4 * embedding_dim, embedding_dim)
        self.action_embedder_B_3D = ActionMLP(action_in, 4 * embedding_dim, 3 * embedding_dim)
        self._rows: torch.Tensor | None = None
        self._frames: int | None = None

    @contextmanager
    def conditioned(self, rows: torch.Tensor, num_frames: int) -> Iterator[None]:
        """Condition the DiT calls inside the block on `rows` (B, R, action_in) over `num_frames` latent frames."""
        self._rows, self._frames = rows, num_frames
        try:
            yield
        finally:
            self._rows, self._frames = None, None

    def action_embeddings(self, rows: torch.Tensor, num_frames: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-frame additions: rows (B, R, in) -> (B, T, D), (B, T, 3D).

        chunk: one row per future latent frame, a zero embedding on the conditioning frame 0 (the
        official multiplies by 1 - condition mask). global: one row broadcast to every frame, frame 0 too.
        """
        e_d, e_3d = self.action_embedder_B_D(rows), self.action_embedder_B_3D(rows)
        if self.variant == "chunk":
            zero_d, zero_3d = (
                e_d.new_zeros(e_d.shape[0], 1, e_d.shape[2]),
                e_3d.new_zeros(e_3d.shape[0], 1, e_3d.shape[2]),
            )
            return torch.cat([zero_d, e_d], dim=1), torch.cat([zero_3d, e_3d], dim=1)
        return e_d.expand(-1, num_frames, -1), e_3d.expand(-1, num_frames, -1)

    def forward(self, hidden_states: torch.Tensor, timestep: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """sigma (B*T,) -> temb (B*T, 3D) = adaln_lora, embedded (B*T, D) = RMSNorm(sinusoid + action)."""
        proj = self.time_proj(timestep).type_as(hidden_states)
        temb = self.t_embedder(proj)
        if self._rows is not None:
            e_d, e_3d = self.action_embeddings(self._rows.type_as(proj), self._frames)
            if e_d.shape[0] * e_d.shape[1] != proj.shape[0]:
                raise RuntimeError(
                    f"action embeddings cover {e_d.shape[0]}x{e_d.shape[1]} frames but the DiT embeds "
                    f"{proj.shape[0]} timesteps; call the DiT with a (B, 1, T, 1, 1) timestep"
                )
            proj = proj + e_d.flatten(0, 1)
            temb = temb + e_3d.flatten(0, 1)
        return temb, self.norm(proj)
