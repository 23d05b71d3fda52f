"""RolloutDataModule: clips of K consecutive policy calls streamed from rollout shards, DDP-safe.

Training reads the shards of the selected episodes through WebDataset with the rank and world size
captured in the main process (``SplitByRank``), split by worker, shard shuffle, a clip shuffle
buffer and batching inside the dataset; the loader is cut to the same number of batches on every
rank in every epoch, so uneven shards never leave one rank waiting in an all-reduce. Validation
visits every held-out clip exactly once (episodes are dealt to ranks round-robin). See
docs/predictor.md for the choices (windows, short episodes, which split parts are used).
"""

from __future__ import annotations

import io
import itertools
import json
import logging
import math
import os
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import webdataset as wds
from lightning.pytorch import LightningDataModule

from foresight_pl.data.remote import exists, is_url, join, read_bytes
from foresight_pl.data.schema import ShardIndex, parse_key
from foresight_pl.data.shards import check_shard_files, decode_call, iter_raw_samples, not_in_index, read_index
from foresight_pl.data.splits import Splits, make_splits
from foresight_pl.errors import ConfigError, DataError

log = logging.getLogger(__name__)

TOKENS_FILE = "tokens.json"  # written beside index.json by `foresight cache-tokens` (foresight_pl.predictor)
SPLIT_PARTS = ("train", "val", "calib", "test")


# --------------------------------------------------------------------------------------------------
# Pure helpers: windows, sharding arithmetic, collation
# --------------------------------------------------------------------------------------------------


def clip_starts(num_calls: int, clip_len: int, stride: int, cover_tail: bool = True) -> list[int]:
    """First call index of every clip of one episode: 0, stride, 2·stride, … and, with `cover_tail`,
    one more clip ending at the last call so that no call at the end of the episode is left out.

    An episode shorter than `clip_len` has no clip (the caller decides what that means).
    """
    if clip_len < 1 or stride < 1:
        raise ConfigError(f"clip_len and stride must be >= 1, found clip_len={clip_len}, stride={stride}")
    if num_calls < clip_len:
        return []
    last = num_calls - clip_len
    starts = list(range(0, last + 1, stride))
    if cover_tail and starts[-1] != last:
        starts.append(last)
    return starts


def split_round_robin(items: Sequence[Any], part: int, parts: int) -> list[Any]:
    """Items part, part+parts, … (the same rule as webdataset's split_by_node/split_by_worker)."""
    return list(itertools.islice(items, part, None, parts))


class SplitByRank:
    """Picklable node splitter with rank and world size fixed in the main process.

    ``wds.split_by_node`` looks the rank up *inside* the loader worker, where spawn/forkserver workers
    see world size 1 and silently read every shard (specs/ecosystem.md §2.2).
    """

    def __init__(self, rank: int, world_size: int) -> None:
        self.rank, self.world_size = rank, world_size

    def __call__(self, src: Iterable[Any]) -> Iterator[Any]:
        yield from itertools.islice(src, self.rank, None, self.world_size)


