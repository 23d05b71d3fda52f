"""World-model feature extraction: a backbone over whole episodes -> z_h(t), z_p(t) for every policy call.

For call t the hidden latent z_h(t) is the pooled encoder latent of frame t, and the predicted latent
z_p(t) is the pooled prediction after chunk A_t with the last K calls (t-K+1 .. t) as context; early
calls use the shorter window 0 .. t (paper §4.2). The online FailureMonitor computes exactly the same
windows one call at a time.
"""

from __future__ import annotations

import numpy as np
import torch

from foresight_pl.backbones.base import Backbone
from foresight_pl.errors import DataError


def _as_tensor(x: np.ndarray | torch.Tensor | None) -> torch.Tensor | None:
    if x is None:
        return None
    return torch.as_tensor(np.ascontiguousarray(x)) if isinstance(x, np.ndarray) else x


@torch.no_grad()
def encode_episode(backbone: Backbone, frames: np.ndarray | torch.Tensor, frames_per_batch: int = 64) -> torch.Tensor:
    """Encoder tokens of every frame of an episode: uint8 (T, H, W, 3) -> (T, N, D)."""
    frames = _as_tensor(frames)
    if frames.ndim != 4:
        raise DataError(f"expected frames (T, H, W, 3), found shape {tuple(frames.shape)}")
    step = frames_per_batch
    # The frame rule of the Backbone contract: raw uint8 frames go through `preprocess` before `encode`.
    return torch.cat(
        [backbone.encode(backbone.model_input(frames[i : i + step][None]))[0] for i in range(0, len(frames), step)]
    )


@torch.no_grad()
def predicted_latents(
    backbone: Backbone,
    tokens: torch.Tensor,
    chunks: np.ndarray | torch.Tensor,
    states: np.ndarray | torch.Tensor | None = None,
    windows_per_batch: int = 32,
) -> torch.Tensor:
    """Pooled z_p(t) for every call from encoded tokens: (T, N, D), chunks (T, Hc, A), states (T, S) -> (T, D).

    Windows [t-K+1, t] of full length K are batched. For t < K-1 the window is [0, t]; because the
    predictor is step-causal and positions start at 0 in every window, step t of the first window
    [0, K-1] is exactly that prediction, so one forward pass covers all early calls.
    """
    chunks = _as_tensor(chunks).to(device=tokens.device)
    states = _as_tensor(states)
    states = None if states is None else states.to(device=tokens.device)
    t_total = tokens.shape[0]
    if chunks.shape[0] != t_total or (states is not None and states.shape[0] != t_total):
        raise DataError(
            f"expected one chunk{' and state' if states is not None else ''} per frame (T={t_total}), "
            f"found chunks {tuple(chunks.shape)}" + ("" if states is None else f", states {tuple(states.shape)}")
        )
    k = min(backbone.context_len, t_total)
    out = torch.empty(t_total, tokens.shape[-1], dtype=tokens.dtype, device=tokens.device)

    def run(starts: list[int]) -> torch.Tensor:
        idx = torch.tensor(starts, device=tokens.device)[:, None] + torch.arange(k, device=tokens.device)
        st = None if states is None else states[idx]
        return backbone.pool(backbone.predict(tokens[idx], chunks[idx], st))  # (W, k, D)

    first = run([0])[0]
    out[: k - 1] = first[: k - 1]
    starts = list(range(0, t_total - k + 1))
    for i in range(0, len(starts), windows_per_batch):
        batch = starts[i : i + windows_per_batch]
        out[torch.tensor(batch) + k - 1] = run(batch)[:, -1]
    return out


@torch.no_grad()
def extract_episode_features(
    backbone: Backbone,
    frames: np.ndarray | torch.Tensor,
    chunks: np.ndarray | torch.Tensor,
    states: np.ndarray | torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Per-call latents of one episode: frames (T, H, W, 3), chunks (T, Hc, A) -> {"hidden", "predicted"}: (T, D)."""
    tokens = encode_episode(backbone, frames)
    return {"hidden": backbone.pool(tokens), "predicted": predicted_latents(backbone, tokens, chunks, states)}
