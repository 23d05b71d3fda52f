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
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from foresight_pl.backbones.checkpoints import check_state_dict, load_into, read_checkpoint
from foresight_pl.errors import CheckpointError

__all__ = ["check_state_dict", "load_into", "read_checkpoint"]  # generic; re-exported for V-JEPA 2 callers

ENCODER_KEYS = ("encoder", "target_encoder")


def clean_key(key: str) -> str:
    """Strip every DDP "module." and wrapper "backbone." occurrence, like the hub's cleaner."""
    return key.replace("module.", "").replace("backbone.", "")


def _tensor_dict(obj: Any, path: Path, key: str) -> dict[str, torch.Tensor]:
    if not isinstance(obj, Mapping) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise CheckpointError(f"Checkpoint {str(path)!r}: entry {key!r} is not a state dict of tensors.")
    return dict(obj)


def select_entry(ckpt: Mapping[str, Any], path: str | os.PathLike, key: str) -> dict[str, torch.Tensor]:
    """The state dict stored under a top-level key, with a CheckpointError listing the keys found."""
    if key not in ckpt:
        raise CheckpointError(f"Checkpoint {str(path)!r} has no top-level key {key!r}; found {sorted(map(str, ckpt))}.")
    return _tensor_dict(ckpt[key], Path(path), key)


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
