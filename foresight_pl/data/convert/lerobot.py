"""`foresight data convert lerobot ROOT OUT`: LeRobot v2.1 / v3.0 data sets (parquet + mp4) into rollout shards.

Read with pyarrow and PyAV only (extra `foresight-pl[lerobot]`; the `lerobot` package pins an old torch).
Paths come from `meta/info.json`'s `data_path` / `video_path` templates:

* v2.1: one parquet and one mp4 per camera per episode; episodes listed in `meta/episodes.jsonl`;
  a video's frames start at timestamp 0.
* v3.0: many episodes per parquet / mp4 file; one row per episode in `meta/episodes/*/*.parquet` with
  `data/chunk_index|file_index`, `videos/<key>/chunk_index|file_index|from_timestamp|to_timestamp`.

Each episode's N frames become policy calls every `exec_horizon` frames (`common.call_frames`);
the chunk of a call is the Hc recorded actions from its frame on.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from foresight_pl.data.convert.common import (
    LabelResolver,
    call_frames,
    chunks_at,
    finite_rewards,
    float_frames,
    load_label_map,
    progress,
    require,
    success_flag,
    view_name,
)
from foresight_pl.data.schema import Episode, ShardIndex
from foresight_pl.data.shards import write_rollout_shards
from foresight_pl.errors import DataError

VERSIONS = ("v2.1", "v3.0")
INFO_FILE = "meta/info.json"


@dataclass
class LeRobotOptions:
    """How LeRobot episodes become rollouts (the CLI flags of `convert lerobot`)."""

    exec_horizon: int  # H': frames (executed actions) per policy call
    chunk_len: int | None = None  # Hc >= H' (default H')
    cameras: Sequence[str] = ()  # video feature keys; the first is frame.*, the others views (default: the only one)
    action_key: str = "action"
    state_key: str | None = "observation.state"  # None or "": no states
    labels: str | None = None  # label map file (JSON / CSV episode -> label)
    default_label: int | None = None  # label of episodes nothing else labels (None: error)
    success_reward: float = 1.0  # next.reward >= this at any frame = success
    policy: str = "recorded"  # LeRobot does not record which policy produced an episode
    task: str | None = None  # task of episodes without one in the metadata
    schema: dict[str, Any] = field(default_factory=dict)  # action/state meaning merged into index.json
    progress: bool = True


def _info(root: Path) -> dict[str, Any]:
    file = root / INFO_FILE
    if not file.is_file():
        raise DataError(f"{root}: no {INFO_FILE} (expected a LeRobot v2.1 or v3.0 data set root)")
    try:
        info = json.loads(file.read_text())
    except json.JSONDecodeError as err:
        raise DataError(f"{file}: not valid JSON: {err}") from None
    if not isinstance(info, dict):
        raise DataError(f"{file}: expected a JSON object (LeRobot's info.json), found a {type(info).__name__}")
    version = info.get("codebase_version")
    if version not in VERSIONS:
        raise DataError(f"{file}: codebase_version: expected one of {VERSIONS}, found {version!r}")
    for k in ("fps", "features", "data_path"):
        if k not in info:
            raise DataError(f"{file}: missing field {k!r}")
    fps, chunks = info["fps"], info.get("chunks_size", 1000)
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not np.isfinite(fps) or fps <= 0:
        raise DataError(f"{file}: fps: expected a positive number of frames per second, found {fps!r}")
    if isinstance(chunks, bool) or not isinstance(chunks, int) or chunks < 1:
        raise DataError(f"{file}: chunks_size: expected a positive integer (episodes per chunk), found {chunks!r}")
    if not isinstance(info["features"], dict):
        raise DataError(
            f"{file}: features: expected an object of feature specs, found {type(info['features']).__name__}"
        )
    for k in ("data_path", "video_path"):
        if k in info and not isinstance(info[k], str):
            raise DataError(f"{file}: {k}: expected a path template string, found {info[k]!r}")
    return info


def _path(root: Path, info: dict[str, Any], key: str, **fields: Any) -> Path:
    """root / info[key] with its placeholders filled; DataError naming an unknown placeholder."""
    try:
        return root / info[key].format(**fields)
    except (KeyError, IndexError, ValueError) as err:
        raise DataError(
            f"{root / INFO_FILE}: {key}: cannot fill {info[key]!r} ({type(err).__name__}: {err}); expected "
            f"placeholders among {sorted(fields)}"
        ) from None


def _read_parquet(path: Path) -> Any:
    """A pyarrow Table of one parquet file; DataError if it is not a readable parquet file."""
    pq = require("pyarrow.parquet", "lerobot")
    try:
        return pq.read_table(path)
    except Exception as err:  # pyarrow raises ArrowInvalid / OSError for cut or foreign files
        raise DataError(f"{path}: not a readable parquet file ({type(err).__name__}: {err})") from None


def _frame_array(rows: dict[str, Any], key: str, where: str) -> np.ndarray:
    """A per-frame numeric column as float64 (N, ...); DataError naming rows of unequal length."""
    try:
        return np.asarray(rows[key], dtype=np.float64)
    except (TypeError, ValueError):
        sizes = sorted({len(v) if isinstance(v, (list, tuple)) else -1 for v in rows[key]})
        raise DataError(
            f"{where}: {key}: expected one numeric row of the same length per frame, found row lengths {sizes} "
            "(-1: not a list)"
        ) from None


def _feature_names(feature: dict[str, Any] | None) -> list[str] | None:
    names = None if feature is None else feature.get("names")
    if isinstance(names, dict) and len(names) == 1:  # {"motors": [...]} in some data sets
        names = next(iter(names.values()))
    return [str(n) for n in names] if isinstance(names, list) and all(isinstance(n, str) for n in names) else None


def _choose_cameras(info: dict[str, Any], cameras: Sequence[str], where: str) -> list[str]:
    videos = [k for k, f in info["features"].items() if isinstance(f, dict) and f.get("dtype") == "video"]
    images = [k for k, f in info["features"].items() if isinstance(f, dict) and f.get("dtype") == "image"]
    if not cameras:
        if len(videos) != 1:
            raise DataError(
                f"{where}: expected --camera KEY to choose among the video features {videos or 'none'}"
                + (f" (image features {images} stored in parquet are not supported)" if images else "")
            )
        return videos
    for key in cameras:
        if key not in videos:
            raise DataError(
                f"{where}: camera {key!r}: expected one of the video features {videos or 'none'}"
                + (f" ({key} is an image feature stored in parquet, not supported)" if key in images else "")
            )
    names = [view_name(k) for k in cameras[1:]]
    if len(set(names)) != len(names) or len(set(cameras)) != len(cameras):
        raise DataError(f"{where}: cameras {list(cameras)}: expected distinct keys (extra views named {names})")
    return list(cameras)


@dataclass
class _EpisodeRef:
    """Where one episode's rows and video segments are."""

    index: int
    length: int
    tasks: list[str]
    data_file: Path
    videos: dict[str, tuple[Path, float, float]]  # camera -> (mp4, from_timestamp, to_timestamp)


