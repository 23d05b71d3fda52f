"""FeatureDataModule: feature shards + a split file -> padded episode batches for detector training."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from torch.utils.data import DataLoader, Dataset

from foresight_pl.data.remote import exists, is_url, join, read_bytes
from foresight_pl.data.splits import Splits
from foresight_pl.errors import ConfigError, DataError
from foresight_pl.features.kinds import concat_kinds, kind_parts
from foresight_pl.features.shards import iter_feature_episodes, read_feature_index

PARTS: tuple[str, ...] = ("train", "val", "calib", "test")


class EpisodeDataset(Dataset):
    """In-memory episodes of one split part; item i is a dict with x (T, D) float32 and the episode fields."""

    def __init__(self, items: Sequence[dict[str, Any]]) -> None:
        self.items = list(items)

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self.items[i]


def pad_collate(items: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Right-pad episodes to the longest: B × (T_i, D) -> x (B, T, D), mask (B, T) bool, label (B,), length (B,)."""
    lengths = [int(it["x"].shape[0]) for it in items]
    batch, longest, dim = len(items), max(lengths), int(items[0]["x"].shape[1])
    x = torch.zeros(batch, longest, dim, dtype=torch.float32)
    mask = torch.zeros(batch, longest, dtype=torch.bool)
    for i, it in enumerate(items):
        x[i, : lengths[i]] = it["x"]
        mask[i, : lengths[i]] = True
    return {
        "x": x,
        "mask": mask,
        # Only x is required, so bare {"x": tensor} episodes can be scored (labels then read as -1).
        "label": torch.tensor([float(it.get("label", -1)) for it in items]),
        "length": torch.tensor(lengths),
        "episode_id": [it.get("episode_id") for it in items],
        "task": [it.get("task") for it in items],
        "failure_onset": [it.get("failure_onset") for it in items],
        # each rollout's loss weight (1 unless the data module was given episode_weights)
        "weight": torch.tensor([float(it.get("weight", 1.0)) for it in items]),
    }


def _load_split(path: str | Path, round: int) -> dict[str, list[str]]:
    if not (exists(path) if is_url(path) else Path(path).is_file()):
        raise DataError(f"split file {path} not found (run `foresight data split`, or pass --data.splits)")
    splits = Splits.from_text(read_bytes(path), str(path)) if is_url(path) else Splits.from_path(path)
    return {part: list(splits.episodes(round, part)) for part in PARTS}


