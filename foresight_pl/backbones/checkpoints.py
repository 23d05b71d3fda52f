"""Reading checkpoint files and strict state-dict loading, for every backbone (errors name file and keys)."""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from foresight_pl.errors import CheckpointError

SHOW = 5  # how many keys of each kind an error lists


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """torch.load a checkpoint on CPU, memory-mapped when the file format allows it; CheckpointError otherwise."""
    # deferred: Lightning only to read checkpoints; this module runs without it
    from foresight_pl.io.checkpoints import safe_load

    path = Path(path)
    obj = safe_load(path, "checkpoint")  # weights_only=True; one-line CheckpointError naming the file
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"Checkpoint {str(path)!r} holds a {type(obj).__name__}, expected a dict of entries.")
    return dict(obj)


def _list(keys: Iterable[str]) -> str:
    keys = list(keys)
    shown = ", ".join(keys[:SHOW])
    return shown + (f", ... ({len(keys) - SHOW} more)" if len(keys) > SHOW else "")


def check_state_dict(model: nn.Module, state: Mapping[str, torch.Tensor], path: str | os.PathLike, what: str) -> None:
    """Raise a CheckpointError naming file, counts and the first missing / unexpected / mis-shaped keys."""
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    misshaped = [
        f"{k} (file {list(state[k].shape)}, model {list(expected[k].shape)})"
        for k in expected
        if k in state and tuple(state[k].shape) != tuple(expected[k].shape)
    ]
    if missing or unexpected or misshaped:
        parts = [
            f"Checkpoint {str(path)!r} does not match the {what} ({type(model).__name__}, {len(expected)} tensors; "
            f"file entry has {len(state)}): {len(missing)} missing, {len(unexpected)} unexpected, "
            f"{len(misshaped)} mis-shaped keys."
        ]
        if missing:
            parts.append(f"Missing: {_list(missing)}.")
        if unexpected:
            parts.append(f"Unexpected: {_list(unexpected)}.")
        if misshaped:
            parts.append(f"Mis-shaped: {_list(misshaped)}.")
        parts.append("Check the preset / predictor options against the file.")
        raise CheckpointError(" ".join(parts))


def load_into(model: nn.Module, state: Mapping[str, torch.Tensor], path: str | os.PathLike, what: str) -> nn.Module:
    """Check, then strictly load `state` into `model`, adopting the tensors (assign) when it is on meta."""
    check_state_dict(model, state, path, what)
    on_meta = any(p.is_meta for p in model.parameters())
    if on_meta:
        # Match the model's dtype; mapped tensors of the right dtype are adopted without a copy.
        dtypes = {k: v.dtype for k, v in model.state_dict().items()}
        state = {k: v if v.dtype == dtypes[k] else v.to(dtypes[k]) for k, v in state.items()}
    model.load_state_dict(state, strict=True, assign=on_meta)
    return model
