"""Loading the official V-JEPA 2 checkpoint files (spec §4) key for key, with errors that name the keys.

Files: vitl.pt, vith.pt, vitg.pt, vitg-384.pt (encoder + mask-denoising predictor) and vjepa2-ac-vitg.pt
(encoder + AC predictor). Each is a dict with top-level keys such as "encoder", "target_encoder",
"predictor", "opt", "epoch"; weights may carry DDP "module." and wrapper "backbone." prefixes.

Key handling (then a strict load):
* encoder: pick "encoder" (what the hub loads) or "target_encoder" (the EMA weights evals use), strip every
  "module." and "backbone.", drop the unused sin-cos "pos_embed";
* AC predictor: pick "predictor", strip the prefixes; drop "extrinsics_encoder.*" only when the model was
  built without extrinsics (the released file carries that unused layer). A Lightning checkpoint
  ("state_dict") is accepted too: its "predictor." sub-tree is taken.

Loading a multi-GB file costs about its size in RAM once: the file is memory-mapped (torch.load mmap=True),
the model is built on the meta device, and load_state_dict(assign=True) adopts the mapped tensors.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from foresight_pl.errors import CheckpointError

ENCODER_KEYS = ("encoder", "target_encoder")
SHOW = 5  # how many keys of each kind an error lists


def clean_key(key: str) -> str:
    """Strip every DDP "module." and wrapper "backbone." occurrence, like the hub's cleaner."""
    return key.replace("module.", "").replace("backbone.", "")


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """torch.load a checkpoint on CPU, memory-mapped when the file format allows it; CheckpointError otherwise."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"Checkpoint file {str(path)!r} does not exist.")
    try:
        try:
            obj = torch.load(path, map_location="cpu", mmap=True, weights_only=True)
        except RuntimeError as err:
            if "mmap" not in str(err):
                raise
            # Legacy (non-zip) serialisation cannot be memory-mapped.
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise CheckpointError(f"Cannot read checkpoint {str(path)!r}: {type(err).__name__}: {err}") from err
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"Checkpoint {str(path)!r} holds a {type(obj).__name__}, expected a dict of entries.")
    return dict(obj)


def _tensor_dict(obj: Any, path: Path, key: str) -> dict[str, torch.Tensor]:
    if not isinstance(obj, Mapping) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise CheckpointError(f"Checkpoint {str(path)!r}: entry {key!r} is not a state dict of tensors.")
    return dict(obj)


def select_entry(ckpt: Mapping[str, Any], path: str | os.PathLike, key: str) -> dict[str, torch.Tensor]:
    """The state dict stored under a top-level key, with a CheckpointError listing the keys found."""
    if key not in ckpt:
        raise CheckpointError(f"Checkpoint {str(path)!r} has no top-level key {key!r}; found {sorted(map(str, ckpt))}.")
    return _tensor_dict(ckpt[key], Path(path), key)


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


def encoder_state_from_checkpoint(
    ckpt: Mapping[str, Any], path: str | os.PathLike, key: str = "encoder"
) -> dict[str, torch.Tensor]:
    """Encoder weights of an official file after key handling (prefixes stripped, pos_embed dropped)."""
    if key not in ENCODER_KEYS:
        raise CheckpointError(
            f"Encoder checkpoint key must be one of {ENCODER_KEYS}, found {key!r} (file {str(path)!r})."
        )
    raw = select_entry(ckpt, path, key)
    return {clean_key(k): v for k, v in raw.items() if clean_key(k) != "pos_embed"}


def predictor_state_from_checkpoint(
    ckpt: Mapping[str, Any], path: str | os.PathLike, key: str = "predictor", keep_extrinsics: bool = True
) -> dict[str, torch.Tensor]:
    """AC predictor weights after key handling; a Lightning file's "state_dict" -> its "predictor." sub-tree."""
    if key == "predictor" and "predictor" not in ckpt and "state_dict" in ckpt:
        key = "state_dict"
    raw = {clean_key(k): v for k, v in select_entry(ckpt, path, key).items()}
    if any(k.startswith("predictor.") for k in raw):
        raw = {k[len("predictor.") :]: v for k, v in raw.items() if k.startswith("predictor.")}
    if not keep_extrinsics:
        raw = {k: v for k, v in raw.items() if not k.startswith("extrinsics_encoder.")}
    return raw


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


def load_encoder_checkpoint(encoder: nn.Module, path: str | os.PathLike, key: str = "encoder") -> nn.Module:
    """Load an official encoder (vitl/vith/vitg/vitg-384/vjepa2-ac-vitg.pt) into `encoder` strictly."""
    ckpt = read_checkpoint(path)
    return load_into(encoder, encoder_state_from_checkpoint(ckpt, path, key), path, f"encoder (key {key!r})")


def load_predictor_checkpoint(predictor: nn.Module, path: str | os.PathLike, key: str = "predictor") -> nn.Module:
    """Load an AC predictor (vjepa2-ac-vitg.pt or a Lightning checkpoint) into `predictor` strictly."""
    ckpt = read_checkpoint(path)
    keep_ext = getattr(predictor, "extrinsics_encoder", None) is not None
    state = predictor_state_from_checkpoint(ckpt, path, key, keep_extrinsics=keep_ext)
    return load_into(predictor, state, path, f"AC predictor (key {key!r})")


def file_digest(path: str | os.PathLike, chunk: int = 1 << 24) -> str:
    """sha256 hex digest of a file, streamed (for recording which weights produced a feature set)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()
