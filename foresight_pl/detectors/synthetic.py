"""Synthetic feature shards for tests and demos: failures drift away from successes after an onset."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from foresight_pl.features.shards import FeatureIndex, write_feature_shards


def synthetic_feature_records(
    num_episodes: int,
    dim: int = 16,
    *,
    seed: int = 0,
    min_calls: int = 12,
    max_calls: int = 30,
    failure_rate: float = 0.5,
    drift: float = 3.0,
    policy_dim: int | None = None,
) -> Iterator[dict[str, Any]]:
    """Episode records with hidden/predicted (T, dim) features (and policy (T, policy_dim) if asked).

    Every call is N(0, I) noise around a per-task offset. A failure has an onset in the first half of
    the episode; from there its features move along one fixed direction, linearly up to `drift` at the
    end. The predicted latent carries the full drift, the hidden one half of it, so a detector on
    `predicted` should separate the classes better (the paper's claim, built in here by construction).
    """
    rng = np.random.default_rng(seed)
    direction = rng.normal(size=dim)
    direction /= np.linalg.norm(direction)
    offsets = rng.normal(scale=0.5, size=(2, dim))
    for i in range(num_episodes):
        T = int(rng.integers(min_calls, max_calls + 1))
        task = i % 2
        label = int(rng.random() < failure_rate)
        onset = int(rng.integers(0, T // 2)) if label else None
        ramp = np.zeros(T)
        if label:
            ramp[onset:] = drift * (np.arange(T - onset) + 1) / (T - onset)
        base = rng.normal(size=(T, dim)) + offsets[task]
        rec: dict[str, Any] = {
            "episode_id": f"syn_{i:05d}",
            "label": label,
            "task": f"task{task}",
            "policy": "synthetic",
            "exec_horizon": 4,
            "failure_onset": onset,
            "predicted": (base + ramp[:, None] * direction).astype(np.float32),
            "hidden": (base + 0.5 * ramp[:, None] * direction + 0.3 * rng.normal(size=(T, dim))).astype(np.float32),
        }
        if policy_dim:
            rec["policy_features"] = rng.normal(size=(T, policy_dim)).astype(np.float32)
        yield rec


def write_synthetic_features(out_dir: str | Path, num_episodes: int, dim: int = 16, **kwargs: Any) -> FeatureIndex:
    """Write :func:`synthetic_feature_records` as feature shards; returns the index."""
    return write_feature_shards(
        synthetic_feature_records(num_episodes, dim, **kwargs),
        out_dir,
        backbone_info={"name": "synthetic", "preset": "none", "checkpoint_hash": None},
        max_episodes_per_shard=32,
    )
