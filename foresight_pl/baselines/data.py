"""Input plumbing of the baselines: standardisation, FAIL-Detect's pseudo-sequence, SAFE's action padding,
and the per-call inputs read from rollout shards (action chunks, pooled pixels).

An episode is a dict as FeatureDataModule.episodes() gives it: ``x`` (T, D) float32 tensor, ``label``,
``episode_id``, ``task``, ... ; the runner may add ``actions`` (T, Hc, A).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from foresight_pl.data.shards import iter_episodes
from foresight_pl.errors import ConfigError, DataError
from foresight_pl.features.pixels import pooled_pixels


class Standardizer:
    """Per-dimension z-scoring with statistics of the data a method trains on: (N, D) -> (N, D)."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        self.mean, self.std = mean, std

    @classmethod
    def fit(cls, x: torch.Tensor, enabled: bool = True) -> Standardizer:
        """Mean and std (floored at 1e-6) over rows of x (N, D); identity when disabled."""
        if not enabled:
            return cls(torch.zeros(x.shape[-1]), torch.ones(x.shape[-1]))
        return cls(x.mean(0), x.std(0, unbiased=False).clamp(min=1e-6))

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """(…, D) -> (…, D)."""
        return (x - self.mean) / self.std


def pseudo_sequence(x: torch.Tensor, in_dim: int, multiple: int) -> torch.Tensor:
    """FAIL-Detect's reshape of a flat observation to a sequence: (N, D) -> (N, rows, in_dim).

    Zero-pad D to a multiple of in_dim, then the row count to a multiple of `multiple` (274 -> 28 × 10 with
    in_dim 10 and multiple 4).
    """
    n, d = x.shape
    rows = -(-d // in_dim)
    rows = -(-rows // multiple) * multiple
    out = x.new_zeros(n, rows * in_dim)
    out[:, :d] = x
    return out.view(n, rows, in_dim)


def pad_chunk_length(chunks: torch.Tensor, multiple: int) -> torch.Tensor:
    """Zero-pad action chunks along H to a multiple (UNet down-sampling): (N, H, A) -> (N, H', A)."""
    n, h, a = chunks.shape
    hp = -(-h // multiple) * multiple
    if hp == h:
        return chunks
    out = chunks.new_zeros(n, hp, a)
    out[:, :h] = chunks
    return out


def safe_pad_actions(actions: Sequence[torch.Tensor], reproduce_bug: bool = False) -> torch.Tensor:
    """Pad one batch of per-episode action sequences to (B, T, K) as SAFE's pad_rollout_batch does.

    Fixed (default): row i holds episode i's actions, zeros after its end. With ``reproduce_bug`` SAFE's stale
    index is reproduced: every episode is written into the *last* row in turn (later ones overwrite the first
    T_i calls), all other rows stay zero. actions: B × (T_i, K) -> (B, T, K).
    """
    b = len(actions)
    t = max(int(a.shape[0]) for a in actions)
    out = actions[0].new_zeros(b, t, actions[0].shape[-1])
    for i, a in enumerate(actions):
        row = b - 1 if reproduce_bug else i
        out[row, : a.shape[0]] = a
    return out


def pad_episodes(xs: Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
    """Right-pad episodes with zeros: E × (T_i, D) -> x (E, T, D), mask (E, T) bool, lengths."""
    lengths = [int(x.shape[0]) for x in xs]
    out = xs[0].new_zeros(len(xs), max(lengths), xs[0].shape[-1])
    mask = torch.zeros(len(xs), max(lengths), dtype=torch.bool)
    for i, x in enumerate(xs):
        out[i, : lengths[i]] = x
        mask[i, : lengths[i]] = True
    return out, mask, lengths


def flatten_calls(episodes: Sequence[dict[str, Any]], key: str = "x") -> torch.Tensor:
    """Stack every call of every episode: E × (T_i, …) -> (Σ T_i, …)."""
    return torch.cat([torch.as_tensor(e[key]) for e in episodes], dim=0)


def load_rollout_inputs(
    rollouts: str | Path | None, episode_ids: Sequence[str], *, actions: bool, pixels_grid: int | None, who: str
) -> dict[str, dict[str, np.ndarray]]:
    """Action chunks (T, Hc, A) and/or area-pooled pixels (T, grid²·3) of episodes, read from rollout shards."""
    if rollouts is None:
        need = "action chunks" if actions else "frames for pooled pixels"
        raise ConfigError(f"baseline {who!r} needs {need} from rollout shards; set `rollouts:` in the eval config")

    out: dict[str, dict[str, np.ndarray]] = {}
    for ep in iter_episodes(rollouts, list(episode_ids)):
        item: dict[str, np.ndarray] = {}
        if actions:
            item["actions"] = np.asarray(ep.chunks, dtype=np.float32)
        if pixels_grid:
            item["pixels"] = pooled_pixels(ep.frames, pixels_grid)
        out[ep.episode_id] = item
    missing = sorted(set(episode_ids) - set(out))
    if missing:
        raise DataError(f"rollouts {rollouts}: episodes {missing[:5]} of the feature split are not in the shards")
    return out
