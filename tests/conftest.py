"""Shared fixtures: small synthetic rollout-shard sets generated once per test session."""

from __future__ import annotations

import os
from pathlib import Path

# One intra-op thread per process: the tests start many small processes (console script, 2-rank DDP) on
# 2 cores, and oversubscribed OpenMP threads made a tiny training step ~20x slower. Child processes
# inherit this; a value set by the caller wins.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest

from foresight_pl.data.synthetic import write_synthetic


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a test module: on the shared 2-core machine two threads per process run many
    times slower (OMP_NUM_THREADS above only applies when torch is not yet imported, or the caller set it)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def feature_set(tmp_path_factory):
    """make(name, num_episodes, dim, seed) -> (features dir, splits file): synthetic detector features and a
    3-fold 4:2:2 split file of them, in a fresh folder per call."""
    from types import SimpleNamespace

    from foresight_pl.data.splits import make_splits
    from foresight_pl.detectors.synthetic import write_synthetic_features

    def make(name: str, num_episodes: int, dim: int, seed: int) -> tuple[Path, Path]:
        root = tmp_path_factory.mktemp(name)
        index = write_synthetic_features(root / "f", num_episodes=num_episodes, dim=dim, seed=seed)
        episodes = SimpleNamespace(episodes=index.episodes, dataset="toy")
        splits = make_splits(episodes, n_folds=3, seed=0, ratios=(4, 2, 2))
        return root / "f", splits.to_path(root / "splits.json")

    return make


@pytest.fixture(scope="session")
def tiny_rollouts(tmp_path_factory) -> Path:
    """Six synthetic episodes at 64 px (seed 0), in two shards of uneven size."""
    out = tmp_path_factory.mktemp("tiny_rollouts") / "rollouts"
    write_synthetic(out, num_episodes=6, seed=0, size=64, max_calls_per_shard=400)
    return out


@pytest.fixture(scope="session")
def tiny_predictor_checkpoint(tiny_rollouts, tmp_path_factory) -> Path:
    """A real `foresight fit` checkpoint of the tiny AC predictor (a few steps on `tiny_rollouts`)."""
    import subprocess
    import sys

    root = tmp_path_factory.mktemp("tiny_predictor")
    config = Path(__file__).resolve().parents[1] / "configs" / "predictor" / "tiny.yaml"
    cmd = [
        sys.executable,
        "-m",
        "foresight_pl",
        "fit",
        "--config",
        str(config),
        f"--data.init_args.shards={tiny_rollouts}",
        "--trainer.max_steps=4",
        "--trainer.max_epochs=1",
        f"--trainer.default_root_dir={root}",
        f"--trainer.logger.init_args.save_dir={root}",
        f"--trainer.callbacks.init_args.dirpath={root / 'checkpoints'}",
    ]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    return root / "checkpoints" / "last.ckpt"
