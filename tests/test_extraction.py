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


def test_pixel_kind_is_block_means_and_add_pixel_features_matches_extraction(tiny_rollouts, tmp_path):
    from foresight_pl.detectors.datamodule import FeatureDataModule
    from foresight_pl.errors import ConfigError, DataError
    from foresight_pl.features.frame_shards import add_pixel_features
    from foresight_pl.features.shards import write_feature_shards

    torch.manual_seed(0)
    backbone = VJEPA2Backbone(preset="tiny", predictor_preset="tiny", action_dim=4, chunk_len=8, context_len=8)
    with_px, plain = FeatureExtractor(backbone, pixel_size=8), FeatureExtractor(backbone)
    fields = ("episode_id", "label", "task", "policy", "exec_horizon", "failure_onset", "frames", "chunks", "states")
    episodes = list(iter_episodes(tiny_rollouts))
    records = []
    for ep in episodes:
        batch = {k: getattr(ep, k) for k in fields}
        rec, ref = with_px.predict_step(dict(batch), 0), plain.predict_step(dict(batch), 0)
        assert "pixels" not in ref
        for kind in ("hidden", "predicted"):  # the pixels option changes nothing else
            np.testing.assert_array_equal(rec[kind], ref[kind])
        # 64 px frames pooled to 8 x 8: exact means of 8 x 8 blocks, RGB in [0, 1], flattened row-major
        blocks = ep.frames.astype(np.float64).reshape(len(ep.frames), 8, 8, 8, 8, 3).mean(axis=(2, 4)) / 255.0
        np.testing.assert_allclose(rec["pixels"], blocks.reshape(len(ep.frames), -1), atol=1e-6)
        records.append((rec, ref))
    assert with_px.backbone_info()["pixels"] == {"size": 8, "channels": 3}
    with pytest.raises(ConfigError, match="pixel_size: expected a positive integer"):
        FeatureExtractor(backbone, pixel_size=0)

    # An extraction without pixels, completed afterwards from the rollouts, equals the extraction with them.
    write_feature_shards([ref for _, ref in records], tmp_path / "z", backbone_info=plain.backbone_info())
    index = add_pixel_features(tmp_path / "z", tiny_rollouts, tmp_path / "zpx", size=8)
    assert index.feature_dims == {"hidden": 96, "predicted": 96, "pixels": 192}  # tiny preset: D = 96
    added = {e["episode_id"]: e for e in iter_feature_episodes(tmp_path / "zpx")}
    stored = {e["episode_id"]: e for e in iter_feature_episodes(tmp_path / "z")}
    for rec, _ in records:
        got = added[rec["episode_id"]]
        np.testing.assert_array_equal(got["features"]["hidden"], stored[rec["episode_id"]]["features"]["hidden"])
        np.testing.assert_allclose(got["features"]["pixels"], rec["pixels"], atol=2e-3)  # float16 storage
        assert got["label"] == rec["label"] and got["num_calls"] == len(rec["pixels"])
    dm = FeatureDataModule(str(tmp_path / "zpx"), kind="hidden+pixels", split_episodes={
        "train": sorted(added), "val": [], "calib": [], "test": []})  # fmt: skip
    assert dm.feature_dim == 96 + 192
    with pytest.raises(DataError, match="already holds the pixels kind"):
        add_pixel_features(tmp_path / "zpx", tiny_rollouts, tmp_path / "again", size=8)
    stray = dict(records[0][1], episode_id="not_a_rollout")
    write_feature_shards([stray], tmp_path / "stray", backbone_info=plain.backbone_info())
    with pytest.raises(DataError, match=r"1 episodes of .*stray have no rollout in .*not_a_rollout"):
        add_pixel_features(tmp_path / "stray", tiny_rollouts, tmp_path / "stray_px", size=8)
    first = records[0][1]
    short = {**first, "num_calls": first["num_calls"] - 1, "hidden": first["hidden"][:-1],
             "predicted": first["predicted"][:-1]}  # fmt: skip
    write_feature_shards([short], tmp_path / "short", backbone_info=plain.backbone_info())
    with pytest.raises(DataError, match=rf"episode {first['episode_id']} has {first['num_calls'] - 1} calls .* but "
                                        rf"{first['num_calls']} frames"):  # fmt: skip
        add_pixel_features(tmp_path / "short", tiny_rollouts, tmp_path / "short_px", size=8)
    with pytest.raises(DataError, match=r"zpx already holds a feature index"):
        add_pixel_features(tmp_path / "z", tiny_rollouts, tmp_path / "zpx", size=8)