class FeatureDataModule(pl.LightningDataModule):
    """Episodes of one feature kind, split by round into train / val / calib / test, padded with a mask.

    The whole split is read into memory in ``setup``: one episode is a few hundred calls × D floats
    (850 × 1408 float32 ≈ 5 MB at BEHAVIOR-1K's longest), data sets hold hundreds to a few thousand
    episodes, and every epoch revisits all of them, so streaming the tars each epoch would only add
    decoding. A plain map-style DataLoader then gets shuffling and Lightning's DistributedSampler for free.

    Args:
        features_dir: feature-shard directory (``features.shards`` format, with index.json).
        splits: split file (``data.splits`` format); default ``<features_dir>/splits.json``.
        round: cross-validation round r (fold r is the test set).
        kind: feature kind fed to the detector: ``predicted`` (z_p), ``hidden`` (z_h), ``policy``, ``pixels``,
            or several joined by "+" (e.g. ``hidden+pixels``), concatenated per call in that order.
        batch_size: episodes per training batch.
        eval_batch_size: episodes per val / calib / test batch (default: batch_size).
        num_workers: DataLoader workers (0 is fastest for in-memory tensors).
        split_episodes: instead of a split file, the episode ids per part {"train": [...], ...}.
        episode_weights: loss weight per episode id (others 1), e.g. the train-only episodes of other tasks;
            carried as each item's and batch's ``weight``.
    """

    def __init__(
        self,
        features_dir: str,
        splits: str | None = None,
        round: int = 0,
        kind: str = "predicted",
        batch_size: int = 32,
        eval_batch_size: int | None = None,
        num_workers: int = 0,
        split_episodes: dict[str, list[str]] | None = None,
        episode_weights: Mapping[str, float] | None = None,
    ) -> None:
        super().__init__()
        self.kind_parts = kind_parts(kind, "data.kind")
        if batch_size < 1 or (eval_batch_size is not None and eval_batch_size < 1):
            raise ConfigError(f"data.batch_size: expected a positive integer, found {batch_size}/{eval_batch_size}")
        if round < 0:
            raise ConfigError(f"data.round: expected a non-negative round, found {round}")

        # a URL (http(s), s3, gs, any fsspec URL) stays a string: Path would fold its '//'
        self.features_dir: Any = features_dir if is_url(features_dir) else Path(features_dir)
        self.splits_path: Any = (
            (splits if is_url(splits) else Path(splits)) if splits else join(self.features_dir, "splits.json")
        )
        self.round = round
        self.kind = kind
        self.batch_size = batch_size
        self.eval_batch_size = eval_batch_size or batch_size
        if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 0:
            raise ConfigError(
                f"data.num_workers: expected a non-negative integer (0: load in-process), found {num_workers!r}"
            )
        self.num_workers = num_workers
        self._split_episodes = split_episodes
        self.episode_weights = dict(episode_weights or {})
        bad = {e: w for e, w in self.episode_weights.items() if not (w > 0 and w == w and w != float("inf"))}
        if bad:
            raise ConfigError(f"data.episode_weights: expected finite positive weights, found {bad}")
        self.index = read_feature_index(self.features_dir)
        absent = [k for k in self.kind_parts if k not in self.index.feature_dims]
        if absent:
            what = "is not in the shards" if len(self.kind_parts) == 1 else f"needs {absent}, not in the shards"
            hint = (
                " (write them with `foresight extract ... --model.init_args.pixel_size 16` / `edge_grid 8`, or add "
                "them to these features with foresight_pl.features.frame_shards.add_pixel_features)"
                if {"pixels", "edges"} & set(absent)
                else ""
            )
            raise DataError(
                f"feature directory {self.features_dir}: requested feature kind {kind!r} {what}, "
                f"which hold {self.index.kinds}{hint}"
            )
        #: Width D of the chosen kind(s) (read from index.json, so a model can be sized before setup).
        self.feature_dim: int = sum(self.index.feature_dims[k] for k in self.kind_parts)
        self._parts: dict[str, list[dict[str, Any]]] | None = None

    # -- data -----------------------------------------------------------------------------------------

    def split_ids(self) -> dict[str, list[str]]:
        """Episode ids of every part of this round: {"train", "val", "calib", "test"} -> ids."""
        if self._split_episodes is not None:
            missing = [p for p in PARTS if p not in self._split_episodes]
            if missing:
                raise ConfigError(f"data.split_episodes: expected parts {list(PARTS)}, missing {missing}")
            return {p: list(self._split_episodes[p]) for p in PARTS}
        return _load_split(self.splits_path, self.round)

    def setup(self, stage: str | None = None) -> None:
        """Read every episode of the round's split into memory (once) and check the parts."""
        if self._parts is not None:
            return
        ids = self.split_ids()
        wanted = {e for part in ids.values() for e in part}
        loaded: dict[str, dict[str, Any]] = {}
        for ep in iter_feature_episodes(self.features_dir, sorted(wanted), kinds=self.kind_parts):
            x = concat_kinds(ep["features"], self.kind_parts, f"episode {ep['episode_id']} ({ep['shard']})")
            loaded[ep["episode_id"]] = {
                "x": torch.from_numpy(x),
                "label": ep["label"],
                "episode_id": ep["episode_id"],
                "task": ep["task"],
                "policy": ep["policy"],
                "failure_onset": ep["failure_onset"],
                "num_calls": ep["num_calls"],
                "weight": float(self.episode_weights.get(ep["episode_id"], 1.0)),
            }
        self._parts = {part: [loaded[e] for e in ids[part]] for part in PARTS}
        where = f"split {self.splits_path if self._split_episodes is None else 'split_episodes'} round {self.round}"
        for part in ("train", "val"):
            labels = {int(it["label"]) for it in self._parts[part]}
            if labels != {0, 1}:
                raise DataError(
                    f"{where}: the {part} part needs failures and successes (class weights, val/auroc), "
                    f"found {len(self._parts[part])} episodes with labels {sorted(labels)}"
                )

    def episodes(self, part: str) -> list[dict[str, Any]]:
        """In-memory episodes of one part (setup runs on first use): dicts with x (T, D), label, episode_id, ..."""
        if part not in PARTS:
            raise ConfigError(f"split part: expected one of {list(PARTS)}, found {part!r}")
        self.setup()
        assert self._parts is not None
        return self._parts[part]

    def class_counts(self, part: str = "train") -> tuple[int, int]:
        """(successes, failures) in one part."""
        labels = [int(it["label"]) for it in self.episodes(part)]
        return labels.count(0), labels.count(1)

    def class_weight_sums(self, part: str = "train") -> tuple[float, float]:
        """(successes, failures) in one part, each episode counted by its weight (= class_counts when all are 1)."""
        items = self.episodes(part)
        return tuple(float(sum(it["weight"] for it in items if int(it["label"]) == y)) for y in (0, 1))  # type: ignore[return-value]

    # -- loaders --------------------------------------------------------------------------------------

    def _loader(self, part: str, shuffle: bool, batch_size: int) -> DataLoader:
        items = self.episodes(part)
        if not items:
            raise DataError(f"split round {self.round}: the {part} part is empty")
        return DataLoader(
            EpisodeDataset(items),
            batch_size=batch_size,
            shuffle=shuffle,
            num_workers=self.num_workers,
            collate_fn=pad_collate,
            persistent_workers=self.num_workers > 0,
        )

    def train_dataloader(self) -> DataLoader:
        """Shuffled training episodes."""
        return self._loader("train", True, self.batch_size)

    def val_dataloader(self) -> DataLoader:
        """Validation episodes (model selection by val/auroc)."""
        return self._loader("val", False, self.eval_batch_size)

    def calib_dataloader(self) -> DataLoader:
        """Calibration episodes, all labels (the band uses only the successes)."""
        return self._loader("calib", False, self.eval_batch_size)

    def test_dataloader(self) -> DataLoader:
        """Test episodes (fold r)."""
        return self._loader("test", False, self.eval_batch_size)

    def predict_dataloader(self) -> DataLoader:
        """The test episodes again, for `foresight predict`."""
        return self.test_dataloader()
