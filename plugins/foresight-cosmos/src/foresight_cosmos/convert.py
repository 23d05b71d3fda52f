"""Official Cosmos-Predict2.5 AC checkpoint (`*_ema_bf16.pt`, keys `net.*`) -> diffusers names, key for key.

The rename table is written from the official module tree (spec §2, "Key mapping"): ordered rules, the
first matching prefix rule picks the top-level module, then block-internal substrings are renamed. Keys
that carry no weights (`pos_embedder.*`, `accum_*`, `*_extra_state`) are dropped; any other key that no
rule covers is an error, never silently skipped. The diffusers conversion script rejects the AC model's 8
action keys, hence this module.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch

from foresight_pl.backbones.checkpoints import check_state_dict
from foresight_pl.errors import CheckpointError

# Top-level official prefix -> diffusers prefix (first match wins).
TOP_LEVEL: list[tuple[str, str]] = [
    ("x_embedder.proj.1.", "patch_embed.proj."),
    ("t_embedder.1.", "time_embed.t_embedder."),
    ("t_embedding_norm.", "time_embed.norm."),
    ("final_layer.adaln_modulation.1.", "norm_out.linear_1."),
    ("final_layer.adaln_modulation.2.", "norm_out.linear_2."),
    ("final_layer.linear.", "proj_out."),
    ("action_embedder_B_D.", "time_embed.action_embedder_B_D."),
    ("action_embedder_B_3D.", "time_embed.action_embedder_B_3D."),
    ("crossattn_proj.", "crossattn_proj."),
]

# Inside `blocks.N.` (applied in order: the AdaLN names contain `cross_attn` / `mlp` themselves).
IN_BLOCK: list[tuple[str, str]] = [
    ("adaln_modulation_self_attn.1.", "norm1.linear_1."),
    ("adaln_modulation_self_attn.2.", "norm1.linear_2."),
    ("adaln_modulation_cross_attn.1.", "norm2.linear_1."),
    ("adaln_modulation_cross_attn.2.", "norm2.linear_2."),
    ("adaln_modulation_mlp.1.", "norm3.linear_1."),
    ("adaln_modulation_mlp.2.", "norm3.linear_2."),
    ("self_attn.", "attn1."),
    ("cross_attn.", "attn2."),
    ("q_proj.", "to_q."),
    ("k_proj.", "to_k."),
    ("v_proj.", "to_v."),
    ("output_proj.", "to_out.0."),
    ("q_norm.", "norm_q."),
    ("k_norm.", "norm_k."),
    ("mlp.layer1.", "ff.net.0.proj."),
    ("mlp.layer2.", "ff.net.2."),
]

_DROP = re.compile(r"(^pos_embedder\.|^accum_|_extra_state$)")
_BLOCK = re.compile(r"^blocks\.(\d+)\.(.*)$")

ACTION_FC1 = "net.action_embedder_B_D.fc1.weight"


def official_to_diffusers_key(key: str) -> str | None:
    """One official key (with or without `net.`) -> its diffusers name; None for weightless keys."""
    key = key.removeprefix("net.")
    if _DROP.search(key):
        return None
    block = _BLOCK.match(key)
    if block:
        rest = block.group(2)
        for old, new in IN_BLOCK:
            rest = rest.replace(old, new)
        return f"transformer_blocks.{block.group(1)}.{rest}"
    for old, new in TOP_LEVEL:
        if key.startswith(old):
            return new + key[len(old) :]
    raise KeyError(key)


def convert_state_dict(official: dict[str, torch.Tensor], where: str = "checkpoint") -> dict[str, torch.Tensor]:
    """Official `net.*` tensors -> diffusers-named tensors of the AC DiT (weightless keys dropped)."""
    out: dict[str, torch.Tensor] = {}
    unknown = []
    for key, value in official.items():
        try:
            new = official_to_diffusers_key(key)
        except KeyError:
            unknown.append(key)
            continue
        if new is None:
            continue
        if new in out:
            raise CheckpointError(f"{where}: two official keys map to the diffusers key {new!r}")
        out[new] = value
    if unknown:
        raise CheckpointError(
            f"{where}: {len(unknown)} key(s) match no rule of the Cosmos rename table, e.g. {unknown[:5]}; "
            "is this a Cosmos-Predict2.5 (AC) DiT checkpoint?"
        )
    return out


def detect_variant(official: dict[str, torch.Tensor], *, action_dim: int, chunk_len: int, per_latent: int) -> str:
    """ "chunk" or "global" from the in-width of action fc1 (28 = 4x7 chunk, 84 = 12x7 global for the release)."""
    w = official.get(ACTION_FC1, official.get(ACTION_FC1.removeprefix("net.")))
    if w is None:
        raise CheckpointError(f"no {ACTION_FC1} in the checkpoint: this is not an action-conditioned (AC) model")
    width = int(w.shape[1])
    if width == per_latent * action_dim:
        return "chunk"
    if width == chunk_len * action_dim:
        return "global"
    raise CheckpointError(
        f"action fc1 takes {width} inputs; expected {per_latent * action_dim} (chunk variant: actions_per_latent "
        f"{per_latent} x action_dim {action_dim}) or {chunk_len * action_dim} (global: chunk_len {chunk_len} x "
        f"action_dim {action_dim})"
    )


def read_official(path: str | Path) -> dict[str, torch.Tensor]:
    """The flat tensor dict of an official `*_ema_bf16.pt` (memory-mapped; `model`/`state_dict` wrappers unwrapped)."""
    try:
        obj = torch.load(str(path), map_location="cpu", mmap=True, weights_only=True)
    except (OSError, RuntimeError) as err:
        raise CheckpointError(f"cannot read Cosmos checkpoint {path}: {err}") from err
    for key in ("model", "state_dict"):
        if isinstance(obj, dict) and key in obj and isinstance(obj[key], dict):
            obj = obj[key]
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path}: expected a dict of tensors, found {type(obj).__name__}")
    return obj


def load_into_dit(dit: torch.nn.Module, converted: dict[str, torch.Tensor], where: str, assign: bool = False) -> None:
    """Strict load with an error naming missing, unexpected and mis-shaped keys."""
    check_state_dict(dit, converted, where, "configured Cosmos DiT")
    dit.load_state_dict(converted, strict=True, assign=assign)
