"""`foresight data convert npz`: import a folder with one .npz file per episode into rollout shards."""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from foresight_pl.data.schema import EPISODE_ID_RE, Episode, ShardIndex
from foresight_pl.data.shards import episode_spec, write_rollout_shards
from foresight_pl.errors import DataError

REQUIRED_KEYS = ("frames", "chunks", "label", "task", "policy")
OPTIONAL_KEYS = ("states", "policy_features", "exec_horizon", "failure_onset", "episode_id")


def _describe(x: np.ndarray) -> str:
    return f"{x.dtype} array of shape {tuple(x.shape)}"


def _string(arr: np.ndarray, where: str, key: str) -> str:
    if arr.ndim == 0 and arr.dtype.kind == "U":
        return str(arr[()])
    if arr.ndim == 0 and arr.dtype.kind == "S":
        return arr[()].decode("utf-8")
    raise DataError(
        f"{where}: key {key!r}: expected a string (e.g. np.savez(..., {key}='...')), found {_describe(arr)}"
    )


def _int(arr: np.ndarray, where: str, key: str) -> int:
    if arr.ndim == 0 and arr.dtype.kind in "iub":
        return int(arr[()])
    raise DataError(f"{where}: key {key!r}: expected an integer scalar, found {_describe(arr)}")


def _floats(arr: np.ndarray, where: str, key: str, shape_text: str, ndim: int) -> np.ndarray:
    # float64 / float16 arrays are converted to float32 (the on-disk dtype); integers are refused, because
    # they usually mean the wrong array was saved under this key
    if arr.dtype.kind != "f" or arr.ndim != ndim:
        raise DataError(f"{where}: key {key!r}: expected a float array {shape_text}, found {_describe(arr)}")
    return arr.astype(np.float32, copy=False)


def read_npz_episode(file: str | os.PathLike, ignore_keys: Sequence[str] = ()) -> Episode:
    """Read and validate one .npz episode; raise DataError naming the file and the key."""
    path = Path(file)
    where = str(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            data: dict[str, np.ndarray] = {}
            for k in npz.files:
                if k in ignore_keys:
                    continue
                try:
                    data[k] = npz[k]
                except ValueError as err:  # object arrays need pickle, which we never enable
                    raise DataError(
                        f"{where}: key {k!r}: not a plain array ({err}); save numbers and str only"
                    ) from None
    except DataError:
        raise
    except Exception as err:  # zipfile/OSError/ValueError on a damaged or non-npz file
        raise DataError(f"{where}: not readable as .npz: {err}") from None
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        raise DataError(f"{where}: missing key(s) {missing} (required: {', '.join(REQUIRED_KEYS)})")
    unknown = sorted(set(data) - set(REQUIRED_KEYS) - set(OPTIONAL_KEYS))
    if unknown:
        raise DataError(
            f"{where}: unknown key(s) {unknown} (known: {', '.join(REQUIRED_KEYS + OPTIONAL_KEYS)}); "
            "rename them or drop them explicitly with --ignore-key"
        )
    frames = data["frames"]
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise DataError(f"{where}: key 'frames': expected uint8 array [T, H, W, 3], found {_describe(frames)}")
    if data["policy"].ndim != 0:
        raise DataError(
            f"{where}: key 'policy': expected the policy name (a string), found {_describe(data['policy'])}; "
            "store policy embeddings [T, Dp] under 'policy_features'"
        )
    chunks = _floats(data["chunks"], where, "chunks", "[T, H, A]", 3)
    episode_id = _string(data["episode_id"], where, "episode_id") if "episode_id" in data else path.stem
    if not EPISODE_ID_RE.match(episode_id):
        source = "key 'episode_id'" if "episode_id" in data else "the file name"
        raise DataError(
            f"{where}: episode id {episode_id!r} from {source}: expected letters, digits, '_' or '-' only "
            "(it becomes a WebDataset key); rename the file or set 'episode_id'"
        )
    label = data["label"]
    if label.ndim != 0 or label.dtype.kind not in "iub" or int(label) not in (0, 1):
        raise DataError(f"{where}: key 'label': expected 0 (success) or 1 (failure), found {label!r}")
    ep = Episode(
        episode_id=episode_id,
        label=int(label),
        task=_string(data["task"], where, "task"),
        policy=_string(data["policy"], where, "policy"),
        # without exec_horizon the whole chunk is taken as executed before the next call
        exec_horizon=_int(data["exec_horizon"], where, "exec_horizon") if "exec_horizon" in data else chunks.shape[1],
        frames=frames,
        chunks=chunks,
        states=_floats(data["states"], where, "states", "[T, S]", 2) if "states" in data else None,
        policy_features=(
            _floats(data["policy_features"], where, "policy_features", "[T, Dp]", 2)
            if "policy_features" in data
            else None
        ),
        failure_onset=_int(data["failure_onset"], where, "failure_onset") if "failure_onset" in data else None,
        extra={"source": path.name},
    )
    try:
        ep.validate()
    except DataError as err:
        raise DataError(f"{where}: {err}") from None
    return ep


def iter_npz_episodes(src: str | os.PathLike, ignore_keys: Sequence[str] = ()) -> Iterator[Episode]:
    """Episodes of every .npz in `src` (sorted by name), checked to agree on dims and image size."""
    root = Path(src)
    if not root.is_dir():
        raise DataError(f"{root}: expected a directory of .npz files (one per episode)")
    files = sorted(root.glob("*.npz"))
    if not files:
        raise DataError(f"{root}: no .npz files found (expected one file per episode)")
    first: tuple[Path, dict[str, Any]] | None = None
    for f in files:
        ep = read_npz_episode(f, ignore_keys)
        spec = episode_spec(ep)
        if first is None:
            first = (f, spec)
        for k, v in first[1].items():
            if spec[k] != v:
                raise DataError(f"{f}: {k}: expected {v} (as in {first[0].name}), found {spec[k]}")
        yield ep


def convert_npz(
    src: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    dataset: str | None = None,
    ignore_keys: Sequence[str] = (),
    progress: bool = False,
    **writer_kwargs: Any,
) -> ShardIndex:
    """Convert a folder of .npz episodes into rollout shards + index.json (a tqdm bar if `progress`);
    raise DataError on bad input."""
    # deferred: tqdm on first use; importing this module stays light (torch-free)
    from tqdm import tqdm

    name = dataset or Path(src).resolve().name
    total = len(list(Path(src).glob("*.npz"))) if Path(src).is_dir() else None
    episodes = tqdm(
        iter_npz_episodes(src, ignore_keys), total=total, desc="convert", unit="episode", disable=not progress,
        leave=False,
    )  # fmt: skip
    return write_rollout_shards(episodes, out_dir, dataset=name, **writer_kwargs)
