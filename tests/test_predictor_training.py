"""AC predictor training on real synthetic WebDataset shards: loaders, bad input, learning, resume, DDP, cache."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import yaml
from lightning.pytorch import Callback, Trainer, seed_everything

from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone
from foresight_pl.cli import main as cli_main
from foresight_pl.data.shards import iter_episodes, read_index, write_rollout_shards
from foresight_pl.data.splits import make_splits
from foresight_pl.data.synthetic import generate_episodes
from foresight_pl.errors import ConfigError, DataError
from foresight_pl.io.digest import state_dict_digest
from foresight_pl.predictor.callbacks import TrainingTrace
from foresight_pl.predictor.datamodule import RolloutDataModule, clip_starts, split_round_robin
from foresight_pl.predictor.losses import copy_last_losses
from foresight_pl.predictor.module import ACPredictorModule
from foresight_pl.predictor.tokens import build_backbone_from_config

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "configs" / "predictor" / "tiny.yaml"
K = 8

# Deliberately uneven: 14 episodes of 18..44 calls in shards of at most 80 calls (2 episodes per shard, so
# the 7 shards hold 48..86 calls); one rank gets 4 shards, the other 3.
LENGTHS = [24, 40, 18, 44, 30, 26, 36, 22, 42, 20, 34, 28, 38, 32]


def truncated(episodes, lengths):
    """The first T calls of each generated synthetic episode (a real Episode, validated by the writer)."""
    for ep, t in zip(episodes, lengths):
        onset = ep.failure_onset if ep.failure_onset is not None and ep.failure_onset < t else None
        yield dataclasses.replace(
            ep,
            frames=ep.frames[:t],
            chunks=ep.chunks[:t],
            states=None if ep.states is None else ep.states[:t],
            policy_features=None if ep.policy_features is None else ep.policy_features[:t],
            failure_onset=onset,
        )


def write_set(out: Path, lengths: list[int], seed: int = 0, max_calls: int = 80) -> Path:
    """Synthetic rollout shards + a split with enough validation episodes for 2 ranks."""
    index = write_rollout_shards(
        truncated(generate_episodes(len(lengths), seed, size=64), lengths),
        out,
        dataset="synthetic-tabletop",
        max_calls_per_shard=max_calls,
    )
    make_splits(index, ratios=(3, 1, 1)).to_path(out)
    return out


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    return write_set(tmp_path_factory.mktemp("rollouts"), LENGTHS)


def fake_rank(dm: RolloutDataModule, rank: int, world: int) -> RolloutDataModule:
    dm.trainer = SimpleNamespace(global_rank=rank, world_size=world)
    return dm


def expected_clips(dm: RolloutDataModule, episodes) -> set[str]:
    num_calls = {e.episode_id: e.num_calls for e in dm.index.episodes}
    return {f"{e}@{s:05d}" for e in episodes for s in clip_starts(num_calls[e], K, K, True)}


# ----------------------------------------------------------------------------------------------- loaders
def test_validation_clips_exactly_once_and_equal_to_the_episode_reader(shards):
    dm = RolloutDataModule(str(shards), batch_size=3, num_workers=2)
    seen: list[str] = []
    clips: dict[str, dict] = {}
    for rank in range(2):
        loader = fake_rank(dm, rank, 2).val_dataloader()
        batches = list(loader)
        assert len(batches) == len(loader) == dm.val_batches  # exact length from index.json
        for b in batches:
            for i, key in enumerate(b["key"]):
                seen.append(key)
                clips[key] = {"frames": b["frames"][i], "chunks": b["chunks"][i]}
    assert len(seen) == len(set(seen)) == dm.num_val_clips
    assert set(seen) == expected_clips(dm, dm.val_episodes)
    # Independent reference: whole episodes from the data helper's reader.
    for ep in iter_episodes(shards, dm.val_episodes):
        for start in clip_starts(ep.num_calls, K, K, True):
            clip = clips[f"{ep.episode_id}@{start:05d}"]
            np.testing.assert_array_equal(clip["frames"].numpy(), ep.frames[start : start + K])
            np.testing.assert_array_equal(clip["chunks"].numpy(), ep.chunks[start : start + K])


def test_training_loader_same_length_on_uneven_ranks_and_disjoint_shards(shards):
    dm = RolloutDataModule(str(shards), batch_size=2, num_workers=2)
    index = read_index(shards)
    rank_shards = [split_round_robin(dm.train_plan.shard_files, r, 2) for r in range(2)]
    per_rank_clips = [
        sum(dm.train_plan.clips_in(dm.train_plan.shard_episodes[s], K, K, True) for s in rs) for rs in rank_shards
    ]
    assert per_rank_clips[0] != per_rank_clips[1]  # the shards really are uneven
    keys = []
    for rank in range(2):
        loader = fake_rank(dm, rank, 2).train_dataloader()
        epoch1 = [k for b in loader for k in b["key"]]
        epoch2 = [k for b in loader for k in b["key"]]
        n = dm.num_train_clips // (2 * 2)
        assert len(loader) == n and len(epoch1) == len(epoch2) == 2 * n
        assert epoch1 != epoch2  # a new shuffle every epoch
        own = {e for s in rank_shards[rank] for e in dm.train_plan.shard_episodes[s]}
        assert {k.split("@")[0] for k in epoch1 + epoch2} <= own  # only this rank's shards
        keys.append(set(epoch1 + epoch2))
    assert not keys[0] & keys[1]
    assert keys[0] | keys[1] <= expected_clips(dm, dm.train_episodes)
    assert not {e.episode_id for e in index.episodes if e.episode_id in dm.val_episodes} & set(dm.train_episodes)


def test_preprocessing_runs_in_workers_and_matches_the_backbone(shards):
    dm = RolloutDataModule(str(shards), batch_size=2, num_workers=1)
    bb = VJEPA2Backbone(preset="tiny", predictor_preset="tiny", action_dim=4, chunk_len=8)
    from foresight_pl.predictor.module import frame_preprocessor

    dm.set_preprocess(frame_preprocessor(bb))
    batch = next(iter(fake_rank(dm, 0, 1).val_dataloader()))
    assert batch["frames"].dtype == torch.float32 and batch["frames"].shape[2:] == (3, 64, 64)
    ep = next(iter_episodes(shards, [batch["episode_id"][0]]))
    start = batch["start"][0]
    ref = bb.preprocess(torch.from_numpy(ep.frames[start : start + K])[None])[0]
    torch.testing.assert_close(batch["frames"][0], ref)


# ------------------------------------------------------------------------------------------- bad input
def test_action_dim_and_chunk_len_mismatch_fail_before_training(shards, tmp_path, capsys):
    with pytest.raises(ConfigError, match=r"action_dim mismatch: the data config says 7 .* action_dim 4"):
        RolloutDataModule(str(shards), action_dim=7)
    with pytest.raises(ConfigError, match=r"chunk_len mismatch: the data config says 10 .* chunk_len 8"):
        RolloutDataModule(str(shards), chunk_len=10)
    # Through the console entry point: the backbone's chunk length is checked in setup, before any step.
    code = cli_main(
        [
            "fit",
            "--config",
            str(TINY),
            "--data.shards",
            str(shards),
            "--model.init_args.backbone.init_args.chunk_len=10",
            f"--trainer.default_root_dir={tmp_path}",
            f"--trainer.logger.init_args.save_dir={tmp_path}",
            f"--trainer.callbacks.init_args.dirpath={tmp_path / 'ck'}",
        ]
    )
    err = capsys.readouterr().err
    assert code == 2
    assert "chunk_len mismatch: the model's backbone (VJEPA2Backbone) says 10" in err and "chunk_len 8" in err
    assert not (tmp_path / "ck").exists()  # no step was taken, nothing saved


def test_short_episodes_error_or_skip_never_silently(tmp_path):
    d = write_set(tmp_path / "short", [20, 5, 30, 7, 26, 22, 24, 28, 6, 25], max_calls=60)
    short = {"ep00001": 5, "ep00003": 7, "ep00008": 6}
    splits = json.loads((d / "splits.json").read_text())
    non_test = {e for part in ("train", "val", "calib") for e in splits["rounds"][0][part]}
    expected = {e: n for e, n in short.items() if e in non_test}
    assert expected  # the fixture really puts a short episode into the episodes the predictor reads
    with pytest.raises(DataError, match="shorter than clip_len=8") as err:
        RolloutDataModule(str(d), num_workers=0)
    for e, n in expected.items():
        assert f"{e} ({n} calls)" in str(err.value)
    dm = RolloutDataModule(str(d), short_episodes="skip", num_workers=0, batch_size=2)
    assert dm.skipped_episodes == expected  # reported, by id and length
    train = {k for b in fake_rank(dm, 0, 1).train_dataloader() for k in b["key"]}
    val = {k for b in dm.val_dataloader() for k in b["key"]}
    assert train and not {k.split("@")[0] for k in train | val} & set(short)
    assert train <= expected_clips(dm, dm.train_episodes) and val == expected_clips(dm, dm.val_episodes)


def test_too_few_shards_or_validation_episodes_for_the_ranks(shards):
    dm = RolloutDataModule(str(shards), batch_size=2, num_workers=0)
    with pytest.raises(ConfigError, match="shard\\(s\\) hold training episodes but there are 64 ranks"):
        fake_rank(dm, 0, 64).train_dataloader()
    with pytest.raises(ConfigError, match="validation episode\\(s\\) for 64 ranks"):
        fake_rank(dm, 0, 64).val_dataloader()
    with pytest.raises(ConfigError, match="cannot fill one batch"):
        fake_rank(RolloutDataModule(str(shards), batch_size=10_000, num_workers=0), 0, 1).train_dataloader()


# -------------------------------------------------------------------------------------- fit in-process
def _module_and_data(shards: Path, **data_kw) -> tuple[ACPredictorModule, RolloutDataModule]:
    config = yaml.safe_load(TINY.read_text())
    backbone = build_backbone_from_config(config)
    init = dict(config["model"]["init_args"])
    init.pop("backbone")
    module = ACPredictorModule(backbone, **init)
    dkw = dict(config["data"]["init_args"], shards=str(shards), num_workers=1)
    dkw.update(data_kw)
    return module, RolloutDataModule(**dkw)


def _trainer(tmp: Path, **kw) -> Trainer:
    defaults = dict(
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        enable_checkpointing=False,
        num_sanity_val_steps=0,
        gradient_clip_val=1.0,
        default_root_dir=str(tmp),
    )
    defaults.update(kw)
    return Trainer(**defaults)


def test_learning_lowers_the_validation_loss(shards, tmp_path, record_property):
    module, dm = _module_and_data(shards, batch_size=8)
    before = _trainer(tmp_path).validate(module, dm, verbose=False)[0]
    _trainer(tmp_path, max_epochs=6, limit_val_batches=0).fit(module, dm)
    after = _trainer(tmp_path).validate(module, dm, verbose=False)[0]
    numbers = {"untrained": before["val/loss"], "trained": after["val/loss"], "copy_last": after["val/copy_loss"]}
    record_property("val_losses", numbers)
    print("val losses", numbers)
    assert after["val/copy_loss"] == pytest.approx(before["val/copy_loss"])  # same clips, same targets
    assert after["val/loss"] < 0.8 * before["val/loss"]
    for step in (1, 2):
        assert after[f"val/err_step{step}"] < before[f"val/err_step{step}"]
    # Copy-last is reported, not asserted here: on the near-static synthetic scenes it is a strong baseline
    # (an oracle gains 13 % on it); passing it takes ~2,400 steps from the copy_last init, about 10 minutes on
    # 2 cores, measured by benchmarks/predictor_learning.py (docs/predictor.md, "How good").
    assert 0 < after["val/copy_loss"] < before["val/loss"]


class StopAt(Callback):
    """Interrupt a run after `step` optimiser steps, saving a checkpoint as a killed job's last save would."""

    def __init__(self, step: int, path: Path) -> None:
        self.step, self.path = step, path

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.global_step == self.step:
            trainer.save_checkpoint(self.path)
            trainer.should_stop = True


