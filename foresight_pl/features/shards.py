"""Feature shards (DESIGN §3.2): world-model features of whole episodes, the input of detectors and baselines.

Layout of a feature directory::

    <dir>/features-000000.tar        WebDataset shards; one sample per episode, key <episode_id>:
                                       hidden.npy      float16 [T, D]   z_h(t), pooled encoder latent
                                       predicted.npy   float16 [T, D]   z_p(t), pooled predicted latent
                                       policy.npy      float16 [T, Dp]  optional policy embedding
                                       pixels.npy      float16 [T, Dk]  optional frame kinds: pooled pixels,
                                       edges.npy                        colour edges (foresight_pl.features.kinds)
                                       meta.json       episode fields + backbone info + kinds
    <dir>/features.part.json         the writer's own index part (one per prefix, e.g. one per DDP rank)
    <dir>/index.json                 merged index: feature dims, kinds, shards, one row per episode

The kinds (``hidden``, ``predicted``, ``policy``, ``pixels``, ``edges``) are those of the one table in
foresight_pl.features.kinds. In a record (the writer's input) the arrays sit under the kinds' names, except
that the policy embedding is ``policy_features`` (``policy`` is the policy's *name*, as in
``data.schema.Episode``); a nested ``features={kind: array}`` dict works too.

Every episode of one directory carries the same kinds with the same widths; the writer refuses a
record that differs, and the reader checks shapes against the index, so nothing is padded or dropped
silently. Arrays are stored as float16 (halving the size; detector inputs are far coarser than that)
and read back as float32.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from foresight_pl.data.io import write_json_atomic
from foresight_pl.data.remote import file_size, is_url, join, read_bytes
from foresight_pl.data.schema import EpisodeFacts
from foresight_pl.data.shards import iter_raw_samples
from foresight_pl.errors import DataError
from foresight_pl.features.kinds import FLOAT16_MAX, KINDS, RECORD_KEYS, STORAGE_DTYPE

INDEX_FILE = "index.json"
PART_SUFFIX = ".part.json"
INDEX_FORMAT = "foresight-features"
INDEX_VERSION = 1
# Same rule as rollout shards: WebDataset cuts keys at the first "." and "/" would make folders.
_EPISODE_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\-]*$")
_PREFIX_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\-]*$")
EPISODE_FIELDS = ("episode_id", "label", "task", "policy", "num_calls", "failure_onset", "exec_horizon")


@dataclass
class FeatureEpisode(EpisodeFacts):
    """One row of a feature index.json: the shared episode facts (no source metadata) and its shard."""


@dataclass
class FeatureShard:
    """One shard of index.json: file name (relative), byte count, episodes in order."""

    name: str
    num_bytes: int
    episodes: list[str]


@dataclass
class FeatureIndex:
    """index.json of a feature directory: dims per kind, backbone info, shards and episodes."""

    feature_dims: dict[str, int]
    backbone: dict[str, Any]
    shards: list[FeatureShard] = field(default_factory=list)
    episodes: list[FeatureEpisode] = field(default_factory=list)
    format: str = INDEX_FORMAT
    version: int = INDEX_VERSION

    @property
    def kinds(self) -> list[str]:
        """Feature kinds every episode carries, in the canonical order."""
        return [k for k in KINDS if k in self.feature_dims]

    def episode(self, episode_id: str) -> FeatureEpisode:
        """The row of one episode; DataError naming the directory's size if unknown."""
        rows = {row.episode_id: row for row in self.episodes}
        if episode_id in rows:
            return rows[episode_id]
        raise DataError(f"feature index: no episode {episode_id!r} among {len(self.episodes)} episodes")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (the on-disk layout of index.json)."""
        return {
            "format": self.format,
            "version": self.version,
            "kinds": self.kinds,
            "feature_dims": dict(self.feature_dims),
            "backbone": self.backbone,
            "num_episodes": len(self.episodes),
            "shards": [asdict(s) for s in self.shards],
            "episodes": [asdict(e) for e in self.episodes],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "index.json") -> FeatureIndex:
        """Parse index.json content; DataError on a wrong format or missing keys."""
        if d.get("format") != INDEX_FORMAT:
            raise DataError(f"{where}: expected format {INDEX_FORMAT!r}, found {d.get('format')!r}")
        try:
            return cls(
                feature_dims={str(k): int(v) for k, v in d["feature_dims"].items()},
                backbone=dict(d["backbone"]),
                shards=[FeatureShard(**s) for s in d["shards"]],
                episodes=[FeatureEpisode(**e) for e in d["episodes"]],
                version=int(d.get("version", INDEX_VERSION)),
            )
        except (KeyError, TypeError) as err:
            raise DataError(f"{where}: malformed feature index ({err})") from err

    def write(self, path: str | Path) -> Path:
        """Write atomically (temp file + rename) so readers never see half an index."""
        return write_json_atomic(path, self.to_dict())


def checkpoint_hash(path: str | Path, length: int = 16) -> str:
    """First `length` hex digits of the SHA-256 of a file, to record which checkpoint made the features."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:length]


