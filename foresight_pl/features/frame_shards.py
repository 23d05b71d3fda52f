"""Feature shards of the frame kinds (``pixels``, ``edges``) from rollout frames, without the encoder.

``write_pixel_features`` writes pooled-pixel shards alone (the reference features of issue 15: if a probe on
16 × 16 pooled pixels detects failures, so must a detector head on them); ``add_pixel_features`` copies an
extraction's feature directory with frame kinds added. Both write the ordinary feature-shard format
(foresight_pl.features.shards), so the FeatureDataModule, every head and `foresight evaluate` read them like
z_h / z_p.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from foresight_pl.data.shards import iter_episodes
from foresight_pl.errors import DataError
from foresight_pl.features.kinds import frame_kind_arrays
from foresight_pl.features.pixels import pooled_pixels
from foresight_pl.features.shards import (
    EPISODE_FIELDS,
    iter_feature_episodes,
    read_feature_index,
    write_feature_shards,
)


def pixel_records(rollouts: str | Path, size: int = 16, gray: bool = False) -> Iterator[dict[str, Any]]:
    """Feature records of every episode of a rollout-shard set: features {"pixels": (T, size·size·C)}."""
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
    out = Path(out_dir)
    if (out / "index.json").exists():
        raise DataError(f"pixel features: {out} already holds a feature index; remove it or choose another folder")
    info = {"name": "pooled-pixels", "size": int(size), "channels": 1 if gray else 3, "source": str(rollouts)}
    return write_feature_shards(
        pixel_records(rollouts, size, gray), out, backbone_info=info, max_episodes_per_shard=max_episodes_per_shard
    )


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
    structure tensor per cell, foresight_pl.features.edges), so an existing extraction can feed
    ``hidden+pixels`` or ``predicted+edges`` without re-running the encoder. Every feature episode needs its
    rollout, with one frame per call (DataError naming the episode otherwise); rollouts the feature directory
    does not hold (e.g. an extraction of some parts only) are not added. A kind the directory already holds
    is refused, not overwritten.
    """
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
        ep.episode_id: frame_kind_arrays(ep.frames, {"pixels": size, "edges": edge_grid}, gray)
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
