"""Tiny LeRobot v2.1 / v3.0 data sets and robomimic / LIBERO HDF5 files, written from known arrays.

Used by the converter tests, `benchmarks/data_convert.py` and the docs' examples; the layouts follow
`shared/specs/ecosystem.md` §5. Every writer returns the source arrays so a round trip can be compared.

    python -m foresight_pl.testing.robot_formats lerobot-v2.1|lerobot-v3.0|robomimic|libero OUT
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]


@dataclass
class SourceEpisode:
    """What a writer stored for one episode (frames per camera, per-frame actions and states, label)."""

    index: int
    frames: dict[str, np.ndarray]  # camera key -> uint8 (N, H, W, 3), upright
    actions: np.ndarray  # float32 (N, A)
    states: np.ndarray  # float32 (N, S)
    success: bool
    task: str


def smooth_frames(n: int, h: int, w: int, seed: int) -> np.ndarray:
    """Camera-like frames (smooth colour gradients and a soft moving blob), uint8 (n, h, w, 3).

    Smooth content keeps h264's 4:2:0 chroma loss small, as on real camera images; sharp synthetic edges
    would mostly measure chroma subsampling.
    """
    rng = np.random.default_rng(seed)
    yy, xx = np.meshgrid(np.linspace(0, 1, h), np.linspace(0, 1, w), indexing="ij")
    base = np.stack([0.3 + 0.4 * xx, 0.3 + 0.4 * yy, 0.5 + 0.2 * (xx - yy)], -1)
    out = np.empty((n, h, w, 3), np.uint8)
    # the blob circles the centre in 9-13 frames, so neighbouring frames always differ (alignment tests)
    phase, omega = rng.uniform(0, 2 * np.pi), 2 * np.pi / rng.uniform(9, 13)
    for t in range(n):
        cy, cx = 0.5 + 0.25 * np.sin(omega * t + phase), 0.5 + 0.25 * np.cos(omega * t + phase)
        blob = np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / 0.01)[..., None] * np.array([0.5, -0.3, -0.3])
        out[t] = np.clip((base + blob) * 255, 0, 255).astype(np.uint8)
    return out


def _episode(i: int, n: int, cams: list[str], size: tuple[int, int], action_dim: int, state_dim: int) -> SourceEpisode:
    rng = np.random.default_rng(100 + i)
    frames = {c: smooth_frames(n, *size, seed=1000 * i + k) for k, c in enumerate(cams)}
    actions = rng.normal(size=(n, action_dim)).astype(np.float32)
    states = np.cumsum(rng.normal(size=(n, state_dim)), 0).astype(np.float32)
    return SourceEpisode(i, frames, actions, states, success=(i % 2 == 0), task=f"task-{i % 2}")


def encode_mp4(path: Path, frames: np.ndarray, fps: int) -> None:
    """Write uint8 (N, H, W, 3) frames as an h264 mp4 (yuv420p, crf 12, key frame every 8 frames)."""
    # deferred: the optional extra foresight-pl[lerobot]
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height = frames.shape[2], frames.shape[1]
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "12", "g": "8"}
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _features(cams: list[str], size: tuple[int, int], action_dim: int, state_dim: int, fps: int, label: str) -> dict:
    feats = {
        "action": {"dtype": "float32", "shape": [action_dim], "names": ACTION_NAMES[:action_dim]},
        "observation.state": {"dtype": "float32", "shape": [state_dim], "names": [f"q{j}" for j in range(state_dim)]},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    if label == "success":
        feats["next.success"] = {"dtype": "bool", "shape": [1], "names": None}
    elif label == "reward":
        feats["next.reward"] = {"dtype": "float32", "shape": [1], "names": None}
    for c in cams:
        feats[c] = {
            "dtype": "video",
            "shape": [size[0], size[1], 3],
            "names": ["height", "width", "channels"],
            "info": {"video.fps": fps, "video.codec": "h264", "video.pix_fmt": "yuv420p"},
        }
    return feats


def _rows(ep: SourceEpisode, fps: int, start_index: int, label: str) -> dict[str, list]:
    n = len(ep.actions)
    rows: dict[str, list] = {
        "action": [list(map(float, a)) for a in ep.actions],
        "observation.state": [list(map(float, s)) for s in ep.states],
        "timestamp": [t / fps for t in range(n)],
        "frame_index": list(range(n)),
        "episode_index": [ep.index] * n,
        "index": list(range(start_index, start_index + n)),
        "task_index": [ep.index % 2] * n,
    }
    if label == "success":
        rows["next.success"] = [bool(ep.success and t == n - 1) for t in range(n)]
    elif label == "reward":
        rows["next.reward"] = [float(ep.success and t == n - 1) for t in range(n)]
    return rows


def _write_parquet(path: Path, rows: dict[str, list]) -> None:
    # deferred: the optional extra foresight-pl[lerobot]
    import pyarrow as pa
    import pyarrow.parquet as pq

    types = {"action": pa.list_(pa.float32()), "observation.state": pa.list_(pa.float32()), "timestamp": pa.float32()}
    arrays = {k: pa.array(v, type=types.get(k)) for k, v in rows.items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(arrays), path)


def write_lerobot(
    root: str | Path,
    version: str = "v2.1",
    lengths: tuple[int, ...] = (20, 17, 24),
    cameras: tuple[str, ...] = ("observation.images.top", "observation.images.wrist"),
    size: tuple[int, int] = (48, 64),
    fps: int = 10,
    action_dim: int = 7,
    state_dim: int = 5,
    label: str = "success",
) -> list[SourceEpisode]:
    """Write a LeRobot data set (v2.1 or v3.0 layout) with the given episode lengths; returns the sources.

    `label`: "success" (next.success column), "reward" (next.reward) or "none" (no label column).
    v3.0 puts the first two episodes in file-000 and the rest in file-001 (data and videos), so both the
    file indices and the timestamp offsets inside a concatenated mp4 are exercised.
    """
    root = Path(root)
    cams = list(cameras)
    eps = [_episode(i, n, cams, size, action_dim, state_dim) for i, n in enumerate(lengths)]
    info = {
        "codebase_version": version,
        "robot_type": "test_arm",
        "fps": fps,
        "total_episodes": len(eps),
        "total_frames": int(sum(lengths)),
        "chunks_size": 1000,
        "features": _features(cams, size, action_dim, state_dim, fps, label),
    }
    (root / "meta").mkdir(parents=True, exist_ok=True)
    if version == "v2.1":
        info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
        info["video_path"] = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
        start = 0
        for ep in eps:
            _write_parquet(root / f"data/chunk-000/episode_{ep.index:06d}.parquet", _rows(ep, fps, start, label))
            start += len(ep.actions)
            for c in cams:
                encode_mp4(root / f"videos/chunk-000/{c}/episode_{ep.index:06d}.mp4", ep.frames[c], fps)
        lines = [json.dumps({"episode_index": ep.index, "tasks": [ep.task], "length": len(ep.actions)}) for ep in eps]
        (root / "meta/episodes.jsonl").write_text("\n".join(lines) + "\n")
        tasks = [json.dumps({"task_index": k, "task": f"task-{k}"}) for k in range(2)]
        (root / "meta/tasks.jsonl").write_text("\n".join(tasks) + "\n")
    elif version == "v3.0":
        _write_v30(root, eps, cams, fps, label, info)
    else:
        raise ValueError(f"version: expected v2.1 or v3.0, found {version!r}")
    (root / "meta/info.json").write_text(json.dumps(info, indent=1))
    return eps


def _write_v30(root: Path, eps: list[SourceEpisode], cams: list[str], fps: int, label: str, info: dict) -> None:
    info["data_path"] = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    info["video_path"] = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    groups = [eps[:2], eps[2:]] if len(eps) > 2 else [eps]
    rows_meta: dict[str, list] = {
        k: []
        for k in (
            "episode_index",
            "length",
            "tasks",
            "data/chunk_index",
            "data/file_index",
            "dataset_from_index",
            "dataset_to_index",
        )
    }
    for c in cams:
        for k in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"):
            rows_meta[f"videos/{c}/{k}"] = []
    start = 0
    for file_index, group in enumerate(groups):
        table: dict[str, list] = {}
        offset = 0  # frames of this file before the episode (video time offset)
        for ep in group:
            n = len(ep.actions)
            for k, v in _rows(ep, fps, start, label).items():
                table.setdefault(k, []).extend(v)
            for k, v in (
                ("episode_index", ep.index),
                ("length", n),
                ("tasks", [ep.task]),
                ("data/chunk_index", 0),
                ("data/file_index", file_index),
                ("dataset_from_index", start),
                ("dataset_to_index", start + n),
            ):
                rows_meta[k].append(v)
            for c in cams:
                rows_meta[f"videos/{c}/chunk_index"].append(0)
                rows_meta[f"videos/{c}/file_index"].append(file_index)
                rows_meta[f"videos/{c}/from_timestamp"].append(offset / fps)
                rows_meta[f"videos/{c}/to_timestamp"].append((offset + n) / fps)
            offset += n
            start += n
        _write_parquet(root / f"data/chunk-000/file-{file_index:03d}.parquet", table)
        for c in cams:
            frames = np.concatenate([ep.frames[c] for ep in group])
            encode_mp4(root / f"videos/{c}/chunk-000/file-{file_index:03d}.mp4", frames, fps)
    _write_parquet(root / "meta/episodes/chunk-000/file-000.parquet", rows_meta)
    _write_parquet(root / "meta/tasks.parquet", {"task_index": [0, 1], "task": ["task-0", "task-1"]})


def write_hdf5(
    file: str | Path,
    style: str = "robomimic",
    lengths: tuple[int, ...] = (12, 15, 9, 11, 10, 13, 12, 14, 9, 10, 16),
    size: tuple[int, int] = (32, 32),
    label: str = "rewards",
) -> list[SourceEpisode]:
    """Write a robomimic- or LIBERO-style HDF5 file (demo_0 .. demo_{n-1}); returns the sources (upright).

    LIBERO style stores images upside down (rotated 180°, as robosuite renders them), `agentview_rgb` /
    `eye_in_hand_rgb` names, `joint_states` + `gripper_states` and a `problem_info` task; robomimic style uses
    `agentview_image` / `robot0_eye_in_hand_image` and `robot0_eef_pos`. `label`: "rewards" (sparse reward 1
    and done 1 at the end of successes), "dones" (only the done flag), "success" (a per-demo attribute, no
    rewards or dones) or "none".
    """
    # deferred: the optional extra foresight-pl[hdf5]
    import h5py

    libero = style == "libero"
    cams = ["agentview_rgb", "eye_in_hand_rgb"] if libero else ["agentview_image", "robot0_eye_in_hand_image"]
    eps = [_episode(i, n, cams, size, 7, 9 if libero else 3) for i, n in enumerate(lengths)]
    file = Path(file)
    file.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(file, "w") as f:
        data = f.create_group("data")
        data.attrs["total"] = int(sum(lengths))
        data.attrs["env_args"] = json.dumps({"env_name": "LIBERO_test" if libero else "Lift", "type": 1})
        if libero:
            data.attrs["problem_info"] = json.dumps({"language_instruction": "put the bowl on the plate"})
        for ep in eps:
            n = len(ep.actions)
            g = data.create_group(f"demo_{ep.index}")
            g.attrs["num_samples"] = n
            g.create_dataset("actions", data=ep.actions.astype(np.float64))
            end = np.zeros(n)
            end[-1] = float(ep.success)
            if label == "rewards":
                g.create_dataset("rewards", data=end)
            if label in ("rewards", "dones"):
                g.create_dataset("dones", data=end.astype(np.int64))
            if label == "success":
                g.attrs["success"] = bool(ep.success)
            obs = g.create_group("obs")
            for c in cams:
                obs.create_dataset(c, data=ep.frames[c][:, ::-1, ::-1] if libero else ep.frames[c])
            if libero:
                obs.create_dataset("joint_states", data=ep.states[:, :7].astype(np.float64))
                obs.create_dataset("gripper_states", data=ep.states[:, 7:].astype(np.float64))
            else:
                obs.create_dataset("robot0_eef_pos", data=ep.states.astype(np.float64))
            g.create_dataset("states", data=np.zeros((n, 4)))
    return eps


def main(argv: list[str] | None = None) -> int:
    """`python -m foresight_pl.testing.robot_formats KIND OUT`: write one tiny data set."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2 or args[0] not in ("lerobot-v2.1", "lerobot-v3.0", "robomimic", "libero"):
        print(__doc__.strip().splitlines()[-1].strip(), file=sys.stderr)
        return 2
    kind, out = args
    if kind.startswith("lerobot"):
        write_lerobot(out, version=kind.split("-")[1], lengths=(20, 17, 24, 19, 22, 18, 21, 23))
    else:
        write_hdf5(out, style=kind, label="rewards" if kind == "robomimic" else "dones")
    print(f"wrote {kind} test data to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
