"""Detector input kinds: one stored feature kind, or several joined by "+" and concatenated per call.

"hidden+pixels" feeds the detector [z_h(t), pooled pixels(t)] at every call: the world model's latent beside
a cheap direct view of the frame (docs/quality.md, round 6: with a few hundred rollouts this reached BalAcc
≥ 0.85 on every sim task where z_h alone did not). Every part must be stored for every episode; nothing is
padded or dropped to make lengths agree.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from foresight_pl.errors import ConfigError, DataError
from foresight_pl.features.shards import KINDS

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
