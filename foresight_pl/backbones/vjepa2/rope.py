"""The V-JEPA 2.0 3D rotary position embedding (tiled frequencies, chunked head dims, unrotated tail).

Spec §1.5: a head of size hd is cut into three chunks of size c = 2*floor(floor(hd/3)/2), rotated with the
temporal, row and column position; the remaining hd - 3c dims are not rotated. Inside a chunk of size d the
d/2 frequencies ω_k = 1 / 10000^(k/(d/2)) are *tiled* ([ω0..ω_{d/2-1}, ω0..ω_{d/2-1}]) while the partner
vector pairs adjacent dims (r_2i = -x_2i+1, r_2i+1 = x_2i). This is not a true rotation, but it is what the
released 2.0 / 2-AC checkpoints were trained with, so it must be reproduced exactly.

Instead of recomputing sin/cos in every block (as the reference code does), we build one (N, hd) cos/sin
table per forward pass and share it over the blocks; the unrotated tail gets cos = 1, sin = 0, which leaves
those dims bit-identical (x*1 + r*0 == x).
"""

from __future__ import annotations

import torch

ROPE_BASE = 10000.0


def rope_chunk_size(head_dim: int) -> int:
    """Size c of each of the three rotated chunks of a head: 20 for hd 64, 26 for hd 80."""
    return 2 * ((head_dim // 3) // 2)


def rope_frequencies(chunk: int, dtype: torch.dtype, device: torch.device | str | None = None) -> torch.Tensor:
    """The chunk's d/2 frequencies ω_k = 1 / 10000^(k / (d/2)): () -> (d/2,)."""
    omega = torch.arange(chunk // 2, dtype=dtype, device=device)
    omega = omega / (chunk / 2.0)
    return 1.0 / ROPE_BASE**omega


def table_dtype(dtype: torch.dtype) -> torch.dtype:
    """Dtype of the sin/cos tables: at least float32 (bf16/fp16 angles would lose whole radians), fp64 kept."""
    return torch.promote_types(dtype, torch.float32)


def rope_tables(
    positions: torch.Tensor, head_dim: int, dtype: torch.dtype = torch.float32
) -> tuple[torch.Tensor, torch.Tensor]:
    """Cos and *signed* sin tables over a full head for (t, row, col) positions: (..., N, 3) -> 2 x (..., N, hd).

    Dims [0, c) use the time position, [c, 2c) the row, [2c, 3c) the column; [3c, hd) get cos 1, sin 0.
    The sin table carries the partner's sign (-sin on even dims), so applying it needs no negation:
    x*cos + swap(x)*sin_signed == x*cos + r(x)*sin bit for bit (IEEE negation is exact).
    """
    c = rope_chunk_size(head_dim)
    if c == 0:
        raise ValueError(f"head dim {head_dim} is too small for 3D RoPE (needs at least 6)")
    omega = rope_frequencies(c, dtype, positions.device)
    pos = positions.to(dtype)
    cos_parts, sin_parts = [], []
    for axis in range(3):
        angles = pos[..., axis, None] * omega  # (..., N, c/2)
        angles = torch.cat((angles, angles), dim=-1)  # tiled, not interleaved: (..., N, c)
        cos_parts.append(angles.cos())
        sin_parts.append(angles.sin())
    rest = head_dim - 3 * c
    if rest:
        shape = (*pos.shape[:-1], rest)
        cos_parts.append(torch.ones(shape, dtype=dtype, device=pos.device))
        sin_parts.append(torch.zeros(shape, dtype=dtype, device=pos.device))
    cos = torch.cat(cos_parts, dim=-1)
    sin = torch.cat(sin_parts, dim=-1)
    sign = torch.ones(head_dim, dtype=dtype, device=pos.device)
    sign[0::2] = -1.0
    return cos, sin * sign


def rotate_pairs(x: torch.Tensor) -> torch.Tensor:
    """Partner vector of adjacent pairs, r_2i = -x_2i+1 and r_2i+1 = x_2i: (..., d) -> (..., d)."""
    pairs = x.unflatten(-1, (-1, 2))
    return torch.stack((-pairs[..., 1], pairs[..., 0]), dim=-1).flatten(-2)


def swap_pairs(x: torch.Tensor) -> torch.Tensor:
    """Adjacent pairs swapped, (x_2i+1, x_2i): (..., d) -> (..., d)."""
    return x.unflatten(-1, (-1, 2)).flip(-1).flatten(-2)


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin_signed: torch.Tensor) -> torch.Tensor:
    """Rotate queries or keys with tables from rope_tables: (..., N, hd), (..., N, hd) -> (..., N, hd) in x's dtype.

    The product is taken in the table dtype (fp32 under bf16 autocast) and cast back, so low-precision
    activations never meet low-precision angles.
    """
    xt = x.to(cos.dtype)
    return (xt * cos + swap_pairs(xt) * sin_signed).to(x.dtype)


def rotate_chunk(x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """Rotate one even-sized chunk at the given positions, as the reference `rotate`: (..., N, d), (N,) -> same."""
    d = x.shape[-1]
    omega = rope_frequencies(d, table_dtype(x.dtype), x.device)
    angles = pos.to(omega.dtype)[:, None] * omega
    angles = torch.cat((angles, angles), dim=-1)
    xt = x.to(angles.dtype)
    return (xt * angles.cos() + rotate_pairs(xt) * angles.sin()).to(x.dtype)


def grid_positions(frames: int, height: int, width: int, device: torch.device | str | None = None) -> torch.Tensor:
    """Integer (t, row, col) of every token in time-major, row-major order: () -> (frames*height*width, 3)."""
    t = torch.arange(frames, device=device)
    i = torch.arange(height, device=device)
    j = torch.arange(width, device=device)
    grid = torch.stack(torch.meshgrid(t, i, j, indexing="ij"), dim=-1)
    return grid.reshape(-1, 3)