def test_resume_continues_step_count_and_lr_schedule(shards, tmp_path):
    def run(trace: Path, ckpt: Path | None = None, stop: int | None = None) -> dict:
        seed_everything(0, verbose=False)
        module, dm = _module_and_data(shards, batch_size=4)
        callbacks = [TrainingTrace(str(trace))] + ([StopAt(stop, tmp_path / "stop.ckpt")] if stop else [])
        trainer = _trainer(tmp_path, max_epochs=2, limit_val_batches=0, callbacks=callbacks)
        trainer.fit(module, dm, ckpt_path=ckpt)
        return json.loads((trace / "rank0.json").read_text())

    full = run(tmp_path / "full")
    total = full["global_step"]
    stop = total // 2 - 1  # mid-epoch
    first = run(tmp_path / "first", stop=stop)
    resumed = run(tmp_path / "resumed", ckpt=tmp_path / "stop.ckpt")
    assert first["global_step"] == stop and resumed["global_step"] == total
    full_lr = dict((s, lr) for s, lr in full["lrs"])
    assert [s for s, _ in resumed["lrs"]] == list(range(stop, total))  # the step count continues
    for step, lr in resumed["lrs"]:
        assert lr == pytest.approx(full_lr[step], rel=1e-9), step
    for step, lr in first["lrs"]:
        assert lr == pytest.approx(full_lr[step], rel=1e-9), step
    assert full_lr[0] == pytest.approx(1e-4) and max(full_lr.values()) <= 1e-3 + 1e-12


