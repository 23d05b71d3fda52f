"""Pooled-pixel feature shards: every call's frame average-pooled to size × size, as feature kind ``pixels``.

The reference features of issue 15: if a probe on 16 × 16 pooled pixels detects failures, so must a detector
head on them. Written in the ordinary feature-shard format (features_io), so the FeatureDataModule, every
head and `foresight evaluate` read them like z_h / z_p.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from foresight_pl.baselines.probes import pooled_pixels
from foresight_pl.errors import DataError


def pixel_records(rollouts: str | Path, size: int = 16, gray: bool = False) -> Iterator[dict[str, Any]]:
    """Feature records of every episode of a rollout-shard set: features {"pixels": (T, size·size·C)}."""
    from foresight_pl.data.shards import iter_episodes

    for ep in iter_episodes(rollouts):
        yield {
            "episode_id": ep.episode_id,
            "label": int(ep.label),
            "task": ep.task,
            "policy": ep.policy,
            "num_calls": len(ep.frames),
            "failure_onset": ep.failure_onset,
            "exec_horizon": ep.exec_horizon,
            "features": {"pixels": pooled_pixels(ep.frames, size=size, gray=gray)},
        }


def write_pixel_features(
    rollouts: str | Path, out_dir: str | Path, size: int = 16, gray: bool = False, max_episodes_per_shard: int = 64
):
    """Write pooled-pixel feature shards + index.json for every episode of `rollouts`: -> FeatureIndex."""
    from foresight_pl.features.shards import write_feature_shards

    out = Path(out_dir)
    if (out / "index.json").exists():
        raise DataError(f"pixel features: {out} already holds a feature index; remove it or choose another folder")
    info = {"name": "pooled-pixels", "size": int(size), "channels": 1 if gray else 3, "source": str(rollouts)}
    return write_feature_shards(
        pixel_records(rollouts, size, gray), out, backbone_info=info, max_episodes_per_shard=max_episodes_per_shard
    )


def frame_kind_arrays(frames: Any, pixel_size: int | None, edge_grid: int | None, gray: bool = False) -> dict:
    """The frame-derived kinds of one episode: (T, H, W, 3) uint8 -> {"pixels": (T, ·), "edges": (T, ·)} (those set)."""
    from foresight_pl.baselines.edges import pooled_edges

    out: dict[str, Any] = {}
    if pixel_size is not None:
        out["pixels"] = pooled_pixels(frames, size=pixel_size, gray=gray)
    if edge_grid is not None:
        out["edges"] = pooled_edges(frames, grid=edge_grid)
    return out


def add_pixel_features(
    features_dir: str | Path,
    rollouts: str | Path,
    out_dir: str | Path,
    size: int | None = 16,
    gray: bool = False,
    max_episodes_per_shard: int = 64,
    edge_grid: int | None = None,
):
    """Copy a feature directory with frame kinds added from the rollouts' frames: -> FeatureIndex.

    ``pixels`` (pooled to size × size; size None: not added) and, with edge_grid, ``edges`` (the colour
    structure tensor per cell, foresight_pl.baselines.edges), so an existing extraction can feed
    ``hidden+pixels`` or ``predicted+edges`` without re-running the encoder. Every feature episode needs its
    rollout, with one frame per call (DataError naming the episode otherwise); rollouts the feature directory
    does not hold (e.g. an extraction of some parts only) are not added. A kind the directory already holds
    is refused, not overwritten.
    """
    from foresight_pl.data.shards import iter_episodes
    from foresight_pl.features.shards import (
        EPISODE_FIELDS,
        iter_feature_episodes,
        read_feature_index,
        write_feature_shards,
    )

    added = [k for k, v in (("pixels", size), ("edges", edge_grid)) if v is not None]
    if not added:
        raise DataError("pixel features: nothing to add (size and edge_grid are both null)")
    out = Path(out_dir)
    if (out / "index.json").exists():
        raise DataError(f"pixel features: {out} already holds a feature index; remove it or choose another folder")
    index = read_feature_index(features_dir)
    present = [k for k in added if k in index.feature_dims]
    if present:
        raise DataError(f"pixel features: {features_dir} already holds the {' and '.join(present)} kind")
    wanted = {e.episode_id for e in index.episodes}
    frame_kinds = {
        ep.episode_id: frame_kind_arrays(ep.frames, size, edge_grid, gray)
        for ep in iter_episodes(rollouts)
        if ep.episode_id in wanted
    }
    missing = sorted(wanted - set(frame_kinds))
    if missing:
        raise DataError(
            f"pixel features: {len(missing)} episodes of {features_dir} have no rollout in {rollouts}, "
            f"e.g. {missing[:3]}"
        )

    def records() -> Iterator[dict[str, Any]]:
        for ep in iter_feature_episodes(features_dir):
            arrays = frame_kinds[ep["episode_id"]]
            frames = len(next(iter(arrays.values())))
            if frames != ep["num_calls"]:
                raise DataError(
                    f"pixel features: episode {ep['episode_id']} has {ep['num_calls']} calls in {features_dir} "
                    f"but {frames} frames in {rollouts}"
                )
            yield {**{k: ep[k] for k in EPISODE_FIELDS}, "features": {**ep["features"], **arrays}}

    info = dict(index.backbone or {})
    if size is not None:
        info["pixels"] = {"size": int(size), "channels": 1 if gray else 3, "source": str(rollouts)}
    if edge_grid is not None:
        info["edges"] = {"grid": int(edge_grid), "source": str(rollouts)}
    return write_feature_shards(records(), out, backbone_info=info, max_episodes_per_shard=max_episodes_per_shard)
