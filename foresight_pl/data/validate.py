"""`foresight data validate`: check every shard against index.json and report every problem, not just the first."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from foresight_pl.data.images import decode_image
from foresight_pl.data.remote import file_size, is_url, join, list_tars
from foresight_pl.data.schema import ShardIndex, parse_key
from foresight_pl.data.shards import decode_meta, iter_raw_samples, load_npy
from foresight_pl.errors import DataError


@dataclass
class Problem:
    """One thing wrong with a data set: where (shard, key) and what was expected versus found."""

    shard: str | None
    key: str | None
    message: str

    def __str__(self) -> str:
        parts = [f"shard {self.shard}" if self.shard else "", f"key {self.key}" if self.key else "", self.message]
        return ": ".join(p for p in parts if p)


@dataclass
class ValidationReport:
    """Result of validating a shard directory."""

    root: str
    problems: list[Problem] = field(default_factory=list)
    num_shards: int = 0
    num_episodes: int = 0
    num_calls: int = 0

    @property
    def ok(self) -> bool:
        """True when no problem was found."""
        return not self.problems

    def summary(self) -> str:
        """One line: either the counts that matched or how many problems in how many shards."""
        if self.ok:
            return (
                f"ok: {self.root}: {self.num_episodes} episodes, {self.num_calls} calls in {self.num_shards} "
                "shards match index.json"
            )
        shards = {p.shard for p in self.problems if p.shard}
        return f"{self.root}: {len(self.problems)} problem(s) in {len(shards)} shard(s)"

    def raise_if_failed(self, show: int = 10) -> None:
        """Raise DataError with the summary and the first `show` problems when anything is wrong."""
        if not self.ok:
            lines = [self.summary()] + [f"  {p}" for p in self.problems[:show]]
            if len(self.problems) > show:
                lines.append(f"  ... and {len(self.problems) - show} more (foresight data validate lists all)")
            raise DataError("\n".join(lines))


class _EpisodeState:
    """What validate has seen of one episode so far."""

    def __init__(self, episode_id: str, shard: str):
        self.episode_id, self.shard = episode_id, shard
        self.next_t = 0
        self.count = 0
        self.meta: dict[str, Any] | None = None
        self.last_key: str | None = None


def validate_dataset(path: str | os.PathLike) -> ValidationReport:
    """Check a shard directory against its index.json; returns every problem found (does not raise)."""
    root = path if is_url(path) else Path(path)  # a URL stays a string (Path would fold its '//')
    report = ValidationReport(str(root))
    try:
        index = ShardIndex.from_path(root)
    except DataError as err:
        report.problems.append(Problem(None, None, str(err)))
        return report
    report.num_shards = len(index.shards)
    listed = {s.name for s in index.shards}
    for extra in [n for n in list_tars(root) or [] if n not in listed]:  # plain http cannot list: skipped
        report.problems.append(Problem(extra, None, "tar file is not listed in index.json"))
    records = {r.episode_id: r for r in index.episodes}
    seen: dict[str, _EpisodeState] = {}
    for shard in index.shards:
        _validate_shard(root, shard.name, shard.num_calls, shard.num_bytes, index, records, seen, report)
    for rec in index.episodes:
        if rec.episode_id not in seen:
            report.problems.append(
                Problem(
                    rec.shard, None, f"episode {rec.episode_id}: listed in index.json, found no calls in the shards"
                )
            )
    report.num_episodes = len(seen)
    return report


def _validate_shard(
    root: str | Path,
    name: str,
    num_calls: int,
    num_bytes: int,
    index: ShardIndex,
    records: dict[str, Any],
    seen: dict[str, _EpisodeState],
    report: ValidationReport,
) -> None:
    problems = report.problems

    def problem(key: str | None, message: str) -> None:
        problems.append(Problem(name, key, message))

    file = join(root, name)
    try:
        size = file_size(file)
    except OSError as err:
        problem(None, f"shard file not readable: {err}")
        return
    if size is None:
        problem(None, "shard file listed in index.json does not exist")
        return
    if size != num_bytes:
        problem(None, f"file size expected {num_bytes} bytes (index.json), found {size}")
    current: _EpisodeState | None = None
    calls = 0
    try:
        for sample in iter_raw_samples(file):
            calls += 1
            key = sample["__key__"]
            meta = _check_members(sample, index, lambda msg, key=key: problem(key, msg))
            try:
                episode_id, t = parse_key(key)
            except DataError as err:
                problem(key, str(err))
                continue
            if current is None or current.episode_id != episode_id:
                if current is not None:
                    _finish_episode(current, records, problem)
                if episode_id in seen:
                    first = seen[episode_id].shard
                    where = "earlier in this shard" if first == name else f"in shard {first}"
                    problem(key, f"episode {episode_id}: calls continue here after the episode ended {where}")
                    current = seen[episode_id]
                else:
                    current = seen[episode_id] = _EpisodeState(episode_id, name)
                    rec = records.get(episode_id)
                    if rec is None:
                        problem(key, f"episode {episode_id} is not in index.json")
                    elif rec.shard != name:
                        problem(key, f"episode {episode_id}: expected in shard {rec.shard} (index.json), found here")
            _check_call_order(current, t, key, problem)
            _check_meta(current, meta, key, records.get(episode_id), index, problem)
            current.count += 1
            current.last_key = key
    except DataError as err:  # truncated/corrupt tar: iter_raw_samples names the last good key
        problem(current.last_key if current else None, str(err).removeprefix(f"shard {name}: "))
    if current is not None:
        _finish_episode(current, records, problem)
    report.num_calls += calls
    if calls != num_calls:
        problem(None, f"expected {num_calls} calls (index.json), found {calls}")


def _check_call_order(ep: _EpisodeState, t: int, key: str, problem: Any) -> None:
    if t == ep.next_t:
        ep.next_t += 1
        return
    if t > ep.next_t:
        missing = f"t={ep.next_t}" if t == ep.next_t + 1 else f"t={ep.next_t}..{t - 1}"
        problem(key, f"episode {ep.episode_id}: expected call t={ep.next_t}, found t={t} (missing {missing})")
        ep.next_t = t + 1
    else:
        problem(key, f"episode {ep.episode_id}: expected call t={ep.next_t}, found t={t} (out of order or repeated)")


def _check_meta(
    ep: _EpisodeState, meta: dict[str, Any] | None, key: str, rec: Any, index: ShardIndex, problem: Any
) -> None:
    if meta is None:
        return
    if ep.meta is None:
        ep.meta = meta
        if rec is not None:
            for k in ("label", "task", "policy", "num_calls", "failure_onset", "exec_horizon"):
                found = meta.get(k)
                if k == "exec_horizon" and rec.exec_horizon is None:
                    continue
                if found != getattr(rec, k):
                    problem(key, f"meta.json {k}: expected {getattr(rec, k)!r} (index.json), found {found!r}")
        if not 1 <= meta["exec_horizon"] <= index.chunk_len:
            problem(
                key, f"meta.json exec_horizon: expected 1..{index.chunk_len} (chunk_len), found {meta['exec_horizon']}"
            )
        return
    for k in ("label", "task", "policy", "num_calls", "exec_horizon", "failure_onset"):
        if meta.get(k) != ep.meta.get(k):
            what = "one label per episode" if k == "label" else "the same value in every call"
            problem(key, f"meta.json {k}: expected {ep.meta.get(k)!r} ({what}), found {meta.get(k)!r}")


def _finish_episode(ep: _EpisodeState, records: dict[str, Any], problem: Any) -> None:
    expected = [ep.meta["num_calls"]] if ep.meta else []
    rec = records.get(ep.episode_id)
    if rec is not None:
        expected.append(rec.num_calls)
    for n in sorted(set(expected)):
        if ep.next_t < n:
            missing = f"t={ep.next_t}" if ep.next_t == n - 1 else f"t={ep.next_t}..{n - 1}"
            problem(ep.last_key, f"episode {ep.episode_id}: expected {n} calls, found {ep.count} (missing {missing})")
        elif ep.count > n or ep.next_t > n:
            problem(ep.last_key, f"episode {ep.episode_id}: expected {n} calls, found calls up to t={ep.next_t - 1}")


def _check_members(sample: dict[str, Any], index: ShardIndex, problem: Any) -> dict[str, Any] | None:
    """Decode and check every member of one sample; report each bad member; return the meta dict if usable."""
    expected = {f"frame.{index.image_format}", "chunk.npy", "meta.json"}
    if index.state_dim is not None:
        expected.add("state.npy")
    if index.policy_dim is not None:
        expected.add("policy.npy")
    views = {f"view_{name}.{index.image_format}": size for name, size in index.views.items()}
    expected.update(views)
    present = {k for k in sample if not k.startswith("__")}
    for m in sorted(expected - present):
        problem(f"missing member {m}")
    for m in sorted(present - expected):
        problem(f"unexpected member {m} (expected {', '.join(sorted(expected))})")
    frame_member = f"frame.{index.image_format}"
    if frame_member in sample:
        try:
            frame = decode_image(sample[frame_member])
            want = (*index.image_size, 3)
            if frame.shape != want:
                problem(f"{frame_member}: expected shape {want} (index.json image_size), found {frame.shape}")
        except DataError as err:
            problem(f"{frame_member}: {err}")
    for member, size in views.items():
        if member in sample:
            try:
                view = decode_image(sample[member])
                if view.shape != (*size, 3):
                    problem(f"{member}: expected shape {(*size, 3)} (index.json views), found {view.shape}")
            except DataError as err:
                problem(f"{member}: {err}")
    arrays = [("chunk.npy", (index.chunk_len, index.action_dim), ("float32",))]
    if index.state_dim is not None:
        arrays.append(("state.npy", (index.state_dim,), ("float32",)))
    if index.policy_dim is not None:
        arrays.append(("policy.npy", (index.policy_dim,), ("float32", "float16")))
    for member, shape, dtypes in arrays:
        if member in sample:
            _check_array(sample[member], member, shape, dtypes, problem)
    if "meta.json" not in sample:
        return None
    key = sample["__key__"]
    try:
        meta = decode_meta(sample["meta.json"], "")
    except DataError as err:
        problem(str(err))
        return None  # a meta.json with a missing or bad field is reported once; its other fields are not trusted
    try:
        episode_id, t = parse_key(key)
        if meta["episode_id"] != episode_id or meta["t"] != t:
            problem(
                f"meta.json: expected episode_id {episode_id!r} and t {t} (from the key), "
                f"found {meta['episode_id']!r} and {meta['t']!r}"
            )
    except DataError:
        pass  # the caller reports the malformed key
    return meta


def _check_array(data: bytes, member: str, shape: tuple[int, ...], dtypes: tuple[str, ...], problem: Any) -> None:
    try:
        arr = load_npy(data, "", member)
    except DataError as err:
        problem(str(err))
        return
    if arr.dtype.name not in dtypes or arr.shape != shape:
        want = "/".join(dtypes)
        problem(f"{member}: expected {want} {shape} (index.json), found {arr.dtype} {tuple(arr.shape)}")
        return
    if not np.isfinite(arr).all():
        bad = [int(i) for i in np.argwhere(~np.isfinite(arr))[0]]
        problem(f"{member}: expected finite values, found {arr[tuple(bad)]} at index {bad}")
