"""The constant text context of the AC model (spec §1.5): the empty prompt's Cosmos-Reason1 embedding, or zeros.

The AC DiT cross-attends to the embedding of "" although it carries no meaning. Computing it needs the
7B Cosmos-Reason1 VLM, so it is read from a file made once on a machine that has it (docs/plugins.md,
"The empty-prompt context"): a safetensors file with one tensor `context` of shape (L, C), either raw
(C = crossattn_proj_in_channels, 100352 for the 2B: 28 layers x 3584, each token normalised) or already
projected (C = text_embed_dim, 1024). Without a file the raw embedding is taken as zeros, i.e. every
token is GELU(crossattn_proj bias): a distribution shift for the released weights, which never saw it.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from foresight_pl.errors import CheckpointError

CONTEXT_KEY = "context"


def read_context(path: str | Path) -> torch.Tensor:
    """The (L, C) tensor stored under `context` in a safetensors file."""
    from safetensors.torch import load_file

    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"context file {path} does not exist")
    tensors = load_file(str(p))
    if CONTEXT_KEY not in tensors:
        raise CheckpointError(f"context file {path} has no tensor {CONTEXT_KEY!r}; found {sorted(tensors)}")
    ctx = tensors[CONTEXT_KEY]
    if ctx.ndim == 3 and ctx.shape[0] == 1:
        ctx = ctx[0]
    if ctx.ndim != 2:
        raise CheckpointError(f"context in {path} must be (L, C), found shape {tuple(ctx.shape)}")
    return ctx.float()


def save_context(context: torch.Tensor, path: str | Path) -> None:
    """Write an (L, C) context (raw Reason1 embedding or projected) for `context_file`."""
    from safetensors.torch import save_file

    save_file({CONTEXT_KEY: context.detach().float().cpu().contiguous()}, str(path))


@torch.no_grad()
def projected_context(proj: nn.Module, raw_width: int, out_width: int, context: torch.Tensor | None) -> torch.Tensor:
    """The cross-attention input (1, L, out_width) from a raw (L, raw_width) or projected (L, out_width) context.

    None means a zero raw embedding. Its L identical tokens give exactly the cross-attention output of
    one token (softmax over equal keys), so a single token stands for the official 512.
    """
    weight = next(proj.parameters())
    if context is None:
        context = torch.zeros(1, raw_width)
    context = context.to(device=weight.device, dtype=weight.dtype)
    if context.shape[-1] == raw_width:
        return proj(context)[None]
    if context.shape[-1] == out_width:
        return context[None]
    raise CheckpointError(
        f"context width {context.shape[-1]} is neither the raw width {raw_width} nor the projected width {out_width}"
    )