def collate_clips(clips: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack a list of clips into a batch: tensors gain a leading B, strings and ints become lists."""
    batch: dict[str, Any] = {}
    for name in clips[0]:
        values = [clip[name] for clip in clips]
        if isinstance(values[0], torch.Tensor):
            batch[name] = torch.stack(values)
        elif values[0] is None:
            batch[name] = None
        else:
            batch[name] = values
    return batch


# --------------------------------------------------------------------------------------------------
# Episode plan: which episodes, which shards, how many clips (all from index.json, before any decode)
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodePlan:
    """The episodes one loader reads: id -> number of calls, and the shard files that hold them."""

    num_calls: dict[str, int]  # episode id -> calls, for the episodes this loader uses
    shard_files: list[str]  # paths of the shards holding at least one of these episodes, in index order
    shard_episodes: dict[str, list[str]]  # shard path -> the used episodes it holds, in stored order

    def clips_in(self, episodes: Iterable[str], clip_len: int, stride: int, cover_tail: bool) -> int:
        """Number of clips the given episodes yield."""
        return sum(len(clip_starts(self.num_calls[e], clip_len, stride, cover_tail)) for e in episodes)


def make_plan(shard_dir: str | Path, index: ShardIndex, episodes: Sequence[str]) -> EpisodePlan:
    """Shards and call counts of `episodes`, read from the shard index (no shard is opened)."""
    shard_dir = shard_dir if is_url(shard_dir) else Path(shard_dir)
    wanted = set(episodes)
    num_calls = {rec.episode_id: int(rec.num_calls) for rec in index.episodes if rec.episode_id in wanted}
    missing = sorted(wanted - set(num_calls))
    if missing:
        raise DataError(
            f"{len(missing)} episode(s) of the split are not in {join(shard_dir, 'index.json')}: "
            f"{', '.join(missing[:5])}{' …' if len(missing) > 5 else ''}. Was the split made for other shards?"
        )
    shard_files: list[str] = []
    shard_episodes: dict[str, list[str]] = {}
    for shard in index.shards:
        held = [e for e in shard.episodes if e in wanted]
        if held:
            path = str(join(shard_dir, shard.name))
            shard_files.append(path)
            shard_episodes[path] = held
    return EpisodePlan(num_calls=num_calls, shard_files=shard_files, shard_episodes=shard_episodes)


def rank_batches(
    plan: EpisodePlan,
    shard_files: Sequence[str],
    episodes: set[str] | None,
    *,
    num_workers: int,
    batch_size: int,
    clip_len: int,
    stride: int,
    cover_tail: bool,
    partial: bool,
) -> int:
    """Batches one pass over `shard_files` yields with per-worker batching (webdataset split_by_worker)."""
    total = 0
    for worker in range(max(1, num_workers)):
        clips = 0
        for shard in split_round_robin(shard_files, worker, max(1, num_workers)):
            held = [e for e in plan.shard_episodes[shard] if episodes is None or e in episodes]
            clips += plan.clips_in(held, clip_len, stride, cover_tail)
        total += math.ceil(clips / batch_size) if partial else clips // batch_size
    return total


# --------------------------------------------------------------------------------------------------
# Streaming stages (run inside loader workers)
# --------------------------------------------------------------------------------------------------


def expand_shards(shards: Iterable[dict[str, Any]]) -> Iterator[dict[str, Any]]:
    """WebDataset stage: {"url": shard} items -> raw call samples {"__key__", "__url__", ext: bytes}, in order.

    Uses the data package's strict tar reader (foresight_pl.data.shards.iter_raw_samples): it reports a
    truncated shard by name and parses headers about 6x faster than tarfile, which dominated loading.
    """
    for item in shards:
        yield from iter_raw_samples(item["url"])


class KeepEpisodes:
    """Picklable filter on raw samples: keep calls of the given episodes (checked on the key, before decoding).

    A call of an episode that index.json does not list at all is a DataError, not skipped: the shards and
    their index disagree, and training on the rest would lose data in silence.
    """

    def __init__(self, episodes: Iterable[str], known: Iterable[str] | None = None) -> None:
        self.episodes = frozenset(episodes)
        self.known = None if known is None else frozenset(known)

    def __call__(self, sample: dict[str, Any]) -> bool:
        episode_id = parse_key(sample["__key__"])[0]
        if self.known is not None and episode_id not in self.known:
            raise not_in_index(sample, episode_id)
        return episode_id in self.episodes


def decode_token_call(sample: dict[str, Any]) -> dict[str, Any]:
    """Decode one raw sample of a token-cache shard (written by `foresight cache-tokens`)."""
    meta = json.loads(sample["meta.json"])
    state = sample.get("state.npy")
    out = {
        "key": sample["__key__"],
        "episode_id": meta["episode_id"],
        "t": int(meta["t"]),
        "num_calls": int(meta["num_calls"]),
        "tokens": np.load(io.BytesIO(sample["tokens.npy"])),
        "chunk": np.load(io.BytesIO(sample["chunk.npy"])),
        "state": None if state is None else np.load(io.BytesIO(state)),
        "url": sample.get("__url__"),
    }
    for name in ("tokens", "chunk", "state"):
        arr = out[name]
        if arr is not None and arr.dtype.kind == "f" and not np.isfinite(arr).all():
            bad = [int(i) for i in np.argwhere(~np.isfinite(arr))[0]]
            raise DataError(
                f"shard {Path(str(out['url'])).name}: key {out['key']}: {name}.npy: expected finite values, found "
                f"{arr[tuple(bad)]} at index {bad} (episode {out['episode_id']}, call {out['t']})"
            )
    return out


class DecodeRolloutCall:
    """Picklable decode stage: raw sample -> Call (foresight_pl.data.shards.decode_call, checked against the index)."""

    def __init__(self, index: ShardIndex) -> None:
        self.index = index

    def __call__(self, sample: dict[str, Any]) -> dict[str, Any]:
        call = dict(decode_call(sample, self.index, decode_views=False))  # the predictor sees frame.* only
        call["url"] = sample.get("__url__")
        return call


class ClipAssembler:
    """Turn a stream of calls (episodes whole and in order) into clips of `clip_len` consecutive calls.

    Only the last `clip_len` prepared calls are kept in memory, so an 800-call episode costs the same
    as an 8-call one. A call out of order or an episode cut short raises DataError naming the shard.
    """

    def __init__(
        self,
        num_calls: dict[str, int],
        *,
        clip_len: int,
        stride: int,
        cover_tail: bool,
        use_tokens: bool,
        use_state: bool,
        preprocess: Callable[[np.ndarray], torch.Tensor] | None = None,
    ) -> None:
        self.num_calls = num_calls
        self.clip_len, self.stride, self.cover_tail = clip_len, stride, cover_tail
        self.use_tokens, self.use_state = use_tokens, use_state
        self.preprocess = preprocess

    def _prepare(self, call: dict[str, Any]) -> dict[str, Any]:
        if self.use_tokens:
            # float16 on disk; float32 for the loss (the cast is cheap next to the predictor).
            obs = torch.from_numpy(np.asarray(call["tokens"], dtype=np.float32))
        elif self.preprocess is not None:
            obs = self.preprocess(np.asarray(call["frame"])[None])[0]  # (H, W, 3) uint8 -> (3, h, w)
        else:
            obs = torch.from_numpy(np.ascontiguousarray(call["frame"]))  # uint8 (H, W, 3), preprocessed on device
        state = call.get("state")
        if self.use_state and state is None:
            raise DataError(
                f"use_state=True but call {call['key']!r} in {call.get('url')} has no state.npy; "
                "set use_state: false or convert the rollouts with states"
            )
        return {
            "obs": obs,
            "chunk": torch.from_numpy(np.asarray(call["chunk"], dtype=np.float32)),
            "state": torch.from_numpy(np.asarray(state, dtype=np.float32)) if self.use_state else None,
        }

    def _clip(self, window: deque, episode_id: str, start: int) -> dict[str, Any]:
        obs = torch.stack([c["obs"] for c in window])
        return {
            "key": f"{episode_id}@{start:05d}",
            "episode_id": episode_id,
            "start": start,
            ("tokens" if self.use_tokens else "frames"): obs,
            "chunks": torch.stack([c["chunk"] for c in window]),
            "states": torch.stack([c["state"] for c in window]) if self.use_state else None,
        }

    def __call__(self, calls: Iterator[dict[str, Any]]) -> Iterator[dict[str, Any]]:
        window: deque = deque(maxlen=self.clip_len)
        current: str | None = None
        expected = 0
        ends: set[int] = set()
        url = None

        def check_complete() -> None:
            if current is not None and expected != self.num_calls[current]:
                raise DataError(
                    f"episode {current!r} in {url} stops after {expected} of {self.num_calls[current]} calls "
                    "(index.json); an episode must be stored whole in one shard"
                )

        for call in calls:
            eid, t = call["episode_id"], int(call["t"])
            if eid != current:
                check_complete()
                current, expected, url = eid, 0, call.get("url")
                window.clear()
                ends = {
                    s + self.clip_len - 1
                    for s in clip_starts(self.num_calls[eid], self.clip_len, self.stride, self.cover_tail)
                }
            if t != expected:
                raise DataError(
                    f"episode {eid!r} in {call.get('url')}: call t={t} where t={expected} was expected "
                    "(calls must be stored in order, DESIGN §3.1)"
                )
            window.append(self._prepare(call))
            expected += 1
            if t in ends:
                yield self._clip(window, eid, t - self.clip_len + 1)
        check_complete()


# --------------------------------------------------------------------------------------------------
# The DataModule
# --------------------------------------------------------------------------------------------------


class RolloutDataModule(LightningDataModule):
    """Clips of `clip_len` consecutive policy calls from the rollout (or token-cache) shards of one split.

    Args:
        shards: directory with ``index.json`` and the ``*.tar`` rollout shards, or a token cache written
            by ``foresight cache-tokens`` (recognised by its ``tokens.json``).
        clip_len: K, calls per clip (the predictor sees K frames and K action chunks).
        stride: calls between the starts of two clips of an episode; default K (non-overlapping windows).
        cover_tail: add a last clip ending at the final call when (T − K) is not a multiple of `stride`.
        batch_size: clips per batch on each rank (the effective batch is batch_size × world size).
        val_batch_size: clips per validation batch (default: batch_size).
        num_workers: loader worker processes per rank (capped by the shards each rank reads).
        split_file: split file (``foresight data split``); default ``<shards>/splits.json``.
        round: cross-validation round r; fold r is the test set and is never read.
        train_parts: parts of round r the predictor trains on (all non-test parts but the validation one).
        val_parts: held-out parts for the validation loss, each clip once.
        short_episodes: what to do with episodes shorter than `clip_len`: ``error`` raises DataError
            listing them; ``skip`` leaves them out and logs their ids (they are reported in
            ``skipped_episodes``).
        action_dim: expected action width A; shards with another width raise ConfigError (None or auto: no check).
        chunk_len: expected chunk length H; shards with another length raise ConfigError (None or auto: no check).
        use_state: also yield the proprioceptive states (the shards must have them).
        shuffle_buffer: clips in each worker's shuffle buffer (0: no clip shuffle).
        seed: seed of the shard and clip shuffles (folded with the epoch inside the workers).
    """

    def __init__(
        self,
        shards: str,
        *,
        clip_len: int = 8,
        stride: int | None = None,
        cover_tail: bool = True,
        batch_size: int = 16,
        val_batch_size: int | None = None,
        num_workers: int = 2,
        split_file: str | None = None,
        round: int = 0,
        train_parts: Sequence[str] = ("train", "calib"),
        val_parts: Sequence[str] = ("val",),
        short_episodes: Literal["error", "skip"] = "error",
        action_dim: int | Literal["auto"] | None = None,
        chunk_len: int | Literal["auto"] | None = None,
        use_state: bool = False,
        shuffle_buffer: int = 64,
        seed: int = 0,
    ) -> None:
        super().__init__()

        # a URL (http(s), s3, gs, any fsspec URL) stays a string: Path would fold its '//'
        self.shard_dir: Any = shards if is_url(shards) else Path(shards)
        self.clip_len = int(clip_len)
        self.stride = int(stride) if stride is not None else self.clip_len
        self.cover_tail = cover_tail
        self.batch_size = int(batch_size)
        self.val_batch_size = int(val_batch_size or batch_size)
        self.num_workers = int(num_workers)
        self.round = int(round)
        self.train_parts, self.val_parts = tuple(train_parts), tuple(val_parts)
        self.short_episodes = short_episodes
        self.use_state = use_state
        self.shuffle_buffer = int(shuffle_buffer)
        self.seed = int(seed)
        self.preprocess: Callable[[np.ndarray], torch.Tensor] | None = None
        self._check_args()

        self.index = self._read_index()
        self.tokens_info: dict[str, Any] | None = self._read_tokens_info()
        self.use_tokens = self.tokens_info is not None
        if not self.use_tokens:
            check_shard_files(self.shard_dir, self.index)  # a tar that differs from its index is never read
        self.action_dim = int(self.index.action_dim)
        self.chunk_len = int(self.index.chunk_len)
        self.state_dim = self.index.state_dim
        self.image_size = tuple(self.index.image_size)
        # "auto" (the shards' own values) checks nothing, like None
        action_dim = None if action_dim == "auto" else action_dim
        chunk_len = None if chunk_len == "auto" else chunk_len
        self.check_compatible(action_dim=action_dim, chunk_len=chunk_len, where="the data config")
        if use_state and self.state_dim is None:
            raise ConfigError(f"use_state=True but {join(self.shard_dir, 'index.json')} has state_dim null (no states)")

        self.split_file: Any = Path(split_file) if split_file else join(self.shard_dir, "splits.json")
        train_ids, val_ids = self._split_episodes()
        if self.val_parts and not val_ids:
            # Known now; the validation loader is only built at the first validation, after a whole epoch.
            raise ConfigError(
                f"round {self.round} of {self.split_file} has no episodes in the validation part(s) "
                f"{list(self.val_parts)}: the validation loss would fail after the first epoch; fix the splits file or "
                "choose val_parts that hold episodes"
            )
        self.skipped_episodes: dict[str, int] = {}
        train_ids = self._handle_short(train_ids, "train")
        val_ids = self._handle_short(val_ids, "val")
        self.train_plan = make_plan(self.shard_dir, self.index, train_ids)
        self.val_plan = make_plan(self.shard_dir, self.index, val_ids)
        self.train_episodes, self.val_episodes = train_ids, val_ids
        self.num_train_clips = self.train_plan.clips_in(train_ids, self.clip_len, self.stride, self.cover_tail)
        self.num_val_clips = self.val_plan.clips_in(val_ids, self.clip_len, self.stride, self.cover_tail)
        self.batches_per_epoch: int | None = None  # set by train_dataloader() (depends on world size)
        self.val_batches: int | None = None

    # ------------------------------------------------------------------ checks made before training
    def _check_args(self) -> None:
        if self.clip_len < 2:
            raise ConfigError(f"clip_len must be >= 2 (one transition), found {self.clip_len}")
        if self.stride < 1:
            raise ConfigError(f"stride must be >= 1, found {self.stride}")
        if self.batch_size < 1 or self.val_batch_size < 1:
            raise ConfigError(f"batch sizes must be >= 1, found {self.batch_size} and {self.val_batch_size}")
        if self.short_episodes not in ("error", "skip"):
            raise ConfigError(f"short_episodes must be 'error' or 'skip', found {self.short_episodes!r}")
        for part in (*self.train_parts, *self.val_parts):
            if part not in SPLIT_PARTS:
                raise ConfigError(f"unknown split part {part!r}; expected one of {SPLIT_PARTS}")
        if "test" in (*self.train_parts, *self.val_parts):
            raise ConfigError("the test fold of a round must not be read by the AC predictor (DESIGN §3.3)")
        if set(self.train_parts) & set(self.val_parts):
            raise ConfigError(f"train_parts {self.train_parts} and val_parts {self.val_parts} overlap")

    def _read_index(self) -> ShardIndex:
        return read_index(self.shard_dir)  # DataError naming index.json when it is missing or bad

    def _read_tokens_info(self) -> dict[str, Any] | None:
        path = join(self.shard_dir, TOKENS_FILE)
        if is_url(path):
            return json.loads(read_bytes(path)) if exists(path) else None
        return json.loads(path.read_text()) if path.is_file() else None

    def check_compatible(self, *, action_dim: int | None, chunk_len: int | None, where: str) -> None:
        """Raise ConfigError when the configured action width or chunk length differ from the shards'."""
        index_path = join(self.shard_dir, "index.json")
        if action_dim is not None and int(action_dim) != self.action_dim:
            raise ConfigError(
                f"action_dim mismatch: {where} says {action_dim} but the shards in {index_path} have "
                f"action_dim {self.action_dim}"
            )
        if chunk_len is not None and int(chunk_len) != self.chunk_len:
            raise ConfigError(
                f"chunk_len mismatch: {where} says {chunk_len} but the shards in {index_path} have "
                f"chunk_len {self.chunk_len}"
            )

    def _split_episodes(self) -> tuple[list[str], list[str]]:
        if is_url(self.split_file) and exists(self.split_file):
            splits = Splits.from_text(read_bytes(self.split_file), str(self.split_file))
        elif not is_url(self.split_file) and self.split_file.is_file():
            splits = Splits.from_path(self.split_file)
        else:
            # Splits are deterministic from (episode ids, seed), so the default split is reproducible.
            log.warning("no split file at %s: using make_splits(index) with its defaults", self.split_file)
            splits = make_splits(self.index)
        splits.check_against(self.index)
        train = [e for part in self.train_parts for e in splits.episodes(self.round, part)]
        val = [e for part in self.val_parts for e in splits.episodes(self.round, part)]
        if not train:
            raise DataError(f"round {self.round} of {self.split_file} has no episodes in parts {self.train_parts}")
        return train, val

    def _handle_short(self, episodes: list[str], which: str) -> list[str]:
        num_calls = {rec.episode_id: int(rec.num_calls) for rec in self.index.episodes}
        short = {e: num_calls[e] for e in episodes if e in num_calls and num_calls[e] < self.clip_len}
        if not short:
            return episodes
        listing = ", ".join(f"{e} ({n} calls)" for e, n in list(short.items())[:10])
        if self.short_episodes == "error":
            raise DataError(
                f"{len(short)} {which} episode(s) in {self.shard_dir} are shorter than clip_len={self.clip_len}: "
                f"{listing}{' …' if len(short) > 10 else ''}. Lower clip_len or set short_episodes: skip"
            )
        log.warning("skipping %d %s episode(s) shorter than clip_len=%d: %s", len(short), which, self.clip_len, listing)
        self.skipped_episodes.update(short)
        return [e for e in episodes if e not in short]

    # ------------------------------------------------------------------ wiring with the model
    def set_preprocess(self, fn: Callable[[np.ndarray], torch.Tensor] | None) -> None:
        """Frame preprocessing run in the loader workers: uint8 (K, H, W, 3) -> float (K, 3, h, w)."""
        self.preprocess = fn

    def _rank_world(self) -> tuple[int, int]:
        # Read in the main process of each rank; workers only see the captured numbers.
        trainer = getattr(self, "trainer", None)
        if trainer is not None:
            return int(trainer.global_rank), int(trainer.world_size)
        return 0, 1

    def _stages(self, num_calls: dict[str, int]) -> tuple[Callable, ClipAssembler]:
        decode = decode_token_call if self.use_tokens else DecodeRolloutCall(self.index)
        assembler = ClipAssembler(
            num_calls,
            clip_len=self.clip_len,
            stride=self.stride,
            cover_tail=self.cover_tail,
            use_tokens=self.use_tokens,
            use_state=self.use_state,
            preprocess=None if self.use_tokens else self.preprocess,
        )
        return decode, assembler

    # ------------------------------------------------------------------ loaders
    def train_dataloader(self) -> wds.WebLoader:
        """Equal-length training loader: `batches_per_epoch` batches on every rank, ranks on disjoint shards."""
        rank, world = self._rank_world()
        plan = self.train_plan
        if len(plan.shard_files) < world:
            raise ConfigError(
                f"{len(plan.shard_files)} shard(s) hold training episodes but there are {world} ranks: every "
                "rank needs its own shard; write smaller shards (foresight data ... --max-calls-per-shard)"
            )
        self.batches_per_epoch = self.num_train_clips // (world * self.batch_size)
        if self.batches_per_epoch < 1:
            raise ConfigError(
                f"{self.num_train_clips} training clips cannot fill one batch of {self.batch_size} on each of "
                f"{world} rank(s); lower batch_size or add episodes"
            )
        rank_shards = split_round_robin(plan.shard_files, rank, world)
        workers = min(self.num_workers, len(rank_shards))
        per_pass = rank_batches(
            plan,
            rank_shards,
            None,
            num_workers=workers,
            batch_size=self.batch_size,
            clip_len=self.clip_len,
            stride=self.stride,
            cover_tail=self.cover_tail,
            partial=False,
        )
        if per_pass < 1:
            # with_epoch would otherwise spin forever on a rank whose workers never fill a batch.
            raise ConfigError(
                f"rank {rank} reads {len(rank_shards)} shard(s) that give no full batch of {self.batch_size} in "
                f"any of its {max(workers, 1)} worker(s); lower batch_size or num_workers, or write larger shards"
            )
        decode, assembler = self._stages(plan.num_calls)
        stages: list[Any] = [
            wds.SimpleShardList(plan.shard_files),
            SplitByRank(rank, world),  # rank and world fixed here, in the main process
            wds.split_by_worker,
            # seed + epoch (the stage counts its runs in each persistent worker): a new, reproducible shard order
            wds.filters.detshuffle(len(plan.shard_files), initial=len(plan.shard_files), seed=self.seed),
            expand_shards,
            wds.select(KeepEpisodes(plan.num_calls, self.index.episode_ids)),
            wds.map(decode),
            assembler,
        ]
        if self.shuffle_buffer > 0:
            stages.append(
                wds.filters.detshuffle(self.shuffle_buffer, initial=self.shuffle_buffer, seed=self.seed + 1 + rank)
            )
        stages.append(wds.batched(self.batch_size, collation_fn=collate_clips, partial=False))
        dataset = wds.DataPipeline(*stages)
        loader = wds.WebLoader(dataset, batch_size=None, num_workers=workers, persistent_workers=workers > 0)
        return loader.with_epoch(self.batches_per_epoch).with_length(self.batches_per_epoch, silent=True)

    def val_dataloader(self) -> wds.WebLoader:
        """Deterministic validation: held-out episodes dealt to ranks round-robin, every clip exactly once."""
        rank, world = self._rank_world()
        if len(self.val_episodes) < world:
            raise ConfigError(
                f"{len(self.val_episodes)} validation episode(s) for {world} ranks: every rank needs at least one "
                f"(parts {self.val_parts} of round {self.round} in {self.split_file})"
            )
        mine = set(split_round_robin(self.val_episodes, rank, world))
        shards = [s for s in self.val_plan.shard_files if any(e in mine for e in self.val_plan.shard_episodes[s])]
        workers = min(self.num_workers, len(shards))
        self.val_batches = rank_batches(
            self.val_plan,
            shards,
            mine,
            num_workers=workers,
            batch_size=self.val_batch_size,
            clip_len=self.clip_len,
            stride=self.stride,
            cover_tail=self.cover_tail,
            partial=True,
        )
        num_calls = {e: n for e, n in self.val_plan.num_calls.items() if e in mine}
        decode, assembler = self._stages(num_calls)
        dataset = wds.DataPipeline(
            wds.SimpleShardList(shards),
            wds.split_by_worker,
            expand_shards,
            wds.select(KeepEpisodes(mine, self.index.episode_ids)),
            wds.map(decode),
            assembler,
            wds.batched(self.val_batch_size, collation_fn=collate_clips, partial=True),
        )
        loader = wds.WebLoader(dataset, batch_size=None, num_workers=workers, persistent_workers=workers > 0)
        return loader.with_length(self.val_batches, silent=True)

    def describe(self) -> dict[str, Any]:
        """Counts for logs and docs: episodes, clips, shards and skipped short episodes."""
        return {
            "shards": str(self.shard_dir),
            "tokens_cache": self.use_tokens,
            "round": self.round,
            "train_episodes": len(self.train_episodes),
            "val_episodes": len(self.val_episodes),
            "train_clips": self.num_train_clips,
            "val_clips": self.num_val_clips,
            "train_shards": len(self.train_plan.shard_files),
            "skipped_short_episodes": dict(self.skipped_episodes),
            "pid": os.getpid(),
        }
