"""Typed records of rollout data: one Episode in memory, one call on disk, and the shard index (index.json)."""

from __future__ import annotations

import json
import os
import re
from dataclasses import asdict, dataclass, field
from numbers import Integral
from pathlib import Path
from typing import Any, TypedDict

import numpy as np

from foresight_pl.data.io import write_json_atomic
from foresight_pl.data.remote import is_url, join, read_bytes
from foresight_pl.errors import DataError

INDEX_FILE = "index.json"
INDEX_FORMAT = "foresight-rollouts"
INDEX_VERSION = 1
IMAGE_FORMATS = ("png", "jpg")

# Episode ids become WebDataset keys `<episode_id>__<t:05d>`; WebDataset cuts the key at the first "."
# of a member name, and "/" would create folders inside the tar, so only these characters are allowed.
EPISODE_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_\-]*$")
# Extra camera streams are stored as members `view_<name>.<png|jpg>`; names follow the same rule.
VIEW_NAME_RE = EPISODE_ID_RE
ACTION_MODES = ("delta", "absolute", "unknown")


class CallMeta(TypedDict):
    """The `meta.json` member of one call sample (one policy call of one episode)."""

    episode_id: str
    t: int
    num_calls: int
    exec_horizon: int
    task: str
    policy: str
    label: int
    failure_onset: int | None
    extra: dict[str, Any]


class Call(TypedDict):
    """One decoded call sample, as returned by `shards.decode_call`."""

    key: str
    episode_id: str
    t: int
    num_calls: int
    label: int
    frame: np.ndarray  # uint8 (H, W, 3)
    chunk: np.ndarray  # float32 (Hc, A)
    state: np.ndarray | None  # float32 (S,)
    policy: np.ndarray | None  # float32 (Dp,)
    views: dict[str, np.ndarray]  # extra camera streams: name -> uint8 (H', W', 3); {} when none
    meta: CallMeta


def call_key(episode_id: str, t: int) -> str:
    """The WebDataset key of call t of an episode: `<episode_id>__<t:05d>`."""
    return f"{episode_id}__{t:05d}"


def parse_key(key: str) -> tuple[str, int]:
    """Split a call key `<episode_id>__<t:05d>` into (episode_id, t); raise DataError if malformed."""
    episode_id, sep, t_text = key.rpartition("__")
    if not sep or not episode_id or not t_text.isdigit():
        raise DataError(f"key {key!r}: expected '<episode_id>__<t:05d>'")
    return episode_id, int(t_text)


def check_episode_id(episode_id: object, where: str = "") -> str:
    """Return the id if it is usable in a WebDataset key, else raise DataError."""
    if not isinstance(episode_id, str) or not EPISODE_ID_RE.match(episode_id):
        raise DataError(
            f"{where}episode_id: expected letters, digits, '_' or '-' (no '.', '/' or spaces), found {episode_id!r}"
        )
    return episode_id


def _describe(x: object) -> str:
    if isinstance(x, np.ndarray):
        return f"{x.dtype} array of shape {tuple(x.shape)}"
    return f"{type(x).__name__} {x!r}"[:120]


def _is_int(x: object) -> bool:
    return isinstance(x, Integral) and not isinstance(x, bool)


def _check_array(
    name: str, x: object, dtype: type, ndim: int, shape_text: str, where: str, num_calls: int | None
) -> np.ndarray:
    if not isinstance(x, np.ndarray) or x.dtype != dtype or x.ndim != ndim:
        raise DataError(f"{where}{name}: expected {np.dtype(dtype)} array {shape_text}, found {_describe(x)}")
    if num_calls is not None and x.shape[0] != num_calls:
        raise DataError(f"{where}{name}: expected {num_calls} calls (frames has T={num_calls}), found {x.shape[0]}")
    if any(s == 0 for s in x.shape):
        raise DataError(f"{where}{name}: expected non-empty {shape_text}, found shape {tuple(x.shape)}")
    if x.dtype.kind == "f" and not np.isfinite(x).all():
        bad = np.argwhere(~np.isfinite(x))[0]
        raise DataError(f"{where}{name}: expected finite values, found {x[tuple(bad)]} at call t={bad[0]}")
    return x