def _episodes_v21(root: Path, info: dict[str, Any], cameras: list[str]) -> list[_EpisodeRef]:
    file = root / "meta/episodes.jsonl"
    if not file.is_file():
        raise DataError(f"{root}: no meta/episodes.jsonl (a v2.1 data set lists its episodes there)")
    chunks_size = int(info.get("chunks_size", 1000))
    refs = []
    for n, line in enumerate(file.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            i, length = int(row["episode_index"]), int(row["length"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
            raise DataError(f"{file}: line {n}: expected {{episode_index, length, tasks}}, found error {err}") from None
        chunk = i // chunks_size
        fmt = {"episode_chunk": chunk, "episode_index": i}
        videos = {k: (_path(root, info, "video_path", video_key=k, **fmt), 0.0, float("inf")) for k in cameras}
        refs.append(
            _EpisodeRef(
                i, length, _tasks(row.get("tasks"), f"{file}: line {n}"), _path(root, info, "data_path", **fmt), videos
            )
        )
    return refs


def _episodes_v30(root: Path, info: dict[str, Any], cameras: list[str]) -> list[_EpisodeRef]:
    require("pyarrow.parquet", "lerobot")  # the extra named if missing
    files = sorted((root / "meta/episodes").glob("*/*.parquet"))
    if not files:
        raise DataError(f"{root}: no meta/episodes/*/*.parquet (a v3.0 data set lists its episodes there)")
    refs = []
    for file in files:
        table = _read_parquet(file).to_pydict()
        need = ["episode_index", "length", "data/chunk_index", "data/file_index"]
        for k in cameras:
            need += [f"videos/{k}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
        missing = [c for c in need if c not in table]
        if missing:
            raise DataError(f"{file}: missing episode columns {missing}")
        for r in range(len(table["episode_index"])):
            data = _path(
                root,
                info,
                "data_path",
                chunk_index=table["data/chunk_index"][r],
                file_index=table["data/file_index"][r],
            )
            videos = {}
            for k in cameras:
                path = _path(
                    root,
                    info,
                    "video_path",
                    video_key=k,
                    chunk_index=table[f"videos/{k}/chunk_index"][r],
                    file_index=table[f"videos/{k}/file_index"][r],
                )
                videos[k] = (
                    path,
                    float(table[f"videos/{k}/from_timestamp"][r]),
                    float(table[f"videos/{k}/to_timestamp"][r]),
                )
            tasks = _tasks(table["tasks"][r] if "tasks" in table else None, f"{file}: row {r}")
            refs.append(_EpisodeRef(int(table["episode_index"][r]), int(table["length"][r]), tasks, data, videos))
    return sorted(refs, key=lambda e: e.index)


class _Tables:
    """Parquet data files, read once each (v3.0 files hold many episodes; converted episode by episode).

    The table stays in Arrow; only one episode's rows are turned into Python / numpy values at a time.
    """

    def __init__(self) -> None:
        self.path: Path | None = None
        self.table: Any = None
        self.episode_index: np.ndarray = np.empty(0, np.int64)
        self.frame_index: np.ndarray | None = None

    def rows(self, ref: _EpisodeRef, where: str) -> dict[str, Any]:
        require("pyarrow.parquet", "lerobot")  # the extra named if missing
        if ref.data_file != self.path:
            if not ref.data_file.is_file():
                raise DataError(f"{where}: data file {ref.data_file} does not exist")
            self.table = _read_parquet(ref.data_file)
            self.path = ref.data_file
            if "episode_index" not in self.table.column_names:
                raise DataError(f"{ref.data_file}: no episode_index column")
            self.episode_index = self.table.column("episode_index").to_numpy()
            names = self.table.column_names
            self.frame_index = self.table.column("frame_index").to_numpy() if "frame_index" in names else None
        (rows,) = np.nonzero(self.episode_index == ref.index)
        if self.frame_index is not None:
            rows = rows[np.argsort(self.frame_index[rows], kind="stable")]
            twice = np.flatnonzero(np.diff(self.frame_index[rows]) == 0)
            if twice.size:
                raise DataError(
                    f"{where}: frame_index: {self.frame_index[rows][twice[0]]} appears more than once in "
                    f"{ref.data_file} ({twice.size} duplicate row(s)); each frame must be recorded once"
                )
        if len(rows) != ref.length:
            raise DataError(
                f"{where}: expected {ref.length} frame rows (episode metadata length), "
                f"found {len(rows)} in {ref.data_file}"
            )
        return self.table.take(rows).to_pydict()


def decode_segment(
    path: Path, start: float, stop: float, want: np.ndarray, fps: float, where: str
) -> tuple[np.ndarray, int]:
    """Decode the frames of [start, stop) s of an mp4; keep those at times `want` (s, sorted).

    -> (uint8 (len(want), H, W, 3), number of frames in the segment). PyAV (bundled FFmpeg) decodes
    sequentially from the key frame before `start`; frames are matched to times within a quarter frame.
    """
    av = require("av", "lerobot")
    if not path.is_file():
        raise DataError(f"{where}: video file {path} does not exist")
    tol = 0.25 / fps
    kept: list[np.ndarray] = []
    count, j = 0, 0
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise DataError(f"{where}: {path} has no video stream")
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            if start > 0:
                container.seek(int(max(start - 1.0, 0) / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                t = float(frame.pts * stream.time_base)
                if t < start - tol:
                    continue
                if t >= stop - tol:
                    break
                count += 1
                if j < len(want) and abs(t - want[j]) <= tol:
                    kept.append(frame.to_ndarray(format="rgb24"))
                    j += 1
                elif j < len(want) and t > want[j] + tol:
                    raise DataError(f"{where}: {path}: no video frame at t={want[j]:.4f} s (next frame at {t:.4f} s)")
    except av.error.FFmpegError as err:
        raise DataError(f"{where}: {path}: not decodable: {err}") from None
    if j < len(want):
        raise DataError(f"{where}: {path}: video ends before t={want[j]:.4f} s ({count} frames decoded)")
    return np.stack(kept), count


def iter_lerobot_episodes(root: str | os.PathLike, opts: LeRobotOptions) -> Iterator[Episode]:
    """Episodes of a LeRobot v2.1 / v3.0 data set, in episode_index order; DataError on bad input."""
    root = Path(root)
    info = _info(root)
    where_root = str(root)
    version = info["codebase_version"]
    fps = float(info["fps"])
    cameras = _choose_cameras(info, opts.cameras, where_root)
    if opts.action_key not in info["features"]:
        raise DataError(f"{root / INFO_FILE}: no feature {opts.action_key!r} (features: {sorted(info['features'])})")
    state_key = opts.state_key if opts.state_key and opts.state_key in info["features"] else None
    if opts.state_key and state_key is None and opts.state_key != "observation.state":
        raise DataError(
            f"{root / INFO_FILE}: no state feature {opts.state_key!r} (features: {sorted(info['features'])})"
        )
    if "video_path" not in info:
        raise DataError(f"{root / INFO_FILE}: missing field 'video_path'")
    refs = (_episodes_v21 if version == "v2.1" else _episodes_v30)(root, info, cameras)
    if not refs:
        raise DataError(f"{root}: the metadata lists no episodes")
    chunk_len = opts.chunk_len or opts.exec_horizon
    labels = LabelResolver(load_label_map(opts.labels), opts.default_label)
    tasks_by_index = _task_table(root, version)
    tables = _Tables()
    for ref in progress(refs, len(refs), f"lerobot {version}", opts.progress):
        where = f"{root}: episode {ref.index}"
        rows = tables.rows(ref, where)
        n = ref.length
        if opts.action_key not in rows:
            raise DataError(f"{where}: no {opts.action_key!r} column in {ref.data_file}")
        actions = float_frames(_frame_array(rows, opts.action_key, where), where, opts.action_key, n)
        frames_at = call_frames(n, opts.exec_horizon, chunk_len, where)
        timestamps = np.asarray(rows["timestamp"], dtype=np.float64) if "timestamp" in rows else np.arange(n) / fps
        decoded = {}
        for key in cameras:
            path, start, stop = ref.videos[key]
            want = start + timestamps[frames_at]
            images, count = decode_segment(path, start, stop, want, fps, f"{where}: camera {key}")
            if count != n:
                span = "the whole file" if stop == float("inf") else f"[{start:.3f}, {stop:.3f}) s"
                raise DataError(
                    f"{where}: camera {key}: expected {n} video frames (one per parquet row), "
                    f"found {count} in {span} of {path}"
                )
            decoded[key] = images
        stored = _stored_label(rows, opts.success_reward, where)
        label, source = labels.resolve(ref.index, stored, where, _label_hint(rows))
        states = None
        if state_key is not None:
            states = float_frames(_frame_array(rows, state_key, where), where, state_key, n)[frames_at]
        task = "; ".join(ref.tasks) if ref.tasks else _task_of_rows(rows, tasks_by_index) or opts.task
        if not task:
            raise DataError(f"{where}: no task in the metadata; pass --task TEXT")
        yield Episode(
            episode_id=f"ep{ref.index:06d}",
            label=label,
            task=task,
            policy=opts.policy,
            exec_horizon=opts.exec_horizon,
            frames=decoded[cameras[0]],
            chunks=chunks_at(actions, frames_at, chunk_len),
            states=None if states is None else np.ascontiguousarray(states),
            views={view_name(k): decoded[k] for k in cameras[1:]},
            extra={
                "source": "lerobot",
                "codebase_version": version,
                "episode_index": ref.index,
                "frames": n,
                "fps": fps,
                "call_frames": [int(frames_at[0]), int(frames_at[-1])],
                "label_source": source,
            },
        )
    labels.check_all_used(where_root)


def _stored_label(rows: dict[str, Any], success_reward: float, where: str) -> tuple[int, str] | None:
    """The label the rows record (next.success, else next.reward); None if they record none (all null)."""
    if "next.success" in rows:
        ok = success_flag(rows["next.success"], where, "next.success")
        if ok is not None:
            return (0 if ok else 1), "next.success"
    if "next.reward" in rows:
        best = float(finite_rewards(rows["next.reward"], where, "next.reward").max())
        return (0 if best >= success_reward else 1), f"next.reward >= {success_reward:g}"
    return None


def _label_hint(rows: dict[str, Any]) -> str:
    if "next.success" in rows:
        return f"next.success is null in all {len(rows['next.success'])} frame rows and there is no next.reward"
    return f"its frame rows have no next.success or next.reward column (columns: {sorted(rows)})"


def _tasks(value: object, where: str) -> list[str]:
    """An episode's task list from the metadata: a list of strings (a plain string is one task, never split)."""
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    if isinstance(value, (list, tuple)) and all(isinstance(t, str) for t in value):
        return list(value)
    raise DataError(f"{where}: tasks: expected a list of strings, found {type(value).__name__} {value!r}")


def _task_table(root: Path, version: str) -> dict[int, str]:
    if version == "v2.1":
        file = root / "meta/tasks.jsonl"
        if not file.is_file():
            return {}
        out = {}
        for n, line in enumerate(file.read_text().splitlines(), start=1):
            if line.strip():
                try:
                    row = json.loads(line)
                    out[int(row["task_index"])] = str(row["task"])
                except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
                    raise DataError(
                        f"{file}: line {n}: expected {{task_index, task}}, found error {type(err).__name__}: {err}"
                    ) from None
        return out
    file = root / "meta/tasks.parquet"
    if not file.is_file():
        return {}
    require("pyarrow.parquet", "lerobot")  # the extra named if missing
    t = _read_parquet(file)
    cols = t.to_pydict()
    # the task text is a column `task`, or the pandas index lerobot writes (`__index_level_0__`)
    index_cols = [c for c in t.column_names if c != "task_index"]
    if "task_index" not in cols or not index_cols:
        return {}
    return {int(i): str(s) for i, s in zip(cols["task_index"], cols[index_cols[0]])}


def _task_of_rows(rows: dict[str, Any], tasks: dict[int, str]) -> str | None:
    if "task_index" not in rows or not rows["task_index"]:
        return None
    return tasks.get(int(rows["task_index"][0]))


def lerobot_schema(root: str | os.PathLike, opts: LeRobotOptions) -> dict[str, Any]:
    """The index.json schema: names from info.json's features, meaning (mode, units, gripper) from the user."""
    info = _info(Path(root))
    cameras = _choose_cameras(info, opts.cameras, str(root))
    user = dict(opts.schema)
    action = {"names": _feature_names(info["features"].get(opts.action_key)), "mode": "unknown"}
    action.update(user.get("action", {}))
    schema: dict[str, Any] = {
        **user,
        "action": action,
        "camera": cameras[0],
        "views": {view_name(k): k for k in cameras[1:]},
        "source": {
            "format": "lerobot",
            "codebase_version": info["codebase_version"],
            "fps": info["fps"],
            "robot_type": info.get("robot_type"),
        },
    }
    state_key = opts.state_key if opts.state_key and opts.state_key in info["features"] else None
    if state_key is not None:
        state = {"names": _feature_names(info["features"].get(state_key)), "key": state_key}
        state.update(user.get("state", {}))
        schema["state"] = state
    else:
        schema.pop("state", None)
    return schema


def convert_lerobot(
    root: str | os.PathLike,
    out_dir: str | os.PathLike,
    opts: LeRobotOptions,
    *,
    dataset: str | None = None,
    **writer_kwargs: Any,
) -> ShardIndex:
    """Convert a LeRobot v2.1 / v3.0 data set into rollout shards + index.json; DataError on bad input."""
    require("pyarrow", "lerobot")
    require("av", "lerobot")
    name = dataset or Path(root).resolve().name
    schema = lerobot_schema(root, opts)
    return write_rollout_shards(
        iter_lerobot_episodes(root, opts), out_dir, dataset=name, schema=schema, **writer_kwargs
    )
