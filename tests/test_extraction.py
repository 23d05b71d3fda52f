"""`foresight extract`: console script, 2-rank DDP writes every episode once, resume skips, errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone
from foresight_pl.data.shards import iter_episodes, read_index
from foresight_pl.errors import CheckpointError
from foresight_pl.extraction import FeatureExtractor
from foresight_pl.features import extract_episode_features
from foresight_pl.features_io import iter_feature_episodes, read_feature_index

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "extract" / "tiny.yaml"


def _extract(shards: Path, out: Path, *extra: str, timeout: float = 300) -> subprocess.CompletedProcess:
    cmd = [
        sys.executable, "-m", "foresight_pl", "extract", "--config", str(CONFIG),
        f"--data.init_args.shards={shards}", f"--trainer.callbacks.init_args.out_dir={out}",
        "--trainer.enable_progress_bar=false", *extra,
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_ddp_extraction_writes_every_episode_once_and_resume_skips(tiny_rollouts, tmp_path):
    out = tmp_path / "features"
    result = _extract(tiny_rollouts, out, "--trainer.devices=2", "--trainer.strategy=ddp")
    assert result.returncode == 0, result.stderr[-3000:]
    index = read_feature_index(out)
    expected = read_index(tiny_rollouts).episode_ids
    written = [row.episode_id for row in index.episodes]
    assert sorted(written) == sorted(expected) and len(written) == len(set(written))
    # Each rank wrote its own part, and the two parts are disjoint and round-robin.
    parts = sorted(out.glob("*.part.json"))
    assert [p.name for p in parts] == ["features-run000-rank00.part.json", "features-run000-rank01.part.json"]
    per_rank = [[e["episode_id"] for e in json.loads(p.read_text())["episodes"]] for p in parts]
    assert per_rank == [expected[0::2], expected[1::2]]
    assert index.backbone["preset"] == "tiny" and index.feature_dims["predicted"] == 96

    # Stored features equal an in-process extraction with the same (seeded) backbone, to float16 precision.
    torch.manual_seed(0)
    backbone = VJEPA2Backbone(preset="tiny", predictor_preset="tiny", action_dim=4, chunk_len=8,
                              context_len=8, img_size=64).eval()
    episode = next(iter_episodes(tiny_rollouts, [expected[1]]))
    ref = extract_episode_features(backbone, episode.frames, episode.chunks, episode.states)
    stored = next(iter_feature_episodes(out, [expected[1]]))
    assert stored["label"] == episode.label and stored["num_calls"] == episode.num_calls
    for kind in ("hidden", "predicted"):
        np.testing.assert_allclose(stored["features"][kind], ref[kind].numpy(), atol=2e-3, rtol=2e-3)

    # A second run finds everything done: nothing new is written and the index is unchanged.
    again = _extract(tiny_rollouts, out)
    assert again.returncode == 0, again.stderr[-3000:]
    assert f"skipping {len(expected)} episodes" in again.stdout
    assert sorted(r.episode_id for r in read_feature_index(out).episodes) == sorted(expected)
    assert len(list(out.glob("*.tar"))) == len(index.shards)


def test_resume_after_partial_extraction_adds_only_missing_episodes(tiny_rollouts, tmp_path):
    out = tmp_path / "features"
    ids = read_index(tiny_rollouts).episode_ids
    first = _extract(tiny_rollouts, out, "--trainer.limit_predict_batches=2")
    assert first.returncode == 0, first.stderr[-3000:]
    assert [r.episode_id for r in read_feature_index(out).episodes] == ids[:2]
    second = _extract(tiny_rollouts, out)
    assert second.returncode == 0, second.stderr[-3000:]
    assert "skipping 2 episodes" in second.stdout
    rows = read_feature_index(out).episodes
    assert sorted(r.episode_id for r in rows) == sorted(ids) and len(rows) == len(ids)


def test_mismatched_predictor_checkpoint_is_a_clear_error(tmp_path):
    small = VJEPA2Backbone(preset="tiny", predictor_preset="tiny", action_dim=3, chunk_len=8)
    ckpt = tmp_path / "pred.ckpt"
    torch.save({"state_dict": {f"backbone.predictor.{k}": v for k, v in small.predictor.state_dict().items()}}, ckpt)
    target = VJEPA2Backbone(preset="tiny", predictor_preset="tiny", action_dim=4, chunk_len=8)
    with pytest.raises(CheckpointError, match=r"pred\.ckpt.*action_encoder"):
        FeatureExtractor(target, predictor_checkpoint=str(ckpt))
    result = _extract(tmp_path, tmp_path / "f", f"--model.init_args.predictor_checkpoint={ckpt}")
    assert result.returncode == 2
    assert "foresight: error:" in result.stderr and "Traceback" not in result.stderr


def test_extraction_with_a_trained_predictor_checkpoint_uses_its_weights(tiny_rollouts, tiny_predictor_checkpoint):
    from foresight_pl.predictor import ACPredictorModule

    trained = ACPredictorModule.load_from_checkpoint(tiny_predictor_checkpoint, map_location="cpu").backbone.eval()
    # Rebuilt from the checkpoint alone, and loaded into an explicitly configured backbone: same weights.
    rebuilt = FeatureExtractor(backbone=None, predictor_checkpoint=str(tiny_predictor_checkpoint)).backbone
    torch.manual_seed(123)  # a different random init, overwritten by the checkpoint's encoder and predictor
    explicit = VJEPA2Backbone(preset="tiny", predictor_preset="tiny", action_dim=4, chunk_len=8, context_len=8)
    explicit = FeatureExtractor(explicit, predictor_checkpoint=str(tiny_predictor_checkpoint)).backbone
    episode = next(iter_episodes(tiny_rollouts))
    ref = extract_episode_features(trained, episode.frames, episode.chunks)
    for backbone in (rebuilt, explicit):
        out = extract_episode_features(backbone.eval(), episode.frames, episode.chunks)
        for kind in ("hidden", "predicted"):
            torch.testing.assert_close(out[kind], ref[kind], atol=1e-6, rtol=0)
