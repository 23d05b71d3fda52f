"""Pooled colour-edge features: every call's frame as the cell means of its colour structure tensor (``edges``).

Per pixel, with forward differences g_x, g_y ∈ R³ of the RGB frame in [0, 1] (zero at the last column / row),
the colour structure tensor is G = g_x g_xᵀ + g_y g_yᵀ (3 × 3, symmetric; Di Zenzo's multi-channel gradient).
Its six distinct entries (rr, rg, rb, gg, gb, bb) are averaged over a grid × grid layout of cells, so each
cell says how much colour changes inside it and *between which colours*: a red cube in a red bin changes
brightness along one colour direction, a red cube in a green bin changes hue. Mean pooling (``pixels``)
blurs both into one average colour; a linear read-out cannot recover the difference, a linear read-out of
these second moments can (docs/results.md#frame-kinds-pixels-and-edges).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from foresight_pl.errors import ConfigError, DataError

#: Entries of the symmetric 3 × 3 colour structure tensor kept per cell, in this order.
TENSOR_ENTRIES = ("rr", "rg", "rb", "gg", "gb", "bb")
# channel pairs (a, b) of those entries, as index lists (a tuple would index several dimensions)
_ROWS, _COLS = [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]


def edge_width(grid: int) -> int:
    """Width of the ``edges`` kind for a grid: grid² cells × 6 tensor entries."""
    return 6 * int(grid) ** 2


def pool_edges(frames: Any, grid: int = 8) -> Any:
    """Cell means of the colour structure tensor, as a torch tensor on the frames' device:
    (T, H, W, 3) uint8 -> (T, grid·grid·6) float32, cell-major (row, column, entry).

    Cells are area averages over a grid × grid layout (exact block means when H and W are multiples of grid),
    as the ``pixels`` kind's; the online monitor calls it on the device frame of each step.
    """
    # deferred: torch on first use; importing this module stays light (torch-free)
    import torch
    import torch.nn.functional as F

    shape = tuple(frames.shape)
    if len(shape) != 4 or shape[-1] != 3 or shape[0] == 0:
        raise DataError(f"pooled_edges: expected frames (T, H, W, 3), found shape {shape}")
    if isinstance(grid, bool) or not isinstance(grid, int) or grid < 1 or grid > min(shape[1], shape[2]):
        raise ConfigError(f"pooled_edges: grid must be an integer in 1..{min(shape[1], shape[2])}, found {grid!r}")
    x = (frames.to(torch.float32) / 255.0).permute(0, 3, 1, 2)  # (T, 3, H, W)
    gx = F.pad(x.diff(dim=3), (0, 1))  # forward differences, zero at the last column / row (they have none)
    gy = F.pad(x.diff(dim=2), (0, 0, 0, 1))
    tensor = gx[:, _ROWS] * gx[:, _COLS] + gy[:, _ROWS] * gy[:, _COLS]  # (T, 6, H, W)
    pooled = F.adaptive_avg_pool2d(tensor, grid)  # (T, 6, grid, grid)
    return pooled.permute(0, 2, 3, 1).reshape(shape[0], -1)


def pooled_edges(frames: Any, grid: int = 8) -> np.ndarray:
    """:func:`pool_edges` of numpy frames, as numpy: (T, H, W, 3) uint8 -> (T, grid·grid·6) float32."""
    # deferred: torch on first use; importing this module stays light (torch-free)
    import torch

    return pool_edges(torch.from_numpy(np.asarray(frames)), grid).numpy()
