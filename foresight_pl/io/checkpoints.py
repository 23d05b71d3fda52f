"""The one safe torch.load: weights_only=True, one-line CheckpointErrors naming the file and what was wrong.

Every checkpoint a user names (and every one the package wrote itself) is read here, so no file can run
code while it is unpickled: torch's weights-only unpickler accepts tensors, plain containers and numbers,
plus the few types in :data:`SAFE_GLOBALS` (what Lightning and foresight-pl checkpoints hold).
"""

from __future__ import annotations

import os
import pickle
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from foresight_pl.errors import CheckpointError

# Types a Lightning checkpoint of this package may hold besides tensors and builtins. Today's files need
# none (hyper-parameters are plain dicts, callback states plain values); these are the ones Lightning puts
# there in other configurations (a Path in a callback state, an AttributeDict of hparams). Nothing here
# has a __reduce__ / __setstate__ that runs code.
SAFE_GLOBALS: list[Any] = [Path, type(Path())]
try:  # Lightning is a dependency, but keep this module importable without it
    from lightning.fabric.utilities.data import AttributeDict

    SAFE_GLOBALS.append(AttributeDict)
except ImportError:  # pragma: no cover
    pass


def _reason(err: BaseException) -> str:
    """One line saying why torch could not read the file (its own messages span many lines)."""
    text = str(err)
    if "Unsupported operand" in text or "invalid load key" in text or isinstance(err, KeyError):
        # (a text file read as torch's legacy format fails with KeyError: <its first byte>)
        return "not a torch checkpoint (a text, JSON or other non-torch file)"
    if isinstance(err, pickle.UnpicklingError) and "Weights only load failed" in text:
        m = re.search(r"Unsupported global: GLOBAL [^\s]+", text)
        return (
            "it holds a pickled object other than tensors and plain values, which foresight-pl never unpickles "
            f"(weights_only=True; {m.group(0) if m else 'not a weights-only pickle'})"
        )
    if isinstance(err, EOFError) or any(k in text for k in ("PytorchStreamReader", "zip archive", "central directory")):
        first = text.split(". ")[0].strip().splitlines()[0] if text.strip() else type(err).__name__
        return f"not a complete torch checkpoint (truncated, or another kind of file): {first}"
    first = text.strip().splitlines()[0] if text.strip() else ""
    return f"{type(err).__name__}: {first}"


def safe_load(path: str | os.PathLike, what: str = "checkpoint", map_location: Any = "cpu", mmap: bool = True) -> Any:
    """torch.load(weights_only=True) of `path`; CheckpointError (one line: file, what was wrong) otherwise."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{what} {str(path)!r} does not exist (or is not a file)")
    try:
        with torch.serialization.safe_globals(SAFE_GLOBALS):
            try:
                return torch.load(path, map_location=map_location, mmap=mmap, weights_only=True)
            except RuntimeError as err:
                if not mmap or "mmap" not in str(err):
                    raise
                # Legacy (non-zip) serialisation cannot be memory-mapped.
                return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:
        raise CheckpointError(f"cannot read {what} {str(path)!r}: {_reason(err)}") from None


def read_lightning_checkpoint(path: str | os.PathLike, what: str = "Lightning checkpoint") -> dict[str, Any]:
    """A Lightning checkpoint as a dict, checked: a dict with a 'state_dict' of tensors and a Lightning version."""
    obj = safe_load(path, what)
    where = f"{what} {str(path)!r}"
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"{where}: expected a dict of checkpoint entries, found a {type(obj).__name__}")
    state = obj.get("state_dict")
    if not isinstance(state, Mapping):
        raise CheckpointError(
            f"{where}: not a Lightning checkpoint (no 'state_dict'; top-level keys {sorted(map(str, obj))[:8]})"
        )
    bad = [str(k) for k, v in state.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(f"{where}: 'state_dict' entries {bad[:5]} are not tensors")
    if "pytorch-lightning_version" not in obj:
        raise CheckpointError(
            f"{where}: no 'pytorch-lightning_version' entry: not written by a Lightning Trainer "
            "(a plain state dict cannot be resumed or validated from; use init_from / predictor_checkpoint)"
        )
    return dict(obj)


def nonfinite_tensors(state: Mapping[str, Any]) -> list[str]:
    """Names of the floating tensors of a state dict holding a NaN or an infinity."""
    return [
        str(k)
        for k, v in state.items()
        if isinstance(v, torch.Tensor) and v.is_floating_point() and not bool(torch.isfinite(v).all())
    ]
