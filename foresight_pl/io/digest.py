"""Digests of named tensors: what ties a token cache, a slim checkpoint and a configured backbone together."""

from __future__ import annotations

import hashlib

import torch
from torch import nn


def tensors_digest(tensors: dict[str, torch.Tensor]) -> str:
    """SHA-1 over the names, shapes, dtypes and bytes of named tensors (order- and device-independent)."""
    digest = hashlib.sha1()
    for name, tensor in sorted(tensors.items()):
        t = tensor.detach().cpu().contiguous()
        digest.update(f"{name}:{tuple(t.shape)}:{t.dtype}".encode())
        # bf16 has no numpy dtype: hash the raw bytes through a same-width integer view.
        raw = t.view(torch.int16) if t.dtype in (torch.bfloat16, torch.float16) else t
        digest.update(raw.numpy().tobytes())
    return digest.hexdigest()


def state_dict_digest(module: nn.Module) -> str:
    """SHA-1 over the names, shapes, dtypes and bytes of a module's state dict (order-independent of devices)."""
    return tensors_digest(module.state_dict())