# -- writing -----------------------------------------------------------------------------------------


def _get(record: Any, key: str, default: Any = None) -> Any:
    if isinstance(record, Mapping):
        return record.get(key, default)
    return getattr(record, key, default)


def _record_arrays(record: Any, where: str) -> dict[str, np.ndarray]:
    nested = _get(record, "features")
    arrays: dict[str, Any] = {}
    for kind in KINDS:
        value = nested.get(kind) if isinstance(nested, Mapping) else None
        if value is None:
            value = _get(record, RECORD_KEYS[kind])
            if kind == "policy" and isinstance(value, str):  # the policy name, not features
                value = None
        if value is not None:
            if hasattr(value, "detach"):
                value = value.detach().cpu().numpy()
            arrays[kind] = np.asarray(value)
    if not arrays:
        raise DataError(f"{where}: no feature arrays found; expected some of {list(RECORD_KEYS.values())}")
    return arrays


def _episode_row(record: Any, arrays: dict[str, np.ndarray], shard: str, where: str) -> FeatureEpisode:
    episode_id = _get(record, "episode_id")
    if not isinstance(episode_id, str) or not _EPISODE_ID_RE.match(episode_id):
        raise DataError(f"{where}episode_id: expected letters, digits, '_' or '-' (no '.', '/'), found {episode_id!r}")
    label = _get(record, "label")
    if isinstance(label, bool) or label not in (0, 1):
        raise DataError(f"{where}label: expected 0 (success) or 1 (failure), found {label!r}")
    num_calls = next(iter(arrays.values())).shape[0]
    declared = _get(record, "num_calls")
    if declared is not None and int(declared) != num_calls:
        raise DataError(f"{where}num_calls is {declared} but the features have T={num_calls}")
    onset = _get(record, "failure_onset")
    if onset is not None and not 0 <= int(onset) < num_calls:
        raise DataError(f"{where}failure_onset: expected a call index in 0..{num_calls - 1}, found {onset!r}")
    horizon = _get(record, "exec_horizon")
    return FeatureEpisode(
        episode_id=episode_id,
        label=int(label),
        task=str(_get(record, "task", "")),
        policy=str(_get(record, "policy", "")),
        num_calls=int(num_calls),
        shard=shard,
        failure_onset=None if onset is None else int(onset),
        exec_horizon=None if horizon is None else int(horizon),
    )


