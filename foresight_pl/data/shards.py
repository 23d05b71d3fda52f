"""Rollout shards: write episodes as WebDataset tars (one sample per policy call) and read them back."""

from __future__ import annotations

import io
import json
import os
import re
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from foresight_pl.data.images import decode_image, encode_image
from foresight_pl.data.io import index_format
from foresight_pl.data.remote import is_url, join
from foresight_pl.data.schema import (
    IMAGE_FORMATS,
    INDEX_FILE,
    INDEX_FORMAT,
    Call,
    CallMeta,
    Episode,
    EpisodeRecord,
    ShardIndex,
    ShardInfo,
    call_key,
    check_data_schema,
    check_episode_id,
    parse_key,
)
from foresight_pl.data.tario import TarFormatError, iter_tar_members
from foresight_pl.errors import DataError
from foresight_pl.io.staging import staged_replace

DEFAULT_MAX_CALLS_PER_SHARD = 1000
DEFAULT_MAX_BYTES_PER_SHARD = 256 * 2**20
SHARD_PATTERN = "shard-{:06d}.tar"

_TAR_BLOCK = 512
_TAR_RECORD = 20 * _TAR_BLOCK  # tarfile pads every archive to a multiple of this
FRAME_EXTS = ("png", "jpg", "jpeg", "npy")
META_KEYS = ("episode_id", "t", "num_calls", "exec_horizon", "task", "policy", "label")


# ----------------------------------------------------------------------------------------------- writing
def npy_bytes(x: np.ndarray) -> bytes:
    """`np.save` bytes of an array (what `.npy` members hold)."""
    buf = io.BytesIO()
    np.save(buf, x, allow_pickle=False)
    return buf.getvalue()


def encode_episode(episode: Episode, image_format: str = "png", jpg_quality: int = 95) -> list[dict[str, Any]]:
    """Turn one episode into its WebDataset samples, one dict of bytes per call (in order)."""
    samples = []
    for t in range(episode.num_calls):
        meta: CallMeta = {
            "episode_id": episode.episode_id,
            "t": t,
            "num_calls": episode.num_calls,
            "exec_horizon": int(episode.exec_horizon),
            "task": episode.task,
            "policy": episode.policy,
            "label": int(episode.label),
            "failure_onset": None if episode.failure_onset is None else int(episode.failure_onset),
            "extra": episode.extra,
        }
        sample: dict[str, Any] = {
            "__key__": call_key(episode.episode_id, t),
            f"frame.{image_format}": encode_image(episode.frames[t], image_format, jpg_quality),
            "chunk.npy": npy_bytes(episode.chunks[t]),
            "meta.json": json.dumps(meta, separators=(",", ":")).encode(),
        }
        if episode.states is not None:
            sample["state.npy"] = npy_bytes(episode.states[t])
        if episode.policy_features is not None:
            sample["policy.npy"] = npy_bytes(episode.policy_features[t])
        for name, frames in episode.views.items():  # extra cameras, same codec as frame.*
            sample[f"view_{name}.{image_format}"] = encode_image(frames[t], image_format, jpg_quality)
        samples.append(sample)
    return samples


