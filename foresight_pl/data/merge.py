"""`foresight data merge`: several rollout shard directories (e.g. one per task on the same robot) into one.

Every episode is decoded and written again, so the merged directory is an ordinary shard set: one index.json,
checked like any other. The sources must agree on what a call holds (action dim, chunk length, image size,
state / policy dims, cameras, declared schema); `write_rollout_shards` refuses anything else. Episode ids must
be unique across the sources, or `prefix_ids` renames each to `<source name>-<id>` (its old id kept in
`extra["source"]`). JPEG sources are written as PNG: decoding and re-encoding them as JPEG would lose detail.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from pathlib import Path

from foresight_pl.data.schema import Episode, ShardIndex
from foresight_pl.data.shards import iter_episodes, read_index, write_rollout_shards
from foresight_pl.errors import DataError


def source_names(sources: Sequence[str | os.PathLike]) -> list[str]:
    """The name each source's ids get as a prefix: its directory name (DataError when two coincide)."""
    names = [Path(s).resolve().name for s in sources]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise DataError(f"data merge --prefix-ids: sources share the directory name(s) {twice}; rename one")
    return names


def _renamed(episodes: Iterator[Episode], name: str, src: str, prefix: bool) -> Iterator[Episode]:
    """The episodes of one source, ids prefixed with `name` when asked (the old id and source kept in extra)."""
    for ep in episodes:
        if prefix:
            ep.extra = {**ep.extra, "source": {"dir": src, "episode_id": ep.episode_id}}
            ep.episode_id = f"{name}-{ep.episode_id}"
        yield ep


def _check_unique(indexes: list[ShardIndex], sources: Sequence[str]) -> None:
    """Episode ids must not repeat across sources (without prefixes): DataError naming both sources."""
    owner: dict[str, str] = {}
    for index, src in zip(indexes, sources):
        for e in index.episode_ids:
            if e in owner:
                raise DataError(
                    f"data merge: episode id {e!r} is in both {owner[e]} and {src}; pass --prefix-ids to rename "
                    "every episode to <source dir name>-<id>"
                )
            owner[e] = src


def merge_rollout_dirs(
    sources: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    *,
    dataset: str = "merged",
    prefix_ids: bool = False,
    overwrite: bool = False,
) -> ShardIndex:
    """Write the episodes of every source shard directory, in order, into one shard directory; returns its index."""
    if len(sources) < 2:
        raise DataError(f"data merge: expected at least 2 source directories, found {len(sources)}")
    srcs = [str(s) for s in sources]
    indexes = [read_index(s) for s in srcs]
    schemas = {repr(ix.schema) for ix in indexes}
    if len(schemas) > 1:
        raise DataError(
            "data merge: the sources declare different action / state schemas "
            f"({', '.join(f'{s}: {ix.schema}' for s, ix in zip(srcs, indexes))}); merge only data of one robot setup"
        )
    names = source_names(srcs) if prefix_ids else [""] * len(srcs)
    if not prefix_ids:
        _check_unique(indexes, srcs)

    def episodes() -> Iterator[Episode]:
        for src, name in zip(srcs, names):
            yield from _renamed(iter_episodes(src), name, src, prefix_ids)

    # PNG whatever the sources used: it keeps the decoded pixels exactly (a JPEG re-encode would not).
    return write_rollout_shards(
        episodes(), out_dir, dataset=dataset, image_format="png", overwrite=overwrite, schema=indexes[0].schema
    )
