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
from foresight_pl.features.extraction import FeatureExtractor
from foresight_pl.features.latents import extract_episode_features
from foresight_pl.features.shards import iter_feature_episodes, read_feature_index

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "extract" / "tiny.yaml"


def _extract(shards: Path, out: Path, *extra: str, timeout: float = 300) -> subprocess.CompletedProcess:
    cmd = [
        sys.executable,
        "-m",
        "foresight_pl",
        "extract",
        "--config",
        str(CONFIG),
        f"--data.init_args.shards={shards}",
        f"--trainer.callbacks.init_args.out_dir={out}",
        "--trainer.enable_progress_bar=false",
        *extra,
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def _part_ids(path: Path) -> list[str]:
    return [e["episode_id"] for e in json.loads(path.read_text())["episodes"]]


@pytest.mark.slow
def test_ddp_extraction_writes_every_episode_once_and_resumes(tiny_rollouts, tmp_path):
    out = tmp_path / "features"
    expected = read_index(tiny_rollouts).episode_ids  # 6 episodes
    ddp = ("--trainer.devices=2", "--trainer.strategy=ddp")

    # Run 1, two ranks, interrupted after 2 episodes each: round-robin, disjoint, merged by rank 0.
    first = _extract(tiny_rollouts, out, *ddp, "--trainer.limit_predict_batches=2")
    assert first.returncode == 0, first.stderr[-3000:]
    assert _part_ids(out / "features-run000-rank00.part.json") == [expected[0], expected[2]]
    assert _part_ids(out / "features-run000-rank01.part.json") == [expected[1], expected[3]]
    assert sorted(r.episode_id for r in read_feature_index(out).episodes) == sorted(expected[:4])

    # Run 2, one process, one more episode; it skips the four finished ones.
    second = _extract(tiny_rollouts, out, "--trainer.limit_predict_batches=0.5")  # 1 of the 2 left
    assert second.returncode == 0, second.stderr[-3000:]
    assert "skipping 4 episodes" in second.stdout
    assert _part_ids(out / "features-run001-rank00.part.json") == [expected[4]]

    # Run 3, two ranks, one episode left: rank 1 gets none (Lightning skips its predict loop) and the
    # file hand-over must still let rank 0 merge instead of waiting on a collective.
    third = _extract(tiny_rollouts, out, *ddp)
    assert third.returncode == 0, third.stderr[-3000:]
    assert _part_ids(out / "features-run002-rank00.part.json") == [expected[5]]
    assert _part_ids(out / "features-run002-rank01.part.json") == []
    index = read_feature_index(out)
    written = [row.episode_id for row in index.episodes]
    assert sorted(written) == sorted(expected) and len(written) == len(set(written))
    assert not list(out.glob("*.done")) and not list(out.glob("*.tmp"))
    assert index.backbone["preset"] == "tiny" and index.feature_dims["predicted"] == 96

    # Stored features equal an in-process extraction with the same (seeded) backbone, to float16 precision.
    torch.manual_seed(0)
    backbone = VJEPA2Backbone(
        preset="tiny", predictor_preset="tiny", action_dim=4, chunk_len=8, context_len=8, img_size=64
    ).eval()
    for episode_id in (expected[1], expected[5]):
        episode = next(iter_episodes(tiny_rollouts, [episode_id]))
        ref = extract_episode_features(backbone, episode.frames, episode.chunks, episode.states)
        stored = next(iter_feature_episodes(out, [episode_id]))
        assert stored["label"] == episode.label and stored["num_calls"] == episode.num_calls
        for kind in ("hidden", "predicted"):
            np.testing.assert_allclose(stored["features"][kind], ref[kind].numpy(), atol=2e-3, rtol=2e-3)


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
    from foresight_pl.predictor.module import ACPredictorModule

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