def _check_arrays(arrays: dict[str, np.ndarray], dims: dict[str, int] | None, where: str) -> dict[str, int]:
    found = {}
    lengths = set()
    for kind, a in arrays.items():
        if a.ndim != 2 or a.shape[0] == 0 or a.shape[1] == 0:
            raise DataError(f"{where}{kind}: expected a non-empty [T, D] array, found shape {tuple(a.shape)}")
        if a.dtype.kind not in "fiu":
            raise DataError(f"{where}{kind}: expected a numeric array, found dtype {a.dtype}")
        if not np.all(np.isfinite(a)):
            bad = np.argwhere(~np.isfinite(a))[0]
            raise DataError(f"{where}{kind}: expected finite values, found {a[tuple(bad)]} at call t={bad[0]}")
        peak = float(np.abs(a).max())
        if peak > FLOAT16_MAX:
            raise DataError(f"{where}{kind}: value {peak:g} overflows float16 storage (max {FLOAT16_MAX:g})")
        lengths.add(a.shape[0])
        found[kind] = int(a.shape[1])
    if len(lengths) > 1:
        shapes = {k: tuple(a.shape) for k, a in arrays.items()}
        raise DataError(f"{where}feature kinds disagree on the number of calls T: {shapes}")
    if dims is not None and found != dims:
        raise DataError(
            f"{where}expected feature kinds and widths {dims} (as the first episode written), found {found}"
        )
    return found


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a, dtype=STORAGE_DTYPE), allow_pickle=False)
    return buf.getvalue()


class FeatureShardWriter:
    """Streams episode records into shards `<prefix>-NNNNNN.tar` and an index part `<prefix>.part.json`.

    One writer per process (under DDP give each rank its own prefix, e.g. ``features-rank00``), then
    :func:`merge_feature_indexes` builds index.json from every part in the directory.
    """

    def __init__(
        self,
        out_dir: str | Path,
        *,
        backbone_info: Mapping[str, Any],
        prefix: str = "features",
        max_episodes_per_shard: int = 64,
    ) -> None:
        if not _PREFIX_RE.match(prefix):
            raise DataError(f"feature shard prefix: expected letters, digits, '_' or '-', found {prefix!r}")
        if max_episodes_per_shard < 1:
            raise DataError(f"max_episodes_per_shard: expected a positive integer, found {max_episodes_per_shard}")
        try:
            json.dumps(dict(backbone_info), allow_nan=False)
        except (TypeError, ValueError) as err:
            raise DataError(f"backbone_info: expected a JSON-serialisable dict, found {err}") from None
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.prefix = prefix
        self.max_episodes_per_shard = max_episodes_per_shard
        self.backbone = dict(backbone_info)
        self.index = FeatureIndex(feature_dims={}, backbone=self.backbone)
        self._dims: dict[str, int] | None = None
        self._seen: set[str] = set()
        self._tar: Any = None
        self._shard: FeatureShard | None = None

    def _open_shard(self) -> None:
        # deferred: webdataset on first use; importing this module stays light (torch-free)
        import webdataset as wds

        name = f"{self.prefix}-{len(self.index.shards):06d}.tar"
        self._path = self.out_dir / name
        self._tmp = self._path.with_name(name + ".tmp")
        self._tar = wds.TarWriter(str(self._tmp))
        self._shard = FeatureShard(name=name, num_bytes=0, episodes=[])

    def _close_shard(self) -> None:
        if self._tar is None:
            return
        self._tar.close()
        os.replace(self._tmp, self._path)  # a shard appears only once complete
        assert self._shard is not None
        self._shard.num_bytes = self._path.stat().st_size
        self.index.shards.append(self._shard)
        self._tar, self._shard = None, None

    def write(self, record: Any) -> FeatureEpisode:
        """Append one episode record (mapping or object with episode fields and [T, D] arrays)."""
        where = f"feature record {_get(record, 'episode_id')!r}: "
        arrays = _record_arrays(record, where)
        dims = _check_arrays(arrays, self._dims, where)
        if self._tar is None:
            self._open_shard()
        assert self._shard is not None
        row = _episode_row(record, arrays, self._shard.name, where)
        if row.episode_id in self._seen:
            raise DataError(f"{where}episode written twice to {self.out_dir}")
        meta = {f: getattr(row, f) for f in EPISODE_FIELDS}
        meta.update({"kinds": [k for k in KINDS if k in arrays], "backbone": self.backbone})
        sample = {"__key__": row.episode_id, "meta.json": json.dumps(meta, allow_nan=False).encode()}
        for kind, a in arrays.items():
            sample[f"{kind}.npy"] = _npy_bytes(a)
        self._tar.write(sample)
        if self._dims is None:
            self._dims = dims
            self.index.feature_dims = dims
        self._seen.add(row.episode_id)
        self._shard.episodes.append(row.episode_id)
        self.index.episodes.append(row)
        if len(self._shard.episodes) >= self.max_episodes_per_shard:
            self._close_shard()
        return row

    def close(self) -> FeatureIndex:
        """Finish the open shard and write `<prefix>.part.json`; returns this writer's index part."""
        self._close_shard()
        self.index.write(self.out_dir / f"{self.prefix}{PART_SUFFIX}")
        return self.index

    def abort(self) -> None:
        """Stop without finishing: remove the open shard's temporary file (closed shards and their part stay)."""
        if self._tar is not None:
            self._tar.close()
            self._tmp.unlink(missing_ok=True)
            self._tar, self._shard = None, None

    def __enter__(self) -> FeatureShardWriter:
        return self

    def __exit__(self, exc_type: Any, *_: Any) -> None:
        if exc_type is None:
            self.close()
        else:  # leave no half-written shard behind
            self.abort()


