"""Shared fixtures: small synthetic rollout-shard sets generated once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest

from foresight_pl.data.synthetic import write_synthetic


@pytest.fixture(scope="session")
def tiny_rollouts(tmp_path_factory) -> Path:
    """Six synthetic episodes at 64 px (seed 0), in two shards of uneven size."""
    out = tmp_path_factory.mktemp("tiny_rollouts") / "rollouts"
    write_synthetic(out, num_episodes=6, seed=0, size=64, max_calls_per_shard=400)
    return out
