"""The ``edges`` kind: cell means of the colour structure tensor, against hand-computed values and a loop."""

from __future__ import annotations

import numpy as np
import pytest

from foresight_pl.errors import ConfigError, DataError
from foresight_pl.features.edges import TENSOR_ENTRIES, edge_width, pooled_edges
from foresight_pl.features.pixels import pooled_pixels


def _loop_reference(frames: np.ndarray, grid: int) -> np.ndarray:
    """Per pixel G = g_x g_xᵀ + g_y g_yᵀ (forward differences, zero at the border), block means, by loops."""
    T, H, W, _ = frames.shape
    x = frames.astype(np.float64) / 255.0
    out = np.zeros((T, grid, grid, 6))
    ch, cw = H // grid, W // grid
    pairs = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    for t in range(T):
        for i in range(H):
            for j in range(W):
                gx = x[t, i, j + 1] - x[t, i, j] if j + 1 < W else np.zeros(3)
                gy = x[t, i + 1, j] - x[t, i, j] if i + 1 < H else np.zeros(3)
                for e, (a, b) in enumerate(pairs):
                    out[t, i // ch, j // cw, e] += (gx[a] * gx[b] + gy[a] * gy[b]) / (ch * cw)
    return out.reshape(T, -1)


def test_a_red_green_edge_by_hand():
    red, green = (255, 0, 0), (0, 255, 0)
    frame = np.array([[red, green], [red, green]], dtype=np.uint8)[None]  # (1, 2, 2, 3)
    got = dict(zip(TENSOR_ENTRIES, pooled_edges(frame, grid=1)[0]))
    # g_x = green − red = (−1, 1, 0) at the two left pixels, 0 elsewhere; g_y = 0: mean over 4 pixels
    assert got == pytest.approx({"rr": 0.5, "rg": -0.5, "rb": 0.0, "gg": 0.5, "gb": 0.0, "bb": 0.0}, abs=1e-7)
    assert edge_width(8) == 384


def test_random_frames_equal_the_loop_reference():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(3, 16, 12, 3), dtype=np.uint8)
    for grid in (1, 2, 4):
        np.testing.assert_allclose(pooled_edges(frames, grid), _loop_reference(frames, grid), atol=1e-6, rtol=0)


def test_same_cell_colours_different_edges():
    """Two frames with equal pooled pixels: each cube in the bin of its colour, and the two cubes swapped. Mean
    pooling cannot tell them apart at this grid; the edges kind can, in the direction of the colour change."""
    red, green, bin_red, bin_green = (255, 0, 0), (0, 255, 0), (200, 60, 60), (60, 200, 60)

    def scene(left_cube, right_cube):
        f = np.full((8, 8, 3), bin_red, np.uint8)
        f[:, 4:] = bin_green
        f[2:4, 1:3], f[2:4, 5:7] = left_cube, right_cube
        return f

    frames = np.stack([scene(red, green), scene(green, red)])  # right bins, then wrong bins
    np.testing.assert_allclose(*pooled_pixels(frames, size=1), atol=1e-6)
    e = dict(zip(TENSOR_ENTRIES, pooled_edges(frames, grid=1).T))
    # a cube on a bin of its own hue changes brightness; on the other bin it changes hue: red falls as green rises
    assert e["gg"][1] > 2 * e["gg"][0] and e["rg"][1] < 2 * e["rg"][0] < 0


def test_bad_frames_and_grids_are_named():
    with pytest.raises(DataError, match=r"expected frames \(T, H, W, 3\), found shape \(4, 4, 3\)"):
        pooled_edges(np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ConfigError, match=r"grid must be an integer in 1..4, found 5"):
        pooled_edges(np.zeros((1, 4, 4, 3), np.uint8), grid=5)
    with pytest.raises(ConfigError, match=r"found True"):
        pooled_edges(np.zeros((1, 4, 4, 3), np.uint8), grid=True)