# ------------------------------------------------------------------------------------------- token cache
def test_token_cache_equals_the_encoder_and_trains_identically(shards, tmp_path):
    out = tmp_path / "tokens"
    assert (
        cli_main(
            ["cache-tokens", "--config", str(TINY), "--shards", str(shards), "--out", str(out), "--batch-frames", "32"]
        )
        == 0
    )
    backbone = build_backbone_from_config(yaml.safe_load(TINY.read_text()))
    info = json.loads((out / "tokens.json").read_text())
    assert info["encoder_digest"] == state_dict_digest(backbone.encoder)
    assert (out / "splits.json").read_bytes() == (shards / "splits.json").read_bytes()
    dm_frames = RolloutDataModule(str(shards), batch_size=4, num_workers=0)
    dm_tokens = RolloutDataModule(str(out), batch_size=4, num_workers=0)
    assert dm_tokens.use_tokens and dm_tokens.num_val_clips == dm_frames.num_val_clips
    b_frames = next(iter(fake_rank(dm_frames, 0, 1).val_dataloader()))
    b_tokens = next(iter(fake_rank(dm_tokens, 0, 1).val_dataloader()))
    assert b_frames["key"] == b_tokens["key"] and "frames" not in b_tokens
    module = ACPredictorModule(backbone)
    with torch.no_grad():
        ref = module.targets(b_frames)
        torch.testing.assert_close(b_tokens["tokens"], ref, atol=4e-3, rtol=1e-3)  # float16 on disk
        loss_f = module.losses(b_frames)[0]["loss"]
        loss_t = module.losses(b_tokens)[0]["loss"]
    assert loss_t.item() == pytest.approx(loss_f.item(), rel=2e-3)
    # `foresight fit` on the cache (in bf16-mixed): its seeded random tiny encoder is the one that wrote it.
    assert (
        cli_main(
            [
                "fit",
                "--config",
                str(TINY),
                "--data.shards",
                str(out),
                "--trainer.max_steps=2",
                "--trainer.precision=bf16-mixed",
                f"--trainer.default_root_dir={tmp_path}",
                f"--trainer.logger.init_args.save_dir={tmp_path}",
                f"--trainer.callbacks.init_args.dirpath={tmp_path / 'ck'}",
                "--data.num_workers=0",
            ]
        )
        == 0
    )
    assert (tmp_path / "ck" / "last.ckpt").is_file()
    # Another encoder (another seed) refuses the cache before training.
    other = ACPredictorModule(VJEPA2Backbone(preset="tiny", predictor_preset="tiny", action_dim=4, chunk_len=8))
    with pytest.raises(ConfigError, match="re-run `foresight cache-tokens`"):
        other._check_token_cache(info, out)