def write_feature_shards(
    records: Iterable[Any],
    out_dir: str | Path,
    *,
    backbone_info: Mapping[str, Any],
    max_episodes_per_shard: int = 64,
    prefix: str = "features",
) -> FeatureIndex:
    """Write episode records to shards in `out_dir` and merge every index part there into index.json."""
    with FeatureShardWriter(
        out_dir, backbone_info=backbone_info, prefix=prefix, max_episodes_per_shard=max_episodes_per_shard
    ) as writer:
        for record in records:
            writer.write(record)
    return merge_feature_indexes(out_dir)


def merge_feature_indexes(directory: str | Path) -> FeatureIndex:
    """Merge every `*.part.json` of a directory (e.g. one per DDP rank) into index.json; returns it.

    Parts must agree on feature dims and backbone; an episode in two parts is a DataError. Shards and
    episodes keep the order of the part file names (sorted), so the result does not depend on which
    rank finished first.
    """
    directory = Path(directory)
    parts = sorted(directory.glob(f"*{PART_SUFFIX}"))
    if not parts:
        raise DataError(f"{directory}: no feature index parts (*{PART_SUFFIX}) to merge")
    merged: FeatureIndex | None = None
    owner: dict[str, str] = {}
    for part in parts:
        idx = FeatureIndex.from_dict(json.loads(part.read_text()), where=str(part))
        if merged is None:
            merged = FeatureIndex(feature_dims=dict(idx.feature_dims), backbone=dict(idx.backbone))
        if idx.episodes and merged.feature_dims and idx.feature_dims != merged.feature_dims:
            raise DataError(
                f"{part}: feature dims {idx.feature_dims} differ from {merged.feature_dims} of {parts[0].name}"
            )
        if idx.backbone != merged.backbone:
            raise DataError(f"{part}: backbone {idx.backbone} differs from {merged.backbone} of {parts[0].name}")
        if not merged.feature_dims:
            merged.feature_dims = dict(idx.feature_dims)
        for row in idx.episodes:
            if row.episode_id in owner:
                raise DataError(f"episode {row.episode_id!r} is in both {owner[row.episode_id]} and {part.name}")
            owner[row.episode_id] = part.name
        merged.shards += idx.shards
        merged.episodes += idx.episodes
    assert merged is not None
    merged.write(directory / INDEX_FILE)
    return merged


# -- reading -----------------------------------------------------------------------------------------


