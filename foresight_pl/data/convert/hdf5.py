"""`foresight data convert hdf5 FILE OUT`: robomimic / LIBERO HDF5 demos into rollout shards (extra `[hdf5]`).

Layout (`shared/specs/ecosystem.md` §5.4): `data/demo_N/{actions (N, A), rewards (N,), dones (N,),
obs/<camera> (N, H, W, 3) uint8, obs/<state keys>}`; demos are taken in natural order (demo_2 before
demo_10). LIBERO / robosuite render upside down, so `flip=True` rotates every image 180°.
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
    natural_key,
    progress,
    require,
    success_flag,
    view_name,
)
from foresight_pl.data.images import encode_png
from foresight_pl.data.schema import Episode, ShardIndex
from foresight_pl.data.shards import write_rollout_shards
from foresight_pl.errors import DataError

# Default camera when none is chosen: LIBERO's, then robomimic's name of the third-person view.
DEFAULT_CAMERAS = ("agentview_rgb", "agentview_image")


@dataclass
class HDF5Options:
    """How HDF5 demos become rollouts (the CLI flags of `convert hdf5`)."""

    exec_horizon: int  # H': recorded steps per policy call
    chunk_len: int | None = None  # Hc >= H' (default H')
    cameras: Sequence[str] = ()  # obs keys; the first is frame.*, the rest views (default: agentview)
    state_keys: Sequence[str] = ()  # obs keys concatenated into the state (none: no states)
    flip: bool = False  # rotate images 180° (LIBERO / robosuite store them upside down)
    labels: str | None = None  # label map file (JSON / CSV demo -> label)
    default_label: int | None = None
    success_reward: float = 1.0  # rewards >= this at any step = success
    use_dones: bool = True  # robomimic writes done = 1 at the step the task succeeds
    policy: str = "recorded"
    task: str | None = None
    schema: dict[str, Any] = field(default_factory=dict)
    progress: bool = True


def _open(path: Path) -> Any:
    h5py = require("h5py", "hdf5")
    if not path.is_file():
        raise DataError(f"{path}: no such HDF5 file")
    try:
        return h5py.File(path, "r")
    except OSError as err:
        raise DataError(f"{path}: not readable as HDF5: {err}") from None


def demo_names(f: Any, where: str) -> list[str]:
    """Demo group names under data/, in natural order (demo_2 before demo_10)."""
    if "data" not in f:
        raise DataError(f"{where}: no 'data' group (expected robomimic / LIBERO data/demo_N groups)")
    names = [k for k in f["data"] if k.startswith("demo")]
    if not names:
        raise DataError(f"{where}: data/ holds no demo_N groups (found {sorted(f['data'])[:5]})")
    return sorted(names, key=natural_key)


def _first_demo(f: Any, where: str) -> Any:
    """The first demo group (natural order), checked to hold 'actions' and 'obs' (DataError otherwise)."""
    name = demo_names(f, where)[0]
    demo = f["data"][name]
    if not hasattr(demo, "keys") or "actions" not in demo or "obs" not in demo:
        found = sorted(demo) if hasattr(demo, "keys") else type(demo).__name__
        raise DataError(f"{where}: data/{name}: expected 'actions' and 'obs' (found {found})")
    return demo


def _image_keys(obs: Any) -> list[str]:
    return [k for k in obs if obs[k].ndim == 4 and obs[k].shape[-1] == 3]


def _choose_cameras(obs: Any, cameras: Sequence[str], where: str) -> list[str]:
    images = _image_keys(obs)
    if not cameras:
        chosen = [c for c in DEFAULT_CAMERAS if c in images][:1] or (images if len(images) == 1 else [])
        if not chosen:
            raise DataError(f"{where}: expected --camera KEY to choose among the image observations {images or 'none'}")
        return chosen
    for c in cameras:
        if c not in images:
            raise DataError(f"{where}: camera {c!r}: expected one of the image observations {images or 'none'}")
    return list(cameras)


def _task(f: Any, default: str | None) -> str | None:
    attrs = f["data"].attrs
    for key, field_name in (("problem_info", "language_instruction"), ("env_args", "env_name")):
        if key in attrs:
            try:
                value = json.loads(attrs[key]).get(field_name)
            except (TypeError, ValueError, AttributeError):
                value = None
            if value:
                return str(value)
    return default


def _flags(value: Any) -> list[Any]:
    """The values of an HDF5 success attribute / dataset as Python objects (bytes decoded to str)."""
    out = np.asarray(value).ravel().tolist()
    return [v.decode(errors="replace") if isinstance(v, bytes) else v for v in out]


def _stored_label(demo: Any, opts: HDF5Options, where: str = "demo") -> tuple[int, str] | None:
    """The success the file records: a `success` attribute / dataset, then rewards, then dones.

    robomimic / LIBERO give a sparse reward of 1 and done = 1 at the step the task succeeds, so a demo whose
    rewards never reach `success_reward` (or, without rewards, that is never done) is a failure.
    """
    for kind, holder in (("attribute", demo.attrs), ("dataset", demo)):
        if "success" in holder:
            ok = success_flag(_flags(holder["success"]), where, f"success {kind}")
            if ok is None:
                raise DataError(f"{where}: success {kind}: holds no value")
            return (0 if ok else 1), f"success {kind}"
    if "rewards" in demo and np.asarray(demo["rewards"]).size:
        ok = float(finite_rewards(np.asarray(demo["rewards"]), where, "rewards").max()) >= opts.success_reward
        return (0 if ok else 1), f"rewards >= {opts.success_reward:g}"
    if opts.use_dones and "dones" in demo and np.asarray(demo["dones"]).size:
        return (0 if np.asarray(demo["dones"]).any() else 1), "dones"
    return None


def iter_hdf5_episodes(file: str | os.PathLike, opts: HDF5Options) -> Iterator[Episode]:
    """Episodes of a robomimic / LIBERO HDF5 file, demos in natural order; DataError on bad input."""
    path = Path(file)
    where_file = str(path)
    labels = LabelResolver(load_label_map(opts.labels), opts.default_label)
    chunk_len = opts.chunk_len or opts.exec_horizon
    with _open(path) as f:
        names = demo_names(f, where_file)
        task = _task(f, opts.task)
        if not task:
            raise DataError(f"{where_file}: no task (data attrs problem_info / env_args); pass --task TEXT")
        cameras: list[str] | None = None
        for name in progress(names, len(names), f"hdf5 {path.name}", opts.progress):
            demo = f["data"][name]
            where = f"{where_file}: data/{name}"
            if "actions" not in demo or "obs" not in demo:
                raise DataError(f"{where}: expected 'actions' and 'obs' (found {sorted(demo)})")
            obs = demo["obs"]
            if cameras is None:
                cameras = _choose_cameras(obs, opts.cameras, where)
            actions = float_frames(np.asarray(demo["actions"]), where, "actions", len(demo["actions"]))
            n = len(actions)
            frames_at = call_frames(n, opts.exec_horizon, chunk_len, where)
            images = {}
            for cam in cameras:
                if cam not in obs:
                    raise DataError(f"{where}: no obs/{cam} (image observations: {_image_keys(obs)})")
                arr = obs[cam]
                if arr.dtype != np.uint8 or arr.ndim != 4 or arr.shape[-1] != 3 or arr.shape[0] != n:
                    raise DataError(
                        f"{where}: obs/{cam}: expected uint8 [N={n}, H, W, 3] (one image per action), "
                        f"found {arr.dtype} {tuple(arr.shape)}"
                    )
                img = arr[frames_at]  # h5py fancy indexing reads only the call frames
                images[cam] = np.ascontiguousarray(img[:, ::-1, ::-1] if opts.flip else img)
            states = None
            if opts.state_keys:
                parts = []
                for k in opts.state_keys:
                    if k not in obs:
                        raise DataError(f"{where}: no obs/{k} for the state (obs keys: {sorted(obs)})")
                    parts.append(float_frames(np.asarray(obs[k]), where, f"obs/{k}", n))
                states = np.ascontiguousarray(np.concatenate(parts, axis=1)[frames_at])
            hint = "the demo has no success flag, rewards or dones"
            label, source = labels.resolve(name, _stored_label(demo, opts, where), where, hint)
            yield Episode(
                episode_id=name,
                label=label,
                task=task,
                policy=opts.policy,
                exec_horizon=opts.exec_horizon,
                frames=images[cameras[0]],
                chunks=chunks_at(actions, frames_at, chunk_len),
                states=states,
                views={view_name(c): images[c] for c in cameras[1:]},
                extra={
                    "source": "hdf5",
                    "file": path.name,
                    "demo": name,
                    "frames": n,
                    "flipped": opts.flip,
                    "label_source": source,
                },
            )
    labels.check_all_used(where_file)


def hdf5_schema(file: str | os.PathLike, opts: HDF5Options) -> dict[str, Any]:
    """The index.json schema: cameras, state keys and the user's action meaning (HDF5 stores no names)."""
    path = Path(file)
    with _open(path) as f:
        first = _first_demo(f, str(path))
        cameras = _choose_cameras(first["obs"], opts.cameras, str(path))
        env_args = f["data"].attrs.get("env_args")
    user = dict(opts.schema)
    schema: dict[str, Any] = {
        **user,
        "action": {"mode": "unknown", **user.get("action", {})},
        "camera": cameras[0],
        "views": {view_name(c): c for c in cameras[1:]},
        "source": {
            "format": "hdf5",
            "file": path.name,
            "flipped": opts.flip,
            "env_args": str(env_args) if env_args is not None else None,
        },
    }
    if opts.state_keys:
        schema["state"] = {"keys": list(opts.state_keys), **user.get("state", {})}
    else:
        schema.pop("state", None)
    return schema


def write_preview(file: str | os.PathLike, out_png: str | os.PathLike, opts: HDF5Options) -> Path:
    """PNG of the first frame of the first demo as it would be converted (to check `flip` by eye)."""
    path = Path(file)
    with _open(path) as f:
        demo = _first_demo(f, str(path))
        cam = _choose_cameras(demo["obs"], opts.cameras, str(path))[0]
        img = np.asarray(demo["obs"][cam][0])
    img = np.ascontiguousarray(img[::-1, ::-1] if opts.flip else img)
    out = Path(out_png)
    out.write_bytes(encode_png(img))
    return out


def convert_hdf5(
    file: str | os.PathLike,
    out_dir: str | os.PathLike,
    opts: HDF5Options,
    *,
    dataset: str | None = None,
    **writer_kwargs: Any,
) -> ShardIndex:
    """Convert a robomimic / LIBERO HDF5 file into rollout shards + index.json; DataError on bad input."""
    require("h5py", "hdf5")
    name = dataset or Path(file).stem
    schema = hdf5_schema(file, opts)
    episodes = iter_hdf5_episodes(file, opts)
    return write_rollout_shards(episodes, out_dir, dataset=name, schema=schema, **writer_kwargs)
