"""`foresight data inspect`: what a shard directory holds (episodes, labels, lengths, tasks, sizes)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from foresight_pl.data.remote import is_url, join
from foresight_pl.data.schema import ShardIndex
from foresight_pl.data.shards import iter_raw_samples
from foresight_pl.errors import DataError


def inspect_dataset(path: str | os.PathLike) -> dict[str, Any]:
    """Summary statistics of a shard directory from its index (and member sizes from its first shard)."""
    root = path if is_url(path) else Path(path)
    index = ShardIndex.from_path(root)
    lengths = np.array([e.num_calls for e in index.episodes])
    labels = np.array([e.label for e in index.episodes])
    total_bytes = sum(s.num_bytes for s in index.shards)
    info: dict[str, Any] = {
        "dataset": index.dataset,
        "episodes": len(index.episodes),
        "calls": int(lengths.sum()),
        "shards": len(index.shards),
        "success_rate": float(1 - labels.mean()),
        "failures": int(labels.sum()),
        "calls_per_episode": {
            "min": int(lengths.min()),
            "median": float(np.median(lengths)),
            "max": int(lengths.max()),
        },
        "tasks": _counts(e.task for e in index.episodes),
        "policies": _counts(e.policy for e in index.episodes),
        "action_dim": index.action_dim,
        "chunk_len": index.chunk_len,
        "exec_horizon": sorted({e.exec_horizon for e in index.episodes if e.exec_horizon is not None}),
        "image_size": list(index.image_size),
        "image_format": index.image_format,
        "state_dim": index.state_dim,
        "policy_dim": index.policy_dim,
        "views": {k: list(v) for k, v in index.views.items()},
        "schema": index.schema,
        "bytes": total_bytes,
        "bytes_per_call": total_bytes / max(1, index.num_calls),
        "member_bytes_per_call": _member_sizes(join(root, index.shards[0].name)),
    }
    kinds = [e.extra.get("failure_kind") for e in index.episodes if e.label == 1 and "failure_kind" in e.extra]
    if kinds:
        info["failure_kinds"] = _counts(str(k) for k in kinds)
    onsets = [e.failure_onset / e.num_calls for e in index.episodes if e.failure_onset is not None]
    if onsets:
        info["failure_onset_fraction"] = {"median": float(np.median(onsets)), "known_for": len(onsets)}
    return info


def _counts(items: Any) -> dict[str, int]:
    out: dict[str, int] = {}
    for x in items:
        out[x] = out.get(x, 0) + 1
    return dict(sorted(out.items()))


def _member_sizes(shard: str | Path) -> dict[str, float]:
    """Mean stored bytes per member type over the calls of one shard (without tar headers)."""
    sums: dict[str, int] = {}
    n = 0
    try:
        for sample in iter_raw_samples(shard):
            n += 1
            for k, v in sample.items():
                if not k.startswith("__"):
                    sums[k] = sums.get(k, 0) + len(v)
    except DataError:
        pass  # inspect is best effort on a damaged shard; validate reports it
    return {k: round(v / max(n, 1), 1) for k, v in sorted(sums.items())}


def format_inspection(info: dict[str, Any]) -> str:
    """Human-readable lines of `inspect_dataset` output."""
    cpe = info["calls_per_episode"]
    lines = [
        f"dataset          {info['dataset']}",
        f"episodes         {info['episodes']} ({info['failures']} failures, success rate {info['success_rate']:.1%})",
        f"calls            {info['calls']} in {info['shards']} shards",
        f"calls/episode    min {cpe['min']}  median {cpe['median']:g}  max {cpe['max']}",
        f"tasks            {_fmt_counts(info['tasks'])}",
        f"policies         {_fmt_counts(info['policies'])}",
        f"action dim       {info['action_dim']}",
        f"chunk length     {info['chunk_len']} (executed: {', '.join(map(str, info['exec_horizon'])) or '?'})",
        f"image            {info['image_size'][0]}x{info['image_size'][1]} {info['image_format']}",
        f"state dim        {info['state_dim']}",
        f"policy dim       {info['policy_dim']}",
        f"extra views      {_fmt_counts({k: 'x'.join(map(str, v)) for k, v in info['views'].items()}) or 'none'}",
        f"action schema    {_fmt_schema(info['schema'])}",
        f"bytes/call       {info['bytes_per_call']:.0f} (tar) ; members: {_fmt_counts(info['member_bytes_per_call'])}",
    ]
    if "failure_kinds" in info:
        lines.append(f"failure kinds    {_fmt_counts(info['failure_kinds'])}")
    if "failure_onset_fraction" in info:
        o = info["failure_onset_fraction"]
        lines.append(f"failure onset    median at {o['median']:.0%} of the episode (known for {o['known_for']})")
    return "\n".join(lines)


def _fmt_schema(schema: dict[str, Any] | None) -> str:
    if not schema:
        return "not declared"
    action = schema["action"]
    names = ", ".join(action["names"]) if action.get("names") else "unnamed"
    gripper = f"; gripper {action['gripper']}" if action.get("gripper") else ""
    return f"{action['mode']} [{names}]{gripper}"


def _fmt_counts(d: dict[str, Any]) -> str:
    return ", ".join(f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}" for k, v in d.items())


def inspection_json(info: dict[str, Any]) -> str:
    """`inspect_dataset` output as JSON text."""
    return json.dumps(info, indent=1)