def read_feature_index(directory: str | Path) -> FeatureIndex:
    """Read `<dir>/index.json` (a directory or a URL); DataError if missing or malformed."""
    path = join(directory, INDEX_FILE)
    missing = f"feature directory {directory}: no {INDEX_FILE} (write or merge the feature shards first)"
    if not is_url(path) and not path.is_file():
        raise DataError(missing)
    try:
        data = json.loads(read_bytes(path))
    except FileNotFoundError:
        raise DataError(missing) from None
    except OSError as err:
        raise DataError(f"{path}: not readable: {err}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DataError(f"{path}: not valid JSON ({err})") from err
    return FeatureIndex.from_dict(data, where=str(path))


def _check_kinds(index: FeatureIndex, kinds: Sequence[str] | None, where: str) -> list[str]:
    if kinds is None:
        return index.kinds
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        raise DataError(f"feature kind: expected one of {list(KINDS)}, found {bad}")
    missing = [k for k in kinds if k not in index.feature_dims]
    if missing:
        raise DataError(f"{where}: requested feature kind(s) {missing} are not in the shards, which hold {index.kinds}")
    return list(kinds)


def iter_feature_episodes(
    directory: str | Path,
    episode_ids: Iterable[str] | None = None,
    *,
    kinds: Sequence[str] | None = None,
    dtype: Any = np.float32,
) -> Iterator[dict[str, Any]]:
    """Yield episodes in index order (shard by shard), optionally only `episode_ids` and only some kinds.

    Each item: the episode fields (episode_id, label, task, policy, num_calls, failure_onset,
    exec_horizon), ``shard``, ``meta`` (the stored meta.json) and ``features`` {kind: (T, D) array in
    `dtype`}. A requested id that is not in the index, a shard missing the requested kind, or an array
    whose shape disagrees with the index raise DataError naming shard, episode and kind.
    """
    directory = directory if is_url(directory) else Path(directory)  # a URL is streamed like a local file
    index = read_feature_index(directory)
    kinds = _check_kinds(index, kinds, str(directory))
    rows = {r.episode_id: r for r in index.episodes}
    if episode_ids is None:
        wanted = set(rows)
    else:
        wanted = set(episode_ids)
        unknown = sorted(wanted - set(rows))
        if unknown:
            raise DataError(
                f"{directory}: {len(unknown)} requested episode(s) are not in the feature index, "
                f"e.g. {unknown[:5]} ({len(rows)} episodes indexed)"
            )
    for shard in index.shards:
        todo = [e for e in shard.episodes if e in wanted]
        if not todo:
            continue
        path = join(directory, shard.name)
        if file_size(path) is None:
            raise DataError(f"feature shard {path} listed in index.json is missing")
        members = _read_members(path, set(todo))
        for episode_id in todo:
            yield _decode_episode(members.get(episode_id, {}), rows[episode_id], kinds, index, shard.name, dtype)


def _read_members(path: str | Path, wanted: set[str]) -> dict[str, dict[str, bytes]]:
    """{episode key: {ext: bytes}} of the wanted samples, through the strict tar reader of the rollout shards.

    A truncated or corrupt feature shard raises DataError naming the shard and the last complete key.
    """
    out: dict[str, dict[str, bytes]] = {}
    for sample in iter_raw_samples(path):
        if sample["__key__"] in wanted:
            out[sample["__key__"]] = {k: v for k, v in sample.items() if not k.startswith("__")}
    return out


def _decode_episode(
    files: dict[str, bytes], row: FeatureEpisode, kinds: list[str], index: FeatureIndex, shard: str, dtype: Any
) -> dict[str, Any]:
    where = f"feature shard {shard}, episode {row.episode_id!r}"
    if "meta.json" not in files:
        raise DataError(f"{where}: sample missing (no meta.json member)")
    meta = json.loads(files["meta.json"])
    features = {}
    for kind in kinds:
        blob = files.get(f"{kind}.npy")
        if blob is None:
            present = sorted(k[:-4] for k in files if k.endswith(".npy"))
            raise DataError(f"{where}: missing feature kind {kind!r} ({kind}.npy); the sample holds {present}")
        arr = np.load(io.BytesIO(blob), allow_pickle=False)
        expected = (row.num_calls, index.feature_dims[kind])
        if arr.shape != expected:
            raise DataError(f"{where}: {kind}.npy has shape {arr.shape}, index.json says (T, D) = {expected}")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            # The writer refuses non-finite values, so this is a damaged or foreign shard: never train on it.
            bad = np.argwhere(~np.isfinite(arr))[0]
            raise DataError(f"{where}: {kind}: expected finite values, found {arr[tuple(bad)]} at call t={bad[0]}")
        features[kind] = arr.astype(dtype)
    out = asdict(row)
    out.update({"meta": meta, "features": features})
    return out
