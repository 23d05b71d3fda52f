"""Training stops loudly: NaN data read in a DataLoader worker, a diverging loss, no non-finite checkpoint (issue 12).

Both runs go through `foresight_pl.cli.main` in-process (the console script's code path, minus ~4 s of
interpreter start-up), with the real LightningCLI, Trainer and WebDataset loader workers.
"""

from __future__ import annotations

import io
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from foresight_pl.cli import main as cli_main
from foresight_pl.data.shards import iter_raw_samples, npy_bytes, read_index
from foresight_pl.data.splits import make_splits
from foresight_pl.detectors.synthetic import write_synthetic_features
from foresight_pl.io.checkpoints import nonfinite_tensors, safe_load

ROOT = Path(__file__).resolve().parents[1]


def poison_first_calls(src: Path, dst: Path) -> list[str]:
    """Copy a shard directory, putting a NaN into chunk.npy of every episode's call 0 (same bytes count)."""
    shutil.copytree(src, dst)
    keys = []
    for shard in read_index(dst).shards:
        path = dst / shard.name
        raw = path.read_bytes()
        for sample in iter_raw_samples(path):
            if sample["__key__"].endswith("__00000"):
                chunk = np.load(io.BytesIO(sample["chunk.npy"]))
                chunk[0, 0] = np.nan
                new = npy_bytes(chunk)
                assert len(new) == len(sample["chunk.npy"]) and raw.count(sample["chunk.npy"]) == 1
                raw = raw.replace(sample["chunk.npy"], new)
                keys.append(sample["__key__"])
        path.write_bytes(raw)  # same size: index.json's byte counts still hold
    return keys


def _one_error_line(err: str) -> str:
    lines = [line for line in err.strip().splitlines() if line.startswith("foresight: error:")]
    assert "Traceback" not in err and len(lines) == 1, err[-3000:]
    return lines[0]


def test_nan_chunk_read_in_a_loader_worker_is_one_line_exit_2(tiny_rollouts, tmp_path, capsys):
    bad = tmp_path / "rollouts"
    keys = poison_first_calls(tiny_rollouts, bad)
    run = tmp_path / "run"
    rc = cli_main([
        "fit", "--config", str(ROOT / "configs/predictor/tiny.yaml"), f"--data.shards={bad}",
        "--data.num_workers=1", "--trainer.max_steps=2", "--trainer.logger=false",
        f"--trainer.default_root_dir={run}", f"--trainer.callbacks.init_args.dirpath={run / 'checkpoints'}",
    ])  # fmt: skip
    line = _one_error_line(capsys.readouterr().err)
    assert rc == 2
    assert "chunk.npy: expected finite values, found nan at index [0, 0]" in line
    # names the shard, the key and (spelled out) the episode and call
    assert any(f"key {k}:" in line and f"(episode {k.split('__')[0]}, call 0)" in line for k in keys), line
    assert "shard shard-" in line and "DataLoader worker" not in line
    assert not list(run.rglob("*.ckpt")), "a checkpoint was written from NaN data"


@pytest.fixture(scope="module")
def features(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rel_train_feat")
    index = write_synthetic_features(out, 48, 12, seed=0, min_calls=6, max_calls=10)
    make_splits(SimpleNamespace(episodes=index.episodes, dataset="synthetic"), seed=0).to_path(out)
    return out


def test_diverging_detector_stops_with_step_and_episodes_and_writes_no_nonfinite_checkpoint(features, tmp_path, capsys):
    run = tmp_path / "run"
    rc = cli_main([
        "fit", "--config", str(ROOT / "configs/detector/mlp.yaml"), f"--data.features_dir={features}",
        "--model.init_args.lr=1e35", "--model.init_args.weight_decay=0", "--data.batch_size=4",
        "--trainer.max_epochs=5", "--trainer.logger=false", "--trainer.enable_progress_bar=false",
        f"--trainer.default_root_dir={run}",
    ])  # fmt: skip
    line = _one_error_line(capsys.readouterr().err)
    assert rc == 2
    assert "failure detector: the training loss is" in line and "at step " in line and "episodes " in line, line
    for ckpt in run.rglob("*.ckpt"):
        assert not nonfinite_tensors(safe_load(ckpt)["state_dict"]), f"{ckpt} holds non-finite weights"
    assert not list(run.rglob("bands.json")), "bands were calibrated on a diverged detector"