def _member_bytes(sample: dict[str, Any]) -> int:
    """Bytes a sample takes inside a USTAR tar: a 512-byte header plus data padded to 512 per member."""
    sizes = [len(v) for k, v in sample.items() if not k.startswith("_")]
    return sum(_TAR_BLOCK + -(-n // _TAR_BLOCK) * _TAR_BLOCK for n in sizes)


def _tar_file_bytes(member_bytes: int) -> int:
    """Size of the closed tar file: members + two zero end blocks, padded to the 10 KiB record size."""
    return -(-(member_bytes + 2 * _TAR_BLOCK) // _TAR_RECORD) * _TAR_RECORD


class _ShardSink:
    """Writes whole episodes into tars, starting a new tar before an episode that would break a limit."""

    def __init__(self, out_dir: Path, max_calls: int, max_bytes: int):
        self.out_dir, self.max_calls, self.max_bytes = out_dir, max_calls, max_bytes
        self.shards: list[ShardInfo] = []
        self.writer: Any = None  # webdataset.TarWriter of the open shard
        self.member_bytes = 0

    def add(self, episode_id: str, samples: list[dict[str, Any]]) -> str:
        size = sum(_member_bytes(s) for s in samples)
        cur = self.shards[-1] if self.writer is not None else None
        if cur is not None and (
            cur.num_calls + len(samples) > self.max_calls or _tar_file_bytes(self.member_bytes + size) > self.max_bytes
        ):
            self._close_current()
            cur = None
        if cur is None:
            # A lone episode above a limit still gets a shard of its own: splitting it would break the format.
            cur = ShardInfo(name=SHARD_PATTERN.format(len(self.shards)), num_calls=0, num_bytes=0, episodes=[])
            self.shards.append(cur)
            # imported here: webdataset imports torch (seconds), which readers and validate do not need
            import webdataset as wds

            # mtime=0 makes the tars byte-identical for identical episodes.
            self.writer = wds.TarWriter(str(self.out_dir / cur.name), encoder=False, mtime=0)
            self.member_bytes = 0
        for s in samples:
            self.writer.write(s)
        cur.num_calls += len(samples)
        cur.episodes.append(episode_id)
        self.member_bytes += size
        return cur.name

    def _close_current(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
            cur = self.shards[-1]
            cur.num_bytes = os.path.getsize(self.out_dir / cur.name)

    def close(self) -> list[ShardInfo]:
        self._close_current()
        return self.shards

    def abort(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        for s in self.shards:
            (self.out_dir / s.name).unlink(missing_ok=True)


_REPLACED = ("index.json", "splits.json")  # with the shards: what a new data set supersedes
_CARRIED = ("wrist", "sim_settings.json", ".sim-parts")  # outputs of `data sim` kept across a swap (rewritten)


def _owned_by_rollouts(p: Path) -> bool:
    """Whether an entry of a rollout directory is one foresight writes there (shards, index, splits, sim's)."""
    return bool(re.fullmatch(r"shard-\d+\.tar", p.name)) or p.name in (*_REPLACED, *_CARRIED, INDEX_FILE + ".tmp")


def _old_data_set(out: Path) -> list[Path]:
    """The shards, index and splits of a rollout data set in `out`; DataError if it holds another kind of data."""
    if out.exists() and not out.is_dir():
        raise DataError(f"{out}: expected a directory for the shards, found a file")
    index = out / INDEX_FILE
    if index.is_file():
        fmt = index_format(index)
        if fmt != INDEX_FORMAT:
            raise DataError(
                f"{out}: holds another kind of data set (index.json format {fmt!r}, expected {INDEX_FORMAT!r}); "
                "rollouts are never written over it: choose another directory (nothing was changed)"
            )
    return sorted(out.glob("shard-*.tar")) + [out / n for n in _REPLACED if (out / n).exists()]


def write_rollout_shards(
    episodes: Iterable[Episode],
    out_dir: str | os.PathLike,
    *,
    dataset: str = "rollouts",
    max_calls_per_shard: int = DEFAULT_MAX_CALLS_PER_SHARD,
    max_bytes_per_shard: int = DEFAULT_MAX_BYTES_PER_SHARD,
    image_format: str = "png",
    jpg_quality: int = 95,
    overwrite: bool = False,
    schema: dict[str, Any] | None = None,
) -> ShardIndex:
    """Stream episodes into WebDataset shards plus index.json; raise DataError on bad or inconsistent episodes.

    `schema` declares what actions and states mean (`schema.check_data_schema`), stored in index.json.

    Episodes are validated, must agree on action dim, chunk length, image size, state and policy dims, and
    are never split across shards. Nothing is written to index.json until every episode is in; on error
    the shards written so far are removed. `overwrite` replaces an existing data set whole: the new one is
    written beside it and swapped in when complete (io/staging.py), so a failed or killed run leaves the old.
    """
    if image_format not in IMAGE_FORMATS:
        raise DataError(f"image_format: expected one of {IMAGE_FORMATS}, found {image_format!r}")
    if max_calls_per_shard < 1 or max_bytes_per_shard < 1:
        raise DataError(
            f"shard limits: expected positive max_calls/max_bytes, found {max_calls_per_shard}/{max_bytes_per_shard}"
        )
    out = Path(out_dir)
    old = _old_data_set(out)
    if old and not overwrite:
        raise DataError(f"{out}: already holds a data set ({old[0].name}, ...); choose an empty directory or overwrite")
    args = (dataset, max_calls_per_shard, max_bytes_per_shard, image_format, jpg_quality, schema)
    if out.is_dir() and not old:  # an existing directory without a data set: nothing to lose, write in place
        return _write_shards(episodes, out, out, *args)
    # a new directory appears only when complete; an old data set stays whole until the new one is (swapped in)
    with staged_replace(out, _owned_by_rollouts, "a rollout data set", carry=_CARRIED) as stage:
        index = _write_shards(episodes, stage, out, *args)
    return index


def _write_shards(
    episodes: Iterable[Episode],
    out: Path,
    shown: Path,
    dataset: str,
    max_calls_per_shard: int,
    max_bytes_per_shard: int,
    image_format: str,
    jpg_quality: int,
    schema: dict[str, Any] | None,
) -> ShardIndex:
    """Write the shards and index.json into `out` (messages name `shown`, the directory the user asked for)."""
    sink = _ShardSink(out, max_calls_per_shard, max_bytes_per_shard)
    records: list[EpisodeRecord] = []
    seen: set[str] = set()
    spec: dict[str, Any] | None = None
    try:
        for ep in episodes:
            ep.validate()
            if ep.episode_id in seen:
                raise DataError(f"episode {ep.episode_id!r}: duplicate episode id")
            seen.add(ep.episode_id)
            spec = _check_same_spec(spec, ep)
            shard = sink.add(ep.episode_id, encode_episode(ep, image_format, jpg_quality))
            records.append(
                EpisodeRecord(
                    episode_id=ep.episode_id,
                    label=int(ep.label),
                    task=ep.task,
                    policy=ep.policy,
                    num_calls=ep.num_calls,
                    shard=shard,
                    failure_onset=None if ep.failure_onset is None else int(ep.failure_onset),
                    exec_horizon=int(ep.exec_horizon),
                    extra=ep.extra,
                )
            )
        if spec is None:
            raise DataError(f"{shown}: no episodes to write")
        shards = sink.close()
    except BaseException:
        sink.abort()
        raise
    index = ShardIndex(
        dataset=dataset,
        action_dim=spec["action_dim"],
        chunk_len=spec["chunk_len"],
        image_size=spec["image_size"],
        state_dim=spec["state_dim"],
        image_format=image_format,
        policy_dim=spec["policy_dim"],
        shards=shards,
        episodes=records,
        views=spec["views"],
    )
    if schema is not None:
        index.schema = check_data_schema(schema, index.action_dim, index.state_dim, f"{shown / INDEX_FILE}: schema")
    index.check_consistent(str(shown / INDEX_FILE))
    index.to_path(out)
    return index


def episode_spec(ep: Episode) -> dict[str, Any]:
    """The data-set-wide facts one episode implies: action dim, chunk length, image size, state/policy dims."""
    return {
        "action_dim": int(ep.chunks.shape[2]),
        "chunk_len": int(ep.chunks.shape[1]),
        "image_size": (int(ep.frames.shape[1]), int(ep.frames.shape[2])),
        "state_dim": None if ep.states is None else int(ep.states.shape[1]),
        "policy_dim": None if ep.policy_features is None else int(ep.policy_features.shape[1]),
        "views": {k: (int(v.shape[1]), int(v.shape[2])) for k, v in ep.views.items()},
    }


def _check_same_spec(spec: dict[str, Any] | None, ep: Episode) -> dict[str, Any]:
    mine = episode_spec(ep)
    if spec is not None:
        for key, expected in spec.items():
            if mine[key] != expected:
                raise DataError(
                    f"episode {ep.episode_id!r}: {key}: expected {expected} (as in the first episode), "
                    f"found {mine[key]}"
                )
    return mine


# ----------------------------------------------------------------------------------------------- reading
def read_index(path: str | os.PathLike) -> ShardIndex:
    """index.json of a shard directory, validated (DataError if missing or malformed)."""
    return ShardIndex.from_path(path)


def shard_paths(path: str | os.PathLike) -> list[str]:
    """Absolute paths (or URLs) of the shards of a directory, in index order (for wds.WebDataset urls)."""
    root = path if is_url(path) else Path(path).resolve()
    return [str(join(root, s.name)) for s in read_index(root).shards]


def split_member_name(name: str) -> tuple[str, str]:
    """WebDataset's rule: key = member name up to the first '.' of its base name, extension = the rest."""
    head, slash, base = name.rpartition("/")
    stem, dot, ext = base.partition(".")
    return head + slash + stem, (ext.lower() if dot else "")


def iter_raw_samples(shard: str | os.PathLike) -> Iterator[dict[str, Any]]:
    """Raw samples of one tar as WebDataset groups them: {"__key__", "__url__", ext: bytes, ...}.

    Raises DataError naming the shard and the last complete key on a truncated or corrupt tar.
    """
    url = str(shard)
    name = os.path.basename(url)
    current: dict[str, Any] | None = None
    last_key = None
    try:
        for member, data in iter_tar_members(url):
            key, ext = split_member_name(member)
            if current is None or key != current["__key__"]:
                if current is not None:
                    last_key = current["__key__"]
                    yield current
                current = {"__key__": key, "__url__": url}
            if ext in current:
                raise DataError(f"shard {name}: key {key}: member .{ext} appears twice")
            current[ext] = data
    except (TarFormatError, OSError) as err:
        after = f"after key {last_key}" if last_key else "before the first complete sample"
        pending = f" while reading key {current['__key__']}" if current is not None else ""
        raise DataError(f"shard {name}: truncated or corrupt tar {after}{pending}: {err}") from None
    if current is not None:
        yield current


def _where(sample: dict[str, Any]) -> str:
    url = sample.get("__url__")
    shard = os.path.basename(str(url)) if url else "?"
    return f"shard {shard}: key {sample.get('__key__', '?')}: "


_NPY_HEADER = re.compile(
    r"^\{'descr': '([<>|=]?[a-z]\d+)', 'fortran_order': False, 'shape': \(((?:\d+, ?)*\d*)\), \}\s*$"
)


def load_npy(data: bytes, where: str, member: str) -> np.ndarray:
    """Decode `.npy` bytes without pickle; DataError naming the member if they are not a plain array.

    The headers np.save writes are parsed with one regex (np.load runs ast.literal_eval on each, which
    cost ~60 us per member); anything else goes through np.load.
    """
    if data[:6] == b"\x93NUMPY" and data[6:7] == b"\x01" and len(data) >= 10:
        hlen = int.from_bytes(data[8:10], "little")
        m = _NPY_HEADER.match(data[10 : 10 + hlen].decode("latin1"))
        if m:
            dtype = np.dtype(m.group(1))
            shape = tuple(int(v) for v in m.group(2).replace(" ", "").split(",") if v)
            count = int(np.prod(shape)) if shape else 1
            start = 10 + hlen
            if dtype.kind in "biuf" and len(data) == start + count * dtype.itemsize:
                return np.frombuffer(data, dtype, count, offset=start).reshape(shape).copy()
    try:
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as err:  # numpy raises ValueError/OSError/EOFError on bad headers or short data
        raise DataError(f"{where}{member} not decodable as .npy: {err}") from None
    if not isinstance(arr, np.ndarray):
        raise DataError(f"{where}{member}: expected one array, found {type(arr).__name__}")
    return arr


def _float_array(arr: np.ndarray, where: str, member: str, shape_text: str, ndim: int, ctx: str = "") -> np.ndarray:
    if arr.dtype.kind != "f" or arr.ndim != ndim:
        raise DataError(f"{where}{member}: expected float32 array {shape_text}, found {arr.dtype} {tuple(arr.shape)}")
    _check_finite(arr, where, member, ctx)
    return arr.astype(np.float32, copy=False)


def _check_finite(arr: np.ndarray, where: str, member: str, ctx: str = "") -> None:
    """DataError in validate's words (member, value, index) plus `ctx` (episode and call), for a NaN or an inf."""
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        bad = [int(i) for i in np.argwhere(~np.isfinite(arr))[0]]
        raise DataError(f"{where}{member}: expected finite values, found {arr[tuple(bad)]} at index {bad}{ctx}")


def decode_meta(data: bytes, where: str) -> dict[str, Any]:
    """Decode `meta.json` bytes and check the required keys are present with the right types."""
    try:
        meta = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DataError(f"{where}meta.json not decodable: {err}") from None
    if not isinstance(meta, dict):
        raise DataError(f"{where}meta.json: expected a JSON object, found {type(meta).__name__}")
    missing = [k for k in META_KEYS if k not in meta]
    if missing:
        raise DataError(f"{where}meta.json: missing {', '.join(missing)} (expected keys {', '.join(META_KEYS)})")
    for k in ("t", "num_calls", "exec_horizon", "label"):
        if not isinstance(meta[k], int) or isinstance(meta[k], bool):
            raise DataError(f"{where}meta.json: {k}: expected int, found {meta[k]!r}")
    if meta["label"] not in (0, 1):
        raise DataError(f"{where}meta.json: label: expected 0 (success) or 1 (failure), found {meta['label']!r}")
    return meta


def decode_call(sample: dict[str, Any], index: ShardIndex | None = None, decode_views: bool = True) -> Call:
    """Decode one raw WebDataset sample (bytes values) into a Call dict; usable as `wds.WebDataset(...).map`.

    frame uint8 (H, W, 3), chunk float32 (Hc, A), state float32 (S,) or None, policy float32 (Dp,) or None,
    views {name: uint8 (H', W', 3)} (extra cameras; left undecoded, {}, with decode_views=False).
    With `index`, shapes are checked against the data set's action dim, chunk length, image size and dims.
    """
    where = _where(sample)
    key = sample.get("__key__")
    if not isinstance(key, str):
        raise DataError(f"{where}sample has no __key__")
    try:
        episode_id, t = parse_key(key)
    except DataError as err:
        raise DataError(f"{where}{err}") from None
    frames = [k for k in sample if k.startswith("frame.") or k == "frame"]
    if len(frames) != 1:
        raise DataError(f"{where}expected one frame member (frame.png or frame.jpg), found {frames or 'none'}")
    for member in ("chunk.npy", "meta.json"):
        if member not in sample:
            present = sorted(k for k in sample if not k.startswith("__"))
            raise DataError(f"{where}missing member {member} (found {present})")
    meta = decode_meta(sample["meta.json"], where)
    if meta["episode_id"] != episode_id or meta["t"] != t:
        raise DataError(
            f"{where}meta.json: expected episode_id {episode_id!r} and t {t} (from the key), "
            f"found {meta['episode_id']!r} and {meta['t']}"
        )
    ctx = f" (episode {episode_id}, call {t})"  # the key says it too; spelled out for robot logs
    frame_member = frames[0]
    if frame_member == "frame.npy":
        frame = load_npy(sample[frame_member], where, frame_member)
        _check_finite(frame, where, frame_member, ctx)
    else:
        frame = decode_image(sample[frame_member], f"{where}{frame_member}: ")
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise DataError(f"{where}{frame_member}: expected uint8 (H, W, 3), found {frame.dtype} {tuple(frame.shape)}")
    chunk = _float_array(load_npy(sample["chunk.npy"], where, "chunk.npy"), where, "chunk.npy", "(Hc, A)", 2, ctx)
    state = policy = None
    if "state.npy" in sample:
        state = _float_array(load_npy(sample["state.npy"], where, "state.npy"), where, "state.npy", "(S,)", 1, ctx)
    if "policy.npy" in sample:
        arr = load_npy(sample["policy.npy"], where, "policy.npy")
        policy = _float_array(arr, where, "policy.npy", "(Dp,)", 1, ctx)
    views = {}
    for member in sample if decode_views else ():
        if member.startswith("view_"):
            name = member[len("view_") :].split(".", 1)[0]
            views[name] = decode_image(sample[member], f"{where}{member}: ")
    if index is not None:
        _check_against_index(where, index, frame, chunk, state, policy)
        found = {k: v.shape[:2] for k, v in views.items()}
        if decode_views and found != index.views:
            raise DataError(f"{where}views: expected {index.views} (index.json), found {found}")
    return {
        "key": key,
        "episode_id": episode_id,
        "t": t,
        "num_calls": meta["num_calls"],
        "label": meta["label"],
        "frame": frame,
        "chunk": chunk,
        "state": state,
        "policy": policy,
        "views": views,
        "meta": meta,  # type: ignore[typeddict-item]
    }


def _check_against_index(
    where: str,
    index: ShardIndex,
    frame: np.ndarray,
    chunk: np.ndarray,
    state: np.ndarray | None,
    policy: np.ndarray | None,
) -> None:
    checks = [
        ("frame", tuple(frame.shape), (*index.image_size, 3)),
        ("chunk.npy", tuple(chunk.shape), (index.chunk_len, index.action_dim)),
        (
            "state.npy",
            None if state is None else tuple(state.shape),
            None if index.state_dim is None else (index.state_dim,),
        ),
        (
            "policy.npy",
            None if policy is None else tuple(policy.shape),
            None if index.policy_dim is None else (index.policy_dim,),
        ),
    ]
    for member, found, expected in checks:
        if found != expected:
            raise DataError(f"{where}{member}: expected shape {expected} (index.json), found {found}")


def iter_calls(path: str | os.PathLike, episode_ids: Sequence[str] | None = None) -> Iterator[Call]:
    """Stream decoded calls of a shard directory in storage order, optionally only of some episodes."""
    root = path if is_url(path) else Path(path)
    index = read_index(root)
    wanted = _wanted(index, episode_ids)
    for shard in index.shards:
        if wanted is not None and wanted.isdisjoint(shard.episodes):
            continue  # the index says this shard holds none of them: skip reading it
        listed = set(shard.episodes)
        for raw in iter_raw_samples(join(root, shard.name)):
            try:
                episode_id = parse_key(raw["__key__"])[0]
            except DataError as err:
                raise DataError(f"{_where(raw)}{err}") from None
            if episode_id not in listed:
                # Skipping it would lose data in silence (or read another shard's episode twice).
                raise not_in_index(raw, episode_id)
            if wanted is not None and episode_id not in wanted:
                continue
            yield decode_call(raw, index)


def check_shard_files(path: str | os.PathLike, index: ShardIndex) -> None:
    """DataError unless every shard of index.json exists with its recorded size (validate's cheap checks).

    Local directories only: a URL's shards are checked while they are read (the strict tar reader).
    """
    if is_url(path):
        return
    root = Path(path)
    for shard in index.shards:
        file = root / shard.name
        if not file.is_file():
            raise DataError(f"shard {shard.name}: listed in {root / 'index.json'} but the file does not exist")
        size = file.stat().st_size
        if shard.num_bytes and size != shard.num_bytes:
            raise DataError(
                f"shard {shard.name}: file size expected {shard.num_bytes} bytes (index.json), found {size}: the "
                "shard and its index disagree (`foresight data validate` lists every difference)"
            )


def not_in_index(raw: dict[str, Any], episode_id: str) -> DataError:
    """The DataError for a call whose episode the index does not list in this shard (tars and index disagree)."""
    return DataError(
        f"{_where(raw)}episode {episode_id} is in the tar but not in index.json for this shard: the shards and "
        "their index disagree (`foresight data validate` lists every difference); rewrite or re-convert them"
    )


def _wanted(index: ShardIndex, episode_ids: Sequence[str] | None) -> set[str] | None:
    if episode_ids is None:
        return None
    wanted = set(episode_ids)
    unknown = sorted(wanted - set(index.episode_ids))
    if unknown:
        raise DataError(f"episodes {unknown[:5]}{' ...' if len(unknown) > 5 else ''} are not in index.json")
    return wanted


def iter_episodes(path: str | os.PathLike, episode_ids: Sequence[str] | None = None) -> Iterator[Episode]:
    """Rebuild whole episodes in storage order; DataError on missing, repeated or out-of-order calls."""
    root = path if is_url(path) else Path(path)
    index = read_index(root)
    records = {r.episode_id: r for r in index.episodes}
    wanted = _wanted(index, episode_ids)
    expected_ids = [e for e in index.episode_ids if wanted is None or e in wanted]
    done: list[str] = []
    calls: list[Call] = []

    def finish() -> Episode:
        ep = _assemble(calls, records[calls[0]["episode_id"]], index)
        done.append(ep.episode_id)
        return ep

    for call in iter_calls(root, episode_ids):
        rec = records.get(call["episode_id"])
        if rec is None:
            raise DataError(f"key {call['key']}: episode {call['episode_id']!r} is not in index.json")
        where = f"shard {rec.shard}: key {call['key']}: "
        if calls and call["episode_id"] != calls[0]["episode_id"]:
            yield finish()
            calls = []
        if not calls and call["episode_id"] in done:
            raise DataError(f"{where}episode {call['episode_id']!r} appears again after its calls ended")
        if call["t"] != len(calls):
            raise DataError(
                f"{where}expected call t={len(calls)} of episode {call['episode_id']!r}, found t={call['t']}"
            )
        calls.append(call)
    if calls:
        yield finish()
    if done != expected_ids:
        missing = [e for e in expected_ids if e not in done]
        raise DataError(
            f"episodes {missing[:5]} are listed in index.json (shards {sorted({records[e].shard for e in missing})}) "
            "but have no calls in the shards"
        )


def _assemble(calls: list[Call], rec: EpisodeRecord, index: ShardIndex) -> Episode:
    """Stack the calls of one episode into an Episode after checking them against each other and the index."""
    first = calls[0]["meta"]
    where = f"shard {rec.shard}: episode {rec.episode_id}: "
    if len(calls) != first["num_calls"] or len(calls) != rec.num_calls:
        raise DataError(
            f"{where}expected {rec.num_calls} calls (index.json; meta says {first['num_calls']}), "
            f"found {len(calls)} (last key {calls[-1]['key']})"
        )
    for c in calls[1:]:
        for k in ("label", "task", "policy", "exec_horizon", "num_calls", "failure_onset"):
            if c["meta"].get(k) != first.get(k):
                raise DataError(
                    f"{where}key {c['key']}: meta {k} expected {first.get(k)!r} (t=0), found {c['meta'].get(k)!r}"
                )
    for k in ("label", "task", "policy", "failure_onset"):
        if first.get(k) != getattr(rec, k):
            raise DataError(f"{where}meta {k} expected {getattr(rec, k)!r} (index.json), found {first.get(k)!r}")
    states = [c["state"] for c in calls]
    policies = [c["policy"] for c in calls]
    ep = Episode(
        episode_id=rec.episode_id,
        label=int(first["label"]),
        task=first["task"],
        policy=first["policy"],
        exec_horizon=int(first["exec_horizon"]),
        frames=np.stack([c["frame"] for c in calls]),
        chunks=np.stack([c["chunk"] for c in calls]),
        states=None if states[0] is None else np.stack(states),
        policy_features=None if policies[0] is None else np.stack(policies),
        failure_onset=first.get("failure_onset"),
        extra=first.get("extra") or {},
        views={name: np.stack([c["views"][name] for c in calls]) for name in calls[0]["views"]},
    )
    check_episode_id(ep.episode_id, where)
    return ep
