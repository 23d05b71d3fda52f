"""The pooled frame (feature kind ``pixels``): every call's frame average-pooled to size × size, in [0, 1].

The reference features of issue 15: if a probe on pooled pixels detects failures, so must a detector head
on them. Extraction, the baselines' rollout inputs and the online monitor all pool with these functions.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from foresight_pl.errors import ConfigError, DataError


def pool_frames(frames: Any, size: int = 16, gray: bool = False) -> Any:
    """Average-pooled frames in [0, 1], flattened, as a torch tensor on the frames' device: (T, H, W, 3) uint8
    -> (T, size·size·C) float32, C = 1 (gray) or 3.

    Pooling is area averaging over a size × size grid (exact block means when H and W are multiples of size);
    gray uses the ITU-R 601 luma weights. The online monitor calls it on the device frame of each step.
    """
    # deferred: torch on first use; importing this module stays light (torch-free)
    import torch
    import torch.nn.functional as F

    shape = tuple(frames.shape)
    if len(shape) != 4 or shape[-1] != 3 or shape[0] == 0:
        raise DataError(f"pooled_pixels: expected frames (T, H, W, 3), found shape {shape}")
    if size < 1 or size > min(shape[1], shape[2]):
        raise ConfigError(f"pooled_pixels: size must be in 1..{min(shape[1], shape[2])}, found {size}")
    x = (frames.to(torch.float32) / 255.0).permute(0, 3, 1, 2)  # (T, 3, H, W)
    if gray:
        weights = torch.tensor([0.299, 0.587, 0.114], device=x.device).view(1, 3, 1, 1)
        x = (x * weights).sum(1, keepdim=True)
    pooled = F.adaptive_avg_pool2d(x, size)  # (T, C, size, size)
    return pooled.permute(0, 2, 3, 1).reshape(shape[0], -1)


def pooled_pixels(frames: Any, size: int = 16, gray: bool = False) -> np.ndarray:
    """:func:`pool_frames` of numpy frames, as numpy: (T, H, W, 3) uint8 -> (T, size·size·C) float32."""
    # deferred: torch on first use; importing this module stays light (torch-free)
    import torch

    return pool_frames(torch.from_numpy(np.asarray(frames)), size, gray).numpy()