def test_truncated_shard_is_reported_by_name(shards, tmp_path):
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(shards, broken)
    victim = broken / read_index(broken).shards[0].name
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    # The size check against index.json refuses it before any worker starts (issue 12).
    with pytest.raises(DataError, match=victim.name):
        dm = RolloutDataModule(str(broken), batch_size=2, num_workers=0)
        for _ in fake_rank(dm, 0, 1).train_dataloader():
            pass


# ---------------------------------------------------------------------------------------------- DDP
@pytest.mark.slow
def test_ddp_two_cpu_ranks_uneven_shards(shards, tmp_path):
    trace = tmp_path / "trace"
    trace_cls = "foresight_pl.predictor.callbacks.TrainingTrace"
    callback = json.dumps({"class_path": trace_cls, "init_args": {"dirpath": str(trace)}})
    cmd = [
        sys.executable,
        "-m",
        "foresight_pl",
        "fit",
        "--config",
        str(TINY),
        "--data.shards",
        str(shards),
        "--trainer.accelerator=cpu",
        "--trainer.devices=2",
        "--trainer.strategy=ddp",
        "--trainer.max_epochs=2",
        "--data.batch_size=2",
        "--data.num_workers=1",
        f"--trainer.default_root_dir={tmp_path}",
        f"--trainer.logger.init_args.save_dir={tmp_path}",
        f"--trainer.callbacks.init_args.dirpath={tmp_path / 'ck'}",
        f"--trainer.callbacks+={callback}",
    ]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    ranks = [json.loads((trace / f"rank{r}.json").read_text()) for r in range(2)]
    dm = RolloutDataModule(str(shards), batch_size=2, num_workers=0)
    n = dm.num_train_clips // (2 * 2)
    per_rank = [
        sum(
            dm.train_plan.clips_in(dm.train_plan.shard_episodes[s], K, K, True)
            for s in split_round_robin(dm.train_plan.shard_files, r, 2)
        )
        for r in range(2)
    ]
    assert per_rank[0] != per_rank[1]  # uneven on purpose: without equalisation one rank would wait forever
    assert [r["world_size"] for r in ranks] == [2, 2]
    assert ranks[0]["batches_per_epoch"] == ranks[1]["batches_per_epoch"] == [n, n]
    assert ranks[0]["global_step"] == ranks[1]["global_step"] == 2 * n
    keys = [{k for epoch in r["keys"] for k in epoch} for r in ranks]
    assert not keys[0] & keys[1]
    for rank, rank_keys in enumerate(keys):
        rank_shards = split_round_robin(dm.train_plan.shard_files, rank, 2)
        own = {e for s in rank_shards for e in dm.train_plan.shard_episodes[s]}
        assert {k.split("@")[0] for k in rank_keys} <= own
    assert ranks[0]["predictor_digest"] == ranks[1]["predictor_digest"]  # DDP kept the replicas identical
    assert (tmp_path / "ck" / "last.ckpt").is_file()
    ckpt = torch.load(tmp_path / "ck" / "last.ckpt", map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == 2 * n and "encoder_digest" in ckpt


# ---------------------------------------------------------------------------------------------- configs
def test_copy_last_losses_zero_for_a_static_scene():
    h = torch.randn(2, 1, 4, 6).expand(2, 5, 4, 6)
    assert copy_last_losses(h, 2)["loss"].item() == 0.0
