"""`foresight extract`: LightningCLI `predict` over rollout episodes, writing feature shards.

Pieces (all configurable by class_path in configs/extract/*.yaml):
* RolloutEpisodesDataModule: whole episodes of a rollout-shard set (or of some parts of a split), split
  across DDP ranks by episode (rank captured in the main process), each episode exactly once.
* FeatureExtractor: the backbone (frozen) and, optionally, trained AC-predictor weights; predict_step
  turns one episode into z_h(t), z_p(t) for every call (foresight_pl.features).
* FeatureShardWriterCallback: every rank writes its own shards and index part; rank 0 merges index.json.
  Episodes already in the output directory are skipped, so an interrupted run resumes.
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import BasePredictionWriter
from torch.utils.data import DataLoader, IterableDataset

from foresight_pl.backbones.base import Backbone, check_states
from foresight_pl.backbones.checkpoints import read_checkpoint
from foresight_pl.data.io import index_format
from foresight_pl.data.shards import check_shard_files, iter_episodes, read_index
from foresight_pl.data.splits import Splits
from foresight_pl.errors import CheckpointError, ConfigError, DataError, ForesightError
from foresight_pl.features.kinds import frame_kind_arrays
from foresight_pl.features.latents import extract_episode_features
from foresight_pl.features.shards import INDEX_FORMAT as FEATURE_INDEX_FORMAT
from foresight_pl.features.shards import (
    PART_SUFFIX,
    FeatureIndex,
    FeatureShardWriter,
    checkpoint_hash,
    merge_feature_indexes,
)
from foresight_pl.predictor.module import ACPredictorModule
from foresight_pl.registry import check_received_class_paths


class _EpisodeStream(IterableDataset):
    """Yields the episodes of a fixed id list in shard order, as dicts of numpy arrays."""

    def __init__(self, shards: str, episode_ids: list[str]) -> None:
        super().__init__()
        self.shards = shards
        self.episode_ids = episode_ids

    def __iter__(self) -> Iterator[dict[str, Any]]:
        if not self.episode_ids:
            return
        for ep in iter_episodes(self.shards, self.episode_ids):
            yield {
                "episode_id": ep.episode_id,
                "label": ep.label,
                "task": ep.task,
                "policy": ep.policy,
                "exec_horizon": ep.exec_horizon,
                "failure_onset": ep.failure_onset,
                "frames": ep.frames,
                "chunks": ep.chunks,
                "states": ep.states,
                "policy_features": ep.policy_features,
            }


class _SizedEpisodeStream(_EpisodeStream):
    """An episode stream with a length, so the progress bar shows a total (its rate reads episodes/s)."""

    def __len__(self) -> int:
        return len(self.episode_ids)


class RolloutEpisodesDataModule(pl.LightningDataModule):
    """Whole episodes of a rollout-shard set for extraction, split across ranks by episode."""

    def __init__(
        self,
        shards: str,
        splits_file: str | None = None,
        round: int | None = None,
        parts: Sequence[str] | None = None,
        num_workers: int = 0,
    ) -> None:
        """Args:
        shards: directory of rollout shards (with index.json).
        splits_file: optional splits.json; with `round` and `parts`, only those episodes are extracted.
        round: cross-validation round whose parts are taken (needs splits_file).
        parts: parts of that round, e.g. [train, val, calib, test]; default all of them.
        num_workers: DataLoader workers decoding episodes (0 decodes in the main process).
        """
        super().__init__()
        if (splits_file is None) != (round is None):
            raise ConfigError(f"splits_file and round go together, found splits_file={splits_file!r}, round={round!r}")
        self.shards = shards
        self.splits_file = splits_file
        self.round = round
        self.parts = list(parts) if parts is not None else ["train", "val", "calib", "test"]
        self.num_workers = num_workers
        self.exclude: set[str] = set()
        self.episode_ids: list[str] = []

    def all_episode_ids(self) -> list[str]:
        """Episode ids to extract (before skipping finished ones), in shard order."""
        index = read_index(self.shards)
        ids = index.episode_ids
        if self.splits_file is None:
            return ids

        splits = Splits.from_path(self.splits_file)
        wanted = {e for part in self.parts for e in splits.episodes(self.round, part)}
        unknown = sorted(wanted - set(ids))
        if unknown:
            raise DataError(
                f"{self.splits_file}: {len(unknown)} episode(s) of round {self.round} are not in {self.shards}, "
                f"e.g. {unknown[:3]}"
            )
        return [e for e in ids if e in wanted]

    def setup(self, stage: str) -> None:
        index = read_index(self.shards)
        if not index.episodes:
            raise DataError(f"{self.shards}: index.json lists 0 episodes: nothing to extract (an empty data set)")
        check_shard_files(self.shards, index)  # tars and index.json must agree
        self.episode_ids = self.all_episode_ids()

    def predict_dataloader(self) -> DataLoader:
        todo = [e for e in self.episode_ids if e not in self.exclude]
        trainer = self.trainer
        rank, world = (trainer.global_rank, trainer.world_size) if trainer is not None else (0, 1)
        # Round-robin by episode: disjoint across ranks, every episode exactly once (no sampler padding).
        mine = todo[rank::world]
        # With fewer episodes left than ranks some rank has none. Lightning refuses a zero-length loader
        # under DDP, and sums the lengths with a collective only when every rank's loader is sized, so
        # then all ranks (they all know `todo`) use the unsized stream, which simply yields nothing.
        sized = len(todo) >= world
        stream = (_SizedEpisodeStream if sized else _EpisodeStream)(self.shards, mine)
        return DataLoader(
            stream,
            batch_size=None,
            num_workers=self.num_workers,
            collate_fn=lambda item: item,
        )


class FeatureExtractor(pl.LightningModule):
    """Frozen backbone (+ trained AC-predictor weights) mapping one episode to per-call features."""

    def __init__(
        self,
        backbone: Backbone | None = None,
        predictor_checkpoint: str | None = None,
        pool_grid: int | None = None,
        pixel_size: int | None = None,
        edge_grid: int | None = None,
    ) -> None:
        """Args:
        backbone: the world model, e.g. {class_path: foresight_pl.backbones.vjepa2.backbone.VJEPA2Backbone}.
            None rebuilds it from the hyper-parameters stored in `predictor_checkpoint`.
        predictor_checkpoint: AC-predictor weights: a `foresight fit` checkpoint of ACPredictorModule
            (predictor, and encoder when it was saved), or an official file with a "predictor" entry.
            None keeps the backbone's own weights.
        pool_grid: override the backbone's pooling (VJEPA2Backbone ``pool_grid``: 1 = mean over patches,
            g = means of a g x g grid of patch cells); None keeps the backbone's. Pooling does not change the
            predictor, so one checkpoint can be extracted either way.
        pixel_size: also write the ``pixels`` kind, every call's frame average-pooled to pixel_size x
            pixel_size RGB in [0, 1] (foresight_pl.features.pixels), so a detector can read
            ``hidden+pixels``; None (default) writes z_h and z_p only.
        edge_grid: also write the ``edges`` kind, every call's colour structure tensor averaged over
            edge_grid x edge_grid cells (foresight_pl.features.edges, 6·edge_grid² values), so a detector can
            read ``edges`` or ``predicted+edges``; None (default) writes none.
        """
        super().__init__()
        if backbone is None:
            if predictor_checkpoint is None:
                raise ConfigError("FeatureExtractor needs a backbone, a predictor_checkpoint, or both; found neither")
            backbone = backbone_from_predictor_checkpoint(predictor_checkpoint)
        elif predictor_checkpoint is not None:
            load_trained_weights(backbone, predictor_checkpoint)
        if pool_grid is not None:
            grid = getattr(backbone, "grid", None)
            if grid is None or pool_grid < 1 or grid[0] % pool_grid or grid[1] % pool_grid:
                raise ConfigError(
                    f"FeatureExtractor pool_grid: expected a positive divisor of the backbone's patch grid {grid}, "
                    f"found {pool_grid}"
                )
            backbone.pool_grid = int(pool_grid)
        for name, value in (("pixel_size", pixel_size), ("edge_grid", edge_grid)):
            bad = not isinstance(value, int) or isinstance(value, bool) or value < 1
            if value is not None and bad:
                raise ConfigError(f"FeatureExtractor {name}: expected a positive integer or null, found {value!r}")
        self.backbone = backbone
        self.predictor_checkpoint = predictor_checkpoint
        self.pixel_size = None if pixel_size is None else int(pixel_size)
        self.edge_grid = None if edge_grid is None else int(edge_grid)
        self.backbone.requires_grad_(False)

    def backbone_info(self) -> dict[str, Any]:
        """What produced the features: backbone name, presets, checkpoint hashes (recorded in every shard)."""
        b = self.backbone
        info: dict[str, Any] = {
            "class": f"{type(b).__module__}.{type(b).__qualname__}",
            "feature_dim": int(b.feature_dim),
            "context_len": int(b.context_len),
        }
        for attr in ("preset", "predictor_preset", "action_token", "pool_grid"):
            if hasattr(b, attr):
                info[attr] = getattr(b, attr)
        for attr, key in (("checkpoint", "encoder_checkpoint"), ("predictor_checkpoint", "predictor_checkpoint")):
            path = (
                self.predictor_checkpoint
                if attr == "predictor_checkpoint" and self.predictor_checkpoint
                else (getattr(b, attr, None))
            )
            info[key] = None if path is None else {"path": str(path), "sha256_16": checkpoint_hash(path)}
        if self.pixel_size is not None:
            info["pixels"] = {"size": self.pixel_size, "channels": 3}
        if self.edge_grid is not None:
            info["edges"] = {"grid": self.edge_grid}
        return info

    def predict_step(self, batch: dict[str, Any], batch_idx: int) -> dict[str, Any]:
        """One episode -> its record with "hidden" and "predicted" (T, D) float32 arrays ("pixels", "edges" if set)."""
        self.backbone.eval()
        check_states(self.backbone, batch["states"], f"feature extraction of episode {batch.get('episode_id')!r}")
        feats = extract_episode_features(self.backbone, batch["frames"], batch["chunks"], batch["states"])
        record = {k: v for k, v in batch.items() if k not in ("frames", "chunks", "states")}
        record["num_calls"] = int(batch["frames"].shape[0])
        record["hidden"] = feats["hidden"].float().cpu().numpy()
        record["predicted"] = feats["predicted"].float().cpu().numpy()
        record.update(frame_kind_arrays(batch["frames"], {"pixels": self.pixel_size, "edges": self.edge_grid}))
        if record.get("policy_features") is None:
            record.pop("policy_features", None)
        return record


def backbone_from_predictor_checkpoint(path: str) -> Backbone:
    """The backbone of an ACPredictorModule checkpoint written by `foresight fit`, with its trained weights."""
    ckpt = read_checkpoint(path)
    if "state_dict" not in ckpt or "backbone" not in (ckpt.get("hyper_parameters") or {}):
        raise CheckpointError(
            f"{path}: expected a `foresight fit` checkpoint of ACPredictorModule (with 'state_dict' and the "
            f"backbone config in 'hyper_parameters'), found top-level keys {sorted(ckpt)[:8]}; "
            "pass model.init_args.backbone explicitly"
        )
    if "pytorch-lightning_version" not in ckpt:
        raise CheckpointError(
            f"{path}: no 'pytorch-lightning_version' entry: not written by `foresight fit`; pass "
            "model.init_args.backbone explicitly to load its weights into a configured backbone"
        )
    spec = ckpt["hyper_parameters"]["backbone"]
    check_received_class_paths(spec, str(path))  # before anything is imported from what the file says
    try:
        module = ACPredictorModule.load_from_checkpoint(path, map_location="cpu", weights_only=True)
    except ForesightError:
        raise
    except Exception as err:  # jsonargparse / the backbone rejected what the file records
        raise CheckpointError(
            f"{path}: cannot rebuild the backbone it records ({_class_path(spec)}): "
            f"{_first_line(err)}; pass model.init_args.backbone explicitly"
        ) from None
    if not isinstance(module.backbone, Backbone):
        raise CheckpointError(f"{path}: its recorded backbone {_class_path(spec)} is not a foresight Backbone")
    return module.backbone


def _class_path(spec: Any) -> str:
    return str(spec.get("class_path")) if isinstance(spec, dict) else type(spec).__name__


def _first_line(err: BaseException) -> str:
    """The most specific line of a (jsonargparse) error: the last non-empty one, else the type name."""
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    return f"{type(err).__name__}: {lines[-1] if lines else ''}"


def load_trained_weights(backbone: Backbone, path: str) -> None:
    """Load trained AC-predictor (and saved encoder) weights from `path` into `backbone`, strictly (its hook)."""
    backbone.load_trained_weights(path)


_RUN_RE = re.compile(r"^features-run(\d+)-rank\d+$")


def finished_episodes(out_dir: str | Path) -> set[str]:
    """Episode ids already written to `out_dir` (from every index part there)."""
    out = set()
    for part in Path(out_dir).glob(f"*{PART_SUFFIX}"):
        out.update(row.episode_id for row in FeatureIndex.from_dict(json.loads(part.read_text()), str(part)).episodes)
    return out


def _identity(info: dict[str, Any]) -> dict[str, Any]:
    """backbone_info without file paths: the same weights moved to another path are the same model."""
    return {
        k: ({kk: vv for kk, vv in v.items() if kk != "path"} if isinstance(v, dict) else v)
        for k, v in info.items()
        if k != "rollouts"  # the rollout set is checked on its own (check_same_rollouts)
    }


def rollouts_record(shards: str | Path) -> dict[str, Any]:
    """{"path", "index_sha256_16"}: which rollout set features are extracted from (the digest of its index.json)."""
    import hashlib

    from foresight_pl.data.remote import join, read_bytes

    digest = hashlib.sha256(read_bytes(join(shards, "index.json"))).hexdigest()[:16]
    return {"path": str(shards), "index_sha256_16": digest}


def check_same_rollouts(out_dir: str | Path, rollouts: dict[str, Any]) -> None:
    """DataError if `out_dir` holds features extracted from another rollout set (another index.json digest)."""
    for part in sorted(Path(out_dir).glob(f"*{PART_SUFFIX}")):
        old = FeatureIndex.from_dict(json.loads(part.read_text()), str(part)).backbone.get("rollouts")
        if old is None or old.get("index_sha256_16") == rollouts["index_sha256_16"]:
            continue
        raise DataError(
            f"{out_dir} holds features of another rollout set ({part.name}: {old.get('path')}, index.json sha256 "
            f"{old.get('index_sha256_16')}; now {rollouts['path']}, sha256 {rollouts['index_sha256_16']}); episodes "
            "with the same ids would be skipped and the old features scored: choose another out_dir, or delete it "
            "to start over (nothing was changed)"
        )


def _weights(info: dict[str, Any], key: str) -> str:
    entry = info.get(key)
    return f"sha256 {entry.get('sha256_16')}" if isinstance(entry, dict) else "none (the backbone's own weights)"


def check_same_model(out_dir: str | Path, info: dict[str, Any]) -> None:
    """DataError if `out_dir` holds features of another backbone or other weights (naming both hashes)."""
    out_dir = Path(out_dir)
    for part in sorted(out_dir.glob(f"*{PART_SUFFIX}")):
        old = FeatureIndex.from_dict(json.loads(part.read_text()), str(part)).backbone
        if _identity(old) == _identity(info):
            continue
        fields = sorted(k for k in set(old) | set(info) if _identity(old).get(k) != _identity(info).get(k))
        raise DataError(
            f"{out_dir} holds features of another model ({part.name}): predictor checkpoint "
            f"{_weights(old, 'predictor_checkpoint')} there vs {_weights(info, 'predictor_checkpoint')} now, encoder "
            f"{_weights(old, 'encoder_checkpoint')} there vs {_weights(info, 'encoder_checkpoint')} now (differing: "
            f"{', '.join(fields)}); features of two models must not be mixed: choose another out_dir, or delete it to "
            "start over (nothing was changed)"
        )


def check_feature_dir(out_dir: str | Path) -> None:
    """DataError if `out_dir` holds another kind of data set (an index.json that is not a feature index)."""
    index = Path(out_dir) / "index.json"
    if not index.is_file():
        return
    fmt = index_format(index)
    if fmt != FEATURE_INDEX_FORMAT:
        raise DataError(
            f"{out_dir}: holds another kind of data set (index.json format {fmt!r}, expected "
            f"{FEATURE_INDEX_FORMAT!r}); features are never written into it: choose another out_dir (nothing was "
            "changed)"
        )


LOCK_FILE = ".extract.lock"


def lock_feature_dir(out_dir: Path) -> Any:
    """An exclusive lock on out_dir/.extract.lock for this run (the open file; released when closed or the
    process dies); DataError when another extract holds it, before this one removes or writes anything."""
    import fcntl

    fh = open(out_dir / LOCK_FILE, "a+")  # noqa: SIM115 (held open for the whole run)
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise DataError(
            f"{out_dir}: another `foresight extract` is writing into this directory ({LOCK_FILE} is locked); "
            "wait for it to finish (then re-run to resume), or choose another out_dir (nothing was changed)"
        ) from None
    return fh


class FeatureShardWriterCallback(BasePredictionWriter):
    """Writes each rank's episode records to its own feature shards; rank 0 merges index.json at the end."""

    def __init__(self, out_dir: str, max_episodes_per_shard: int = 16, skip_finished: bool = True) -> None:
        """Args:
        out_dir: feature directory to write (created if missing).
        max_episodes_per_shard: episodes per feature shard; a finished shard survives an interrupted run.
        skip_finished: skip episodes already in out_dir (resume); False refuses a non-empty out_dir.
        """
        super().__init__(write_interval="batch")
        self.out_dir = Path(out_dir)
        self.max_episodes_per_shard = max_episodes_per_shard
        self.skip_finished = skip_finished
        self._writer: FeatureShardWriter | None = None
        # How long rank 0 waits for the other ranks' index parts before merging.
        self.merge_timeout_s = 3600.0

    def _next_run(self) -> int:
        runs = [
            int(m.group(1))
            for p in self.out_dir.glob(f"*{PART_SUFFIX}")
            if (m := _RUN_RE.match(p.name[: -len(PART_SUFFIX)]))
        ]
        return max(runs, default=-1) + 1

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        # Every check first: a refused run must leave the directory exactly as it was.
        check_feature_dir(self.out_dir)
        dm = trainer.datamodule
        info = pl_module.backbone_info()
        if getattr(dm, "shards", None) is not None:
            info["rollouts"] = rollouts_record(dm.shards)
            check_same_rollouts(self.out_dir, info["rollouts"])
        check_same_model(self.out_dir, info)
        done = finished_episodes(self.out_dir)
        if done and not self.skip_finished:
            raise DataError(f"{self.out_dir} already holds {len(done)} extracted episodes (skip_finished is false)")
        self.out_dir.mkdir(parents=True, exist_ok=True)
        if trainer.is_global_zero:
            self._lock = lock_feature_dir(self.out_dir)
            # A shard is written to <name>.tar.tmp and renamed when complete, so a *.tar.tmp at the start is a
            # half-written shard of a killed run: its episodes are not in any index part and are redone.
            orphans = sorted(self.out_dir.glob("*.tar.tmp"))
            for tmp in orphans:
                tmp.unlink()
            if orphans:
                print(
                    f"foresight extract: removed {len(orphans)} unfinished shard(s) of an interrupted run "
                    f"({orphans[0].name}{', ...' if len(orphans) > 1 else ''})",
                    flush=True,
                )
        self._run = self._next_run()
        self._world = trainer.world_size
        # Every rank must agree on the run number before any of them writes a new part.
        trainer.strategy.barrier("foresight-extract-setup")
        if dm is not None and hasattr(dm, "exclude"):
            dm.exclude = set(done)
            skipped = len(done & set(dm.episode_ids or dm.all_episode_ids()))
            if trainer.is_global_zero and skipped:
                print(f"foresight extract: skipping {skipped} episodes already in {self.out_dir}", flush=True)
        self._prefix = self._rank_prefix(trainer.global_rank)
        self._writer = FeatureShardWriter(
            self.out_dir,
            backbone_info=info,
            prefix=self._prefix,
            max_episodes_per_shard=self.max_episodes_per_shard,
        )

    def _rank_prefix(self, rank: int) -> str:
        return f"features-run{self._run:03d}-rank{rank:02d}"

    def write_on_batch_end(self, trainer, pl_module, prediction, batch_indices, batch, batch_idx, dataloader_idx=0):
        assert self._writer is not None
        shards_before = len(self._writer.index.shards)
        self._writer.write(prediction)
        if len(self._writer.index.shards) > shards_before:
            self._write_closed_part()

    def _write_closed_part(self) -> None:
        # Index part for the shards closed so far, so an interrupted run keeps them.
        w = self._writer
        closed = {e for s in w.index.shards for e in s.episodes}
        part = FeatureIndex(
            feature_dims=dict(w.index.feature_dims),
            backbone=dict(w.index.backbone),
            shards=list(w.index.shards),
            episodes=[e for e in w.index.episodes if e.episode_id in closed],
        )
        part.write(self.out_dir / f"{self._prefix}{PART_SUFFIX}")

    def on_exception(self, trainer: pl.Trainer, pl_module: pl.LightningModule, exception: BaseException) -> None:
        """A failed or interrupted (Ctrl-C) run: drop the open, half-written shard; closed shards stay indexed."""
        if self._writer is not None:
            self._writer.abort()
            self._writer = None  # teardown must not write an index part or a .done marker for this run
        self._unlock()

    def _unlock(self) -> None:
        lock = getattr(self, "_lock", None)
        if lock is not None:
            lock.close()  # closing the file releases its flock
            self._lock = None

    def teardown(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        try:
            self._teardown(trainer)
        finally:
            self._unlock()

    def _teardown(self, trainer: pl.Trainer) -> None:
        # teardown runs on every rank, also on one whose predict loop was skipped for lack of episodes
        # (fewer episodes left than ranks), so the hand-over is done with files, not collectives.
        if self._writer is None:
            return
        self._writer.close()
        self._writer = None
        (self.out_dir / f"{self._prefix}.done").touch()
        if not trainer.is_global_zero:
            return
        markers = [self.out_dir / f"{self._rank_prefix(r)}.done" for r in range(self._world)]
        deadline = time.monotonic() + self.merge_timeout_s
        while not all(m.exists() for m in markers):
            if time.monotonic() > deadline:
                missing = [m.name for m in markers if not m.exists()]
                raise DataError(f"{self.out_dir}: ranks did not finish within {self.merge_timeout_s} s: {missing}")
            time.sleep(0.2)
        index = merge_feature_indexes(self.out_dir)
        for m in markers:
            m.unlink()
        print(f"foresight extract: {len(index.episodes)} episodes in {self.out_dir / 'index.json'}", flush=True)
