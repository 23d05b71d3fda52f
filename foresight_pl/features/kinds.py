"""The feature kinds: one table that extraction, the shards, the detectors' data module, evaluation, the report,
the monitor and the benchmarks all read.

Each kind says where its values come from, how wide it is given the extraction options, and (for the frame
kinds) how to compute it from a call's frame; every kind is stored as float16 in the feature shards.

| kind | source | width | computed by |
|---|---|---|---|
| ``hidden`` | backbone | the backbone's pooled latent width | ``backbone.pool(encode(frame))`` (z_h) |
| ``predicted`` | backbone | the backbone's pooled latent width | ``backbone.pool(predict(...))`` (z_p) |
| ``policy`` | rollouts | the rollouts' policy embedding width | the policy (copied from the rollouts; not online) |
| ``pixels`` | frame | 3 · pixel_size² | :func:`foresight_pl.features.pixels.pool_frames` |
| ``edges`` | frame | 6 · edge_grid² | :func:`foresight_pl.features.edges.pool_edges` |

A detector input is one kind, or several joined by "+" and concatenated per call: "hidden+pixels" feeds the
detector [z_h(t), pooled pixels(t)] at every call, the world model's latent beside a cheap direct view of the
frame (docs/results.md#frame-kinds-pixels-and-edges: with a few hundred rollouts this reached BalAcc ≥ 0.85 on
every sim task where z_h alone did not). Every part must be stored for every episode; nothing is padded or
dropped to make lengths agree.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from foresight_pl.errors import ConfigError, DataError
from foresight_pl.features.edges import TENSOR_ENTRIES, pool_edges
from foresight_pl.features.pixels import pool_frames

#: Every kind is stored as float16 (halving the size; detector inputs are far coarser than that).
STORAGE_DTYPE = np.float16
FLOAT16_MAX = float(np.finfo(STORAGE_DTYPE).max)


@dataclass(frozen=True)
class FeatureKind:
    """One feature kind: where its values come from, its width, and how a frame kind is computed."""

    name: str
    source: Literal["backbone", "rollouts", "frame"]
    #: Key of its array in a feature record (the policy embedding is not `policy`, which names the policy).
    record_key: str
    #: Frame kinds: the extraction / monitor option that sets the grid, its values per grid cell, and the
    #: pooling (T, H, W, 3) uint8 torch tensor, grid -> (T, cell_width · grid²) float32 tensor on its device.
    grid_option: str | None = None
    cell_width: int | None = None
    pool: Callable[[Any, int], Any] | None = None

    @property
    def online(self) -> bool:
        """Whether the online monitor computes it itself (policy embeddings come from the policy)."""
        return self.source != "rollouts"

    def width(self, *, latent_dim: int | None = None, grid: int | None = None, policy_dim: int | None = None) -> int:
        """Values per call: latent_dim (backbone kinds), cell_width · grid² (frame kinds) or policy_dim."""
        value = {"backbone": latent_dim, "rollouts": policy_dim}.get(self.source)
        if self.source == "frame":
            value = None if grid is None else self.cell_width * int(grid) ** 2
        if value is None:
            need = {"backbone": "latent_dim", "rollouts": "policy_dim", "frame": self.grid_option}[self.source]
            raise ConfigError(f"feature kind {self.name!r}: its width needs {need}, found none")
        return int(value)

    def grid_for_width(self, width: int, where: str) -> int:
        """The grid side of a frame kind from its width (cell_width · grid²); ConfigError naming `where` if none."""
        size = math.isqrt(max(int(width), 0) // self.cell_width)
        if width <= 0 or self.cell_width * size * size != width:
            raise ConfigError(
                f"{where} {width} values are left, not {self.cell_width} · grid² for {self.name}; "
                f"pass the extraction's {self.grid_option}"
            )
        return size


#: The table, in the order kinds are listed in indexes and reports.
FEATURE_KINDS: dict[str, FeatureKind] = {
    k.name: k
    for k in (
        FeatureKind("hidden", "backbone", "hidden"),
        FeatureKind("predicted", "backbone", "predicted"),
        FeatureKind("policy", "rollouts", "policy_features"),
        FeatureKind("pixels", "frame", "pixels", grid_option="pixel_size", cell_width=3, pool=pool_frames),  # RGB
        FeatureKind("edges", "frame", "edges", "edge_grid", cell_width=len(TENSOR_ENTRIES), pool=pool_edges),
    )
}
KINDS: tuple[str, ...] = tuple(FEATURE_KINDS)
#: The kinds the online monitor computes from the frame, the chunk and the backbone.
ONLINE_KINDS: tuple[str, ...] = tuple(k for k, v in FEATURE_KINDS.items() if v.online)
#: The kinds computed from a call's frame alone.
FRAME_KINDS: tuple[str, ...] = tuple(k for k, v in FEATURE_KINDS.items() if v.source == "frame")
RECORD_KEYS: dict[str, str] = {k: v.record_key for k, v in FEATURE_KINDS.items()}


def frame_kind_arrays(frames: Any, grids: Mapping[str, int | None], gray: bool = False) -> dict[str, np.ndarray]:
    """The frame kinds of one episode whose grid is set: (T, H, W, 3) uint8, {kind: grid} -> {kind: (T, width)}.

    gray: pool ``pixels`` to one luma channel instead of RGB (width pixel_size²).
    """
    # torch on first use: the table, and the shard reader that imports it, stay torch-free at import
    import torch

    frames_t = torch.from_numpy(np.asarray(frames))
    out: dict[str, np.ndarray] = {}
    for name in FRAME_KINDS:
        grid = grids.get(name)
        if grid is not None:
            extra = {"gray": True} if gray and name == "pixels" else {}
            out[name] = FEATURE_KINDS[name].pool(frames_t, grid, **extra).numpy()
    return out


SEPARATOR = "+"


def kind_parts(kind: str, where: str = "feature kind", allowed: Sequence[str] = KINDS) -> list[str]:
    """The stored kinds a detector input names, in order: "hidden+pixels" -> ["hidden", "pixels"]."""
    if not isinstance(kind, str) or not kind:
        raise ConfigError(f"{where}: expected a feature kind such as 'predicted' or 'hidden+pixels', found {kind!r}")
    parts = kind.split(SEPARATOR)
    bad = [p for p in parts if p not in allowed]
    if bad:
        raise ConfigError(
            f"{where}: expected kinds from {list(allowed)}, one or several joined by '{SEPARATOR}', "
            f"found {kind!r} (unknown: {bad})"
        )
    if len(set(parts)) != len(parts):
        raise ConfigError(f"{where}: each kind may appear once, found {kind!r}")
    return parts


def concat_kinds(features: Mapping[str, np.ndarray], parts: Sequence[str], where: str) -> np.ndarray:
    """Per-call concatenation of the parts' arrays: {kind: (T, D_k)} -> (T, Σ D_k), in the order of `parts`."""
    missing = [p for p in parts if p not in features]
    if missing:
        raise DataError(f"{where}: feature kinds {missing} are missing (found {sorted(features)})")
    lengths = {p: int(np.shape(features[p])[0]) for p in parts}
    if len(set(lengths.values())) != 1:
        raise DataError(f"{where}: the kinds must have one row per call, found lengths {lengths}")
    if len(parts) == 1:
        return np.ascontiguousarray(features[parts[0]])
    return np.concatenate([features[p] for p in parts], axis=1)  # a new, contiguous array
