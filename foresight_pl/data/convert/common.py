"""What the LeRobot and HDF5 converters share: optional imports, policy calls from frames, labels, progress."""

from __future__ import annotations

import csv
import importlib
import json
import os
import re
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from foresight_pl.errors import DataError

LABEL_WORDS = {"0": 0, "1": 1, "success": 0, "failure": 1, "ok": 0, "fail": 1, "true": 0, "false": 1}


def require(module: str, extra: str) -> Any:
    """Import an optional dependency or raise DataError naming the pip extra that provides it."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise DataError(
            f"this converter needs the Python package {module!r} ({err}); install it with "
            f"pip install 'foresight-pl[{extra}]'"
        ) from None


def call_frames(num_frames: int, exec_horizon: int, chunk_len: int, where: str) -> np.ndarray:
    """Frame index of each policy call: 0, H', 2H', ... while a whole chunk of Hc actions fits, (T,) int64.

    A recorded episode stores one executed action per frame; call t is taken at frame t·H' and its chunk is
    the Hc actions executed from there on, so the last call is the last one with Hc recorded actions ahead.
    """
    if exec_horizon < 1 or chunk_len < exec_horizon:
        raise DataError(f"{where}: expected 1 <= exec_horizon <= chunk_len, found {exec_horizon} and {chunk_len}")
    if num_frames < chunk_len:
        raise DataError(
            f"{where}: expected at least chunk_len={chunk_len} frames for one policy call, found {num_frames}"
        )
    return np.arange(0, num_frames - chunk_len + 1, exec_horizon, dtype=np.int64)


def chunks_at(actions: np.ndarray, frames: np.ndarray, chunk_len: int) -> np.ndarray:
    """Action chunk of each call: actions (N, A) at call frames (T,) -> float32 (T, Hc, A)."""
    idx = frames[:, None] + np.arange(chunk_len)[None, :]
    return np.ascontiguousarray(actions[idx], dtype=np.float32)


def float_frames(x: np.ndarray, where: str, name: str, num_frames: int) -> np.ndarray:
    """A per-frame float feature as float32 (N, D) (a (N,) vector becomes (N, 1)); DataError if not numeric."""
    arr = np.asarray(x)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.dtype.kind not in "fiu" or arr.shape[0] != num_frames:
        raise DataError(
            f"{where}: {name}: expected a numeric array [N={num_frames}, D], found {arr.dtype} {tuple(arr.shape)}"
        )
    return arr.astype(np.float32, copy=False)


def parse_label(value: object, where: str) -> int:
    """A label from a user map: 0/1, true/false (true = success) or success/failure words -> 0 or 1."""
    if isinstance(value, bool):
        return 0 if value else 1
    if isinstance(value, int) and value in (0, 1):
        return value
    text = str(value).strip().lower()
    if text in LABEL_WORDS:
        return LABEL_WORDS[text]
    raise DataError(f"{where}: expected a label 0 (success), 1 (failure), 'success' or 'failure', found {value!r}")


def success_flag(values: Iterable[object], where: str, key: str) -> bool | None:
    """Whether any recorded success flag is true; None when every value is null (nothing recorded).

    Only booleans and the integers 0/1 count as flags: a string ("False") or any other value is a DataError
    naming `where` and `key` (bool("False") is True, so reading it would make every episode a success)."""
    seen: list[bool] = []
    for v in values:
        if v is None:
            continue
        if isinstance(v, (bool, np.bool_)) or (isinstance(v, (int, np.integer)) and int(v) in (0, 1)):
            seen.append(bool(v))
            continue
        raise DataError(f"{where}: {key}: expected booleans (or 0/1), found {type(v).__name__} {v!r}")
    return any(seen) if seen else None


def finite_rewards(values: object, where: str, key: str) -> np.ndarray:
    """Rewards as float64 (N,); DataError naming `where`/`key` on a null, NaN, ±inf or non-numeric value."""
    raw = np.asarray(values, dtype=object).ravel()
    if any(v is None for v in raw):
        raise DataError(
            f"{where}: {key}: expected a number at every frame, found null at frame {list(raw).index(None)}"
        )
    try:
        arr = np.asarray(raw.tolist(), dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(f"{where}: {key}: expected numbers, found {raw[:3].tolist()}") from None
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise DataError(
            f"{where}: {key}: expected finite rewards, found {arr[bad[0]]} at frame {int(bad[0])} "
            f"({bad.size} non-finite); a NaN reward cannot tell success from failure"
        )
    return arr


def load_label_map(path: str | os.PathLike | None) -> dict[str, int] | None:
    """Episode -> label (1 = failure) from a JSON object or a two-column CSV (`episode,label` header)."""
    if path is None:
        return None
    file = Path(path)
    if not file.is_file():
        raise DataError(f"{file}: label map not found (expected a JSON object or a CSV episode,label)")
    text = file.read_text()
    if file.suffix.lower() == ".json":
        try:
            raw = json.loads(text)
        except json.JSONDecodeError as err:
            raise DataError(f"{file}: not valid JSON: {err}") from None
        if not isinstance(raw, dict):
            raise DataError(f"{file}: expected a JSON object episode -> label, found {type(raw).__name__}")
        return {str(k): parse_label(v, f"{file}: episode {k}") for k, v in raw.items()}
    rows = list(csv.reader(text.splitlines()))
    if not rows or [c.strip().lower() for c in rows[0][:2]] != ["episode", "label"]:
        raise DataError(
            f"{file}: expected a CSV whose header is 'episode,label', found {rows[0] if rows else 'nothing'}"
        )
    out: dict[str, int] = {}
    for n, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        if len(row) != 2:
            raise DataError(f"{file}: line {n}: expected 2 columns (episode,label), found {len(row)}")
        if row[0].strip() in out:
            raise DataError(f"{file}: line {n}: episode {row[0].strip()!r} appears twice")
        out[row[0].strip()] = parse_label(row[1], f"{file}: line {n}")
    return out


def map_key_forms(key: str | int) -> list[str]:
    """The spellings a label map may use for one episode: '7', 'ep000007', 'demo_7', 'episode_000007'."""
    if isinstance(key, int):
        return [str(key), f"ep{key:06d}", f"episode_{key:06d}"]
    return [key]


class LabelResolver:
    """Per-episode label: the user map first, then the source's own flags, then the default; never guessed."""

    def __init__(self, label_map: dict[str, int] | None, default_label: int | None):
        self.label_map = label_map
        self.default_label = default_label
        self.used: set[str] = set()

    def resolve(self, key: str | int, stored: tuple[int, str] | None, where: str, hint: str) -> tuple[int, str]:
        """(label, source) of one episode; `stored` is the source's (label, how) or None; DataError if none."""
        if self.label_map is not None:
            for k in map_key_forms(key):
                if k in self.label_map:
                    self.used.add(k)
                    return self.label_map[k], "label map"
        if stored is not None:
            return stored
        if self.default_label is not None:
            return self.default_label, "default"
        raise DataError(
            f"{where}: no label: {hint}, and the label map does not name this episode; "
            "pass --labels FILE (JSON or CSV episode,label) or --default-label success|failure"
        )

    def check_all_used(self, where: str) -> None:
        """A label map entry that matches no episode is a typo or the wrong file: DataError."""
        if self.label_map is None:
            return
        unused = sorted(set(self.label_map) - self.used)
        if unused:
            raise DataError(
                f"{where}: the label map names {len(unused)} episode(s) not in the data set: {unused[:5]}"
                f"{' ...' if len(unused) > 5 else ''}"
            )


def view_name(key: str) -> str:
    """Member-safe name of an extra camera: 'observation.images.wrist' -> 'wrist', other characters -> '_'."""
    name = key.removeprefix("observation.images.").removeprefix("observation.image.")
    return re.sub(r"[^A-Za-z0-9_\-]", "_", name).strip("_") or "view"


def natural_key(name: str) -> tuple[Any, ...]:
    """Sort key that orders 'demo_2' before 'demo_10' (digit runs compared as numbers)."""
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name))


def progress(items: Iterable[Any], total: int | None, desc: str, enabled: bool = True) -> Iterator[Any]:
    """A tqdm progress bar (episodes) on stderr over `items`."""
    # deferred: tqdm on first use; importing this module stays light (torch-free)
    from tqdm.auto import tqdm

    yield from tqdm(items, total=total, desc=desc, unit="ep", disable=not enabled, dynamic_ncols=True)