@dataclass
class Episode:
    """One rollout: T policy calls with their observations, action chunks and the trajectory-level label."""

    episode_id: str
    label: int  # 1 = failure, 0 = success
    task: str
    policy: str
    exec_horizon: int  # H' <= Hc: how many steps of each chunk were executed before the next call
    frames: np.ndarray  # uint8 (T, H, W, 3): observation at each call
    chunks: np.ndarray  # float32 (T, Hc, A): action chunk predicted at each call
    states: np.ndarray | None = None  # float32 (T, S)
    policy_features: np.ndarray | None = None  # float32 (T, Dp)
    failure_onset: int | None = None  # first call whose execution contains the failure (failures only)
    extra: dict[str, Any] = field(default_factory=dict)
    views: dict[str, np.ndarray] = field(default_factory=dict)  # extra cameras: name -> uint8 (T, H', W', 3)

    @property
    def num_calls(self) -> int:
        """Number of policy calls T."""
        return int(self.frames.shape[0])

    def validate(self) -> Episode:
        """Check every field against the contract; raise DataError naming the episode and field."""
        where = f"episode {self.episode_id!r}: "
        check_episode_id(self.episode_id, where)
        if not _is_int(self.label) or self.label not in (0, 1):
            raise DataError(f"{where}label: expected 0 (success) or 1 (failure), found {_describe(self.label)}")
        for name in ("task", "policy"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value:
                raise DataError(f"{where}{name}: expected a non-empty string, found {_describe(value)}")
        _check_array("frames", self.frames, np.uint8, 4, "[T, H, W, 3]", where, None)
        if self.frames.shape[-1] != 3:
            raise DataError(f"{where}frames: expected 3 colour channels [T, H, W, 3], found shape {self.frames.shape}")
        T = self.num_calls
        _check_array("chunks", self.chunks, np.float32, 3, "[T, Hc, A]", where, T)
        if self.states is not None:
            _check_array("states", self.states, np.float32, 2, "[T, S]", where, T)
        if self.policy_features is not None:
            _check_array("policy_features", self.policy_features, np.float32, 2, "[T, Dp]", where, T)
        chunk_len = self.chunks.shape[1]
        if not _is_int(self.exec_horizon) or not 1 <= self.exec_horizon <= chunk_len:
            raise DataError(
                f"{where}exec_horizon: expected an int in 1..{chunk_len} (the chunk length), "
                f"found {_describe(self.exec_horizon)}"
            )
        if self.failure_onset is not None:
            if self.label != 1:
                raise DataError(f"{where}failure_onset: a success (label 0) has no onset, found {self.failure_onset}")
            if not _is_int(self.failure_onset) or not 0 <= self.failure_onset < T:
                raise DataError(
                    f"{where}failure_onset: expected a call index in 0..{T - 1}, found {_describe(self.failure_onset)}"
                )
        if not isinstance(self.views, dict):
            raise DataError(f"{where}views: expected a dict name -> frames, found {_describe(self.views)}")
        for name, frames in self.views.items():
            if not isinstance(name, str) or not VIEW_NAME_RE.match(name):
                raise DataError(f"{where}views: expected names of letters, digits, '_' or '-', found {name!r}")
            _check_array(f"views[{name}]", frames, np.uint8, 4, "[T, H, W, 3]", where, T)
            if frames.shape[-1] != 3:
                raise DataError(f"{where}views[{name}]: expected 3 colour channels, found shape {frames.shape}")
        if not isinstance(self.extra, dict):
            raise DataError(f"{where}extra: expected a dict, found {_describe(self.extra)}")
        try:
            json.dumps(self.extra, allow_nan=False)
        except (TypeError, ValueError) as err:
            raise DataError(f"{where}extra: expected JSON-serialisable values, found {err}") from None
        return self


@dataclass
class EpisodeFacts:
    """The episode-level facts every index row holds (rollout and feature shards alike)."""

    episode_id: str
    label: int
    task: str
    policy: str
    num_calls: int
    shard: str
    failure_onset: int | None = None
    exec_horizon: int | None = None


@dataclass
class EpisodeRecord(EpisodeFacts):
    """One row of a rollout index.json: the shared facts plus the source's extra metadata."""

    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class ShardInfo:
    """One shard of index.json: file name (relative to the index), call and byte counts, episodes in order."""

    name: str
    num_calls: int
    num_bytes: int
    episodes: list[str]


@dataclass
class ShardIndex:
    """index.json: data-set-wide facts plus one record per shard and per episode."""

    dataset: str
    action_dim: int
    chunk_len: int
    image_size: tuple[int, int]  # (H, W)
    state_dim: int | None
    image_format: str
    shards: list[ShardInfo]
    episodes: list[EpisodeRecord]
    policy_dim: int | None = None
    version: int = INDEX_VERSION
    views: dict[str, tuple[int, int]] = field(default_factory=dict)  # extra camera name -> (H, W)
    schema: dict[str, Any] | None = None  # declared action / state meaning (check_data_schema)

    @property
    def num_calls(self) -> int:
        """Total number of calls over all shards."""
        return sum(s.num_calls for s in self.shards)

    @property
    def episode_ids(self) -> list[str]:
        """Episode ids in storage order."""
        return [e.episode_id for e in self.episodes]

    def episode(self, episode_id: str) -> EpisodeRecord:
        """The record of one episode; DataError if the index does not have it."""
        for rec in self.episodes:
            if rec.episode_id == episode_id:
                return rec
        raise DataError(f"index.json: no episode {episode_id!r} (the index has {len(self.episodes)} episodes)")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict in the on-disk layout."""
        d = asdict(self)
        d["image_size"] = list(self.image_size)
        d["views"] = {k: list(v) for k, v in self.views.items()}
        return {"format": INDEX_FORMAT, **d}

    def to_path(self, path: str | os.PathLike) -> Path:
        """Write index.json into `path` (a shard directory, or a file path ending in .json); returns the file."""
        return write_json_atomic(_index_file(path), self.to_dict())  # a reader never sees half an index

    @classmethod
    def from_path(cls, path: str | os.PathLike) -> ShardIndex:
        """Read and validate index.json from a shard directory (or the file itself); raise DataError if bad."""
        if is_url(path):  # a shard directory by URL (http(s), s3, gs, any fsspec URL)
            url = str(path)
            file_name = url if url.endswith(".json") else str(join(url, INDEX_FILE))
            try:
                text = read_bytes(file_name)
            except FileNotFoundError:
                raise DataError(f"{file_name}: no index.json (expected a rollout shard directory)") from None
            except OSError as err:
                raise DataError(f"{file_name}: not readable: {err}") from None
        else:
            file = _index_file(path)
            file_name = str(file)
            if not file.is_file():
                raise DataError(f"{file}: no index.json (expected a rollout shard directory written by foresight)")
            try:
                text = file.read_bytes()
            except OSError as err:
                raise DataError(f"{file}: not readable: {err}") from None
        try:
            raw = json.loads(text)
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise DataError(f"{file_name}: not readable as JSON: {err}") from None
        return cls.from_dict(raw, where=file_name)

    @classmethod
    def from_dict(cls, raw: object, where: str = INDEX_FILE) -> ShardIndex:
        """Build and validate an index from its JSON dict; raise DataError naming the field."""
        r = _Reader(raw, where)
        if r.get("format", str) != INDEX_FORMAT:
            raise DataError(f"{where}: format: expected {INDEX_FORMAT!r}, found {r.raw.get('format')!r}")
        version = r.get("version", int)
        if version != INDEX_VERSION:
            raise DataError(f"{where}: version: expected {INDEX_VERSION}, found {version}")
        image_size = r.get("image_size", list)
        if len(image_size) != 2 or not all(_is_int(v) and v > 0 for v in image_size):
            raise DataError(f"{where}: image_size: expected [H, W] positive ints, found {image_size!r}")
        image_format = r.get("image_format", str)
        if image_format not in IMAGE_FORMATS:
            raise DataError(f"{where}: image_format: expected one of {IMAGE_FORMATS}, found {image_format!r}")
        index = cls(
            dataset=r.get("dataset", str),
            action_dim=r.positive("action_dim"),
            chunk_len=r.positive("chunk_len"),
            image_size=(int(image_size[0]), int(image_size[1])),
            state_dim=r.positive("state_dim", optional=True),
            image_format=image_format,
            policy_dim=r.positive("policy_dim", optional=True),
            shards=[_shard_info(s, f"{where}: shards[{i}]") for i, s in enumerate(r.get("shards", list))],
            episodes=[_episode_record(e, f"{where}: episodes[{i}]") for i, e in enumerate(r.get("episodes", list))],
            version=version,
            views=_views(r.get("views", dict, optional=True) or {}, where),
        )
        schema = r.get("schema", dict, optional=True)
        if schema is not None:
            index.schema = check_data_schema(schema, index.action_dim, index.state_dim, f"{where}: schema")
        index.check_consistent(where)
        return index

    def check_consistent(self, where: str = INDEX_FILE) -> None:
        """Shards and episode rows must describe each other exactly (ids, shards, call counts)."""
        names = [s.name for s in self.shards]
        if len(set(names)) != len(names):
            raise DataError(
                f"{where}: shards: duplicate shard names {sorted({n for n in names if names.count(n) > 1})}"
            )
        ids = self.episode_ids
        if len(set(ids)) != len(ids):
            raise DataError(f"{where}: episodes: duplicate episode ids {sorted({i for i in ids if ids.count(i) > 1})}")
        by_shard: dict[str, list[EpisodeRecord]] = {n: [] for n in names}
        for rec in self.episodes:
            if rec.shard not in by_shard:
                raise DataError(f"{where}: episode {rec.episode_id!r}: shard {rec.shard!r} is not in shards {names}")
            by_shard[rec.shard].append(rec)
        for s in self.shards:
            listed = [e.episode_id for e in by_shard[s.name]]
            if listed != s.episodes:
                raise DataError(
                    f"{where}: shard {s.name!r}: episodes expected {listed} (from the episode rows), found {s.episodes}"
                )
            calls = sum(e.num_calls for e in by_shard[s.name])
            if calls != s.num_calls:
                raise DataError(
                    f"{where}: shard {s.name!r}: num_calls expected {calls} (sum over its episodes), "
                    f"found {s.num_calls}"
                )


def _views(raw: dict[str, Any], where: str) -> dict[str, tuple[int, int]]:
    out = {}
    for name, size in raw.items():
        if not VIEW_NAME_RE.match(name) or not isinstance(size, list) or len(size) != 2:
            raise DataError(f"{where}: views: expected name -> [H, W], found {name!r}: {size!r}")
        if not all(_is_int(v) and v > 0 for v in size):
            raise DataError(f"{where}: views[{name}]: expected [H, W] positive ints, found {size!r}")
        out[name] = (int(size[0]), int(size[1]))
    return out


def _names(raw: object, dim: int | None, where: str) -> list[str] | None:
    if raw is None:
        return None
    if not isinstance(raw, list) or not all(isinstance(n, str) for n in raw):
        raise DataError(f"{where}: names: expected a list of strings, found {_describe(raw)}")
    if dim is not None and len(raw) != dim:
        raise DataError(f"{where}: names: expected {dim} names (one per dimension), found {len(raw)}")
    return list(raw)


def _units(raw: object, dim: int | None, where: str) -> str | list[str] | None:
    if raw is None or isinstance(raw, str):
        return raw
    if isinstance(raw, list) and all(isinstance(u, str) for u in raw) and (dim is None or len(raw) == dim):
        return list(raw)
    raise DataError(f"{where}: units: expected a string or one string per dimension ({dim}), found {_describe(raw)}")


def check_data_schema(raw: object, action_dim: int, state_dim: int | None, where: str = "schema") -> dict[str, Any]:
    """Check the declared meaning of actions and states; returns the normalised dict; DataError if bad.

    `{"action": {"names", "units", "mode": delta|absolute|unknown, "gripper"}, "state": {"names", "units"},
    "camera": source key of frame.*, "views": {name: source key}, "source": {...}}`; every field optional
    but `action.mode`. Names must have one entry per dimension.
    """
    if not isinstance(raw, dict):
        raise DataError(f"{where}: expected a JSON object, found {_describe(raw)}")
    action = raw.get("action", {})
    if not isinstance(action, dict):
        raise DataError(f"{where}: action: expected a JSON object, found {_describe(action)}")
    mode = action.get("mode", "unknown")
    if mode not in ACTION_MODES:
        raise DataError(f"{where}: action: mode: expected one of {ACTION_MODES}, found {mode!r}")
    gripper = action.get("gripper")
    if gripper is not None and not isinstance(gripper, str):
        raise DataError(f"{where}: action: gripper: expected a string (e.g. '-1 open, +1 close'), found {gripper!r}")
    out: dict[str, Any] = dict(raw)
    out["action"] = {
        **action,
        "names": _names(action.get("names"), action_dim, f"{where}: action"),
        "units": _units(action.get("units"), action_dim, f"{where}: action"),
        "mode": mode,
        "gripper": gripper,
    }
    state = raw.get("state")
    if state is not None:
        if not isinstance(state, dict):
            raise DataError(f"{where}: state: expected a JSON object, found {_describe(state)}")
        if state_dim is None:
            raise DataError(f"{where}: state: declared, but the data set has no states (state_dim null)")
        out["state"] = {
            **state,
            "names": _names(state.get("names"), state_dim, f"{where}: state"),
            "units": _units(state.get("units"), state_dim, f"{where}: state"),
        }
    return out


def _index_file(path: str | os.PathLike) -> Path:
    p = Path(path)
    return p if p.suffix == ".json" else p / INDEX_FILE


class _Reader:
    """Typed field access on a JSON dict with DataErrors that name the field."""

    def __init__(self, raw: object, where: str):
        if not isinstance(raw, dict):
            raise DataError(f"{where}: expected a JSON object, found {type(raw).__name__}")
        self.raw, self.where = raw, where

    def get(self, key: str, typ: type, optional: bool = False) -> Any:
        if key not in self.raw:
            if optional:
                return None
            raise DataError(f"{self.where}: missing field {key!r}")
        value = self.raw[key]
        if value is None and optional:
            return None
        ok = _is_int(value) if typ is int else isinstance(value, typ)
        if not ok:
            raise DataError(f"{self.where}: {key}: expected {typ.__name__}, found {_describe(value)}")
        return value

    def positive(self, key: str, optional: bool = False) -> Any:
        value = self.get(key, int, optional)
        if value is not None and value <= 0:
            raise DataError(f"{self.where}: {key}: expected a positive int, found {value}")
        return value


def _shard_info(raw: object, where: str) -> ShardInfo:
    r = _Reader(raw, where)
    episodes = r.get("episodes", list)
    if not all(isinstance(e, str) for e in episodes):
        raise DataError(f"{where}: episodes: expected a list of episode ids")
    name = r.get("name", str)
    if "/" in name or name.startswith(".") or not name.endswith(".tar"):
        raise DataError(f"{where}: name: expected a .tar file name inside the shard directory, found {name!r}")
    return ShardInfo(name=name, num_calls=r.get("num_calls", int), num_bytes=r.get("num_bytes", int), episodes=episodes)


def _episode_record(raw: object, where: str) -> EpisodeRecord:
    r = _Reader(raw, where)
    episode_id = check_episode_id(r.get("episode_id", str), f"{where}: ")
    where = f"{where} ({episode_id})"
    r.where = where
    label = r.get("label", int)
    if label not in (0, 1):
        raise DataError(f"{where}: label: expected 0 (success) or 1 (failure), found {label}")
    num_calls = r.positive("num_calls")
    onset = r.get("failure_onset", int, optional=True)
    if onset is not None and (label != 1 or not 0 <= onset < num_calls):
        raise DataError(f"{where}: failure_onset: expected None or a call index of a failure, found {onset}")
    extra = r.get("extra", dict, optional=True)
    return EpisodeRecord(
        episode_id=episode_id,
        label=label,
        task=r.get("task", str),
        policy=r.get("policy", str),
        num_calls=num_calls,
        shard=r.get("shard", str),
        failure_onset=onset,
        exec_horizon=r.positive("exec_horizon", optional=True),
        extra=extra or {},
    )