def test_edges_kind_from_extraction_equals_the_one_added_afterwards(tiny_rollouts, tmp_path):
    from foresight_pl.detectors.datamodule import FeatureDataModule
    from foresight_pl.errors import ConfigError, DataError
    from foresight_pl.features.edges import pooled_edges
    from foresight_pl.features.frame_shards import add_pixel_features
    from foresight_pl.features.shards import write_feature_shards

    torch.manual_seed(0)
    backbone = VJEPA2Backbone(preset="tiny", predictor_preset="tiny", action_dim=4, chunk_len=8, context_len=8)
    with_edges, with_px = FeatureExtractor(backbone, edge_grid=4), FeatureExtractor(backbone, pixel_size=8)
    fields = ("episode_id", "label", "task", "policy", "exec_horizon", "failure_onset", "frames", "chunks", "states")
    records = []
    for ep in iter_episodes(tiny_rollouts):
        batch = {k: getattr(ep, k) for k in fields}
        rec, px = with_edges.predict_step(dict(batch), 0), with_px.predict_step(dict(batch), 0)
        assert "pixels" not in rec and "edges" not in px
        np.testing.assert_array_equal(rec["hidden"], px["hidden"])  # the edges option changes nothing else
        np.testing.assert_array_equal(rec["edges"], pooled_edges(ep.frames, 4))
        assert rec["edges"].shape == (ep.num_calls, 6 * 4 * 4)
        records.append((rec, px))
    assert with_edges.backbone_info()["edges"] == {"grid": 4}
    with pytest.raises(ConfigError, match="edge_grid: expected a positive integer or null, found 0"):
        FeatureExtractor(backbone, edge_grid=0)

    # features with pixels, completed with edges from the rollouts: equal to the extraction's edges
    write_feature_shards([px for _, px in records], tmp_path / "zpx", backbone_info=with_px.backbone_info())
    index = add_pixel_features(tmp_path / "zpx", tiny_rollouts, tmp_path / "all", size=None, edge_grid=4)
    assert index.feature_dims == {"hidden": 96, "predicted": 96, "pixels": 192, "edges": 96}
    assert index.backbone["edges"]["grid"] == 4 and index.backbone["pixels"]["size"] == 8
    added = {e["episode_id"]: e for e in iter_feature_episodes(tmp_path / "all")}
    for rec, px in records:
        got = added[rec["episode_id"]]["features"]
        np.testing.assert_allclose(got["edges"], rec["edges"], rtol=2e-3, atol=1e-6)  # float16 storage
        np.testing.assert_allclose(got["pixels"], px["pixels"], atol=2e-3)
    dm = FeatureDataModule(str(tmp_path / "all"), kind="predicted+pixels+edges", split_episodes={
        "train": sorted(added), "val": [], "calib": [], "test": []})  # fmt: skip
    assert dm.feature_dim == 96 + 192 + 96
    with pytest.raises(DataError, match="already holds the edges kind"):
        add_pixel_features(tmp_path / "all", tiny_rollouts, tmp_path / "again", size=None, edge_grid=4)
    with pytest.raises(DataError, match="nothing to add"):
        add_pixel_features(tmp_path / "zpx", tiny_rollouts, tmp_path / "none", size=None)
    with pytest.raises(DataError, match=r"'predicted\+edges' needs \['edges'\].*edge_grid 8"):
        FeatureDataModule(str(tmp_path / "zpx"), kind="predicted+edges")
