"""Official LeWM checkpoints: `*_weights.ckpt` state dicts load by a rename table; pickled `*_object.ckpt` are refused.

The official layout (spec §2): ``model.encoder.*`` is a Hugging Face ViT (either naming: transformers 4's
``encoder.layer.i.attention.attention.query`` or 5's ``layers.i.attention.q_proj``), ``model.projector.*`` and
``model.pred_proj.*`` are MLPs ``net.{0: Linear, 1: BatchNorm1d, 3: Linear}``, ``model.action_encoder.*`` is
``patch_embed`` (Conv1d) + ``embed.{0, 2}``, ``model.predictor.*`` is ``pos_embedding`` +
``transformer.{input_proj, cond_proj, output_proj, norm, layers.i.{attn.{norm, to_qkv, to_out.0},
mlp.net.{0, 1, 4}, adaLN_modulation.1}}``.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from foresight_pl.backbones.checkpoints import load_into
from foresight_pl.errors import CheckpointError

# (official pattern, our name) after the leading "model." is stripped; first match wins.
RENAMES: tuple[tuple[str, str], ...] = (
    (r"^encoder\.embeddings\.cls_token$", "encoder.vit.cls_token"),
    (r"^encoder\.embeddings\.position_embeddings$", "encoder.vit.pos_embed"),
    (r"^encoder\.embeddings\.patch_embeddings\.projection\.", "encoder.vit.patch_embed."),
    (r"^encoder\.encoder\.layer\.(\d+)\.layernorm_before\.", r"encoder.vit.blocks.\1.norm1."),
    (r"^encoder\.encoder\.layer\.(\d+)\.attention\.attention\.query\.", r"encoder.vit.blocks.\1.q."),
    (r"^encoder\.encoder\.layer\.(\d+)\.attention\.attention\.key\.", r"encoder.vit.blocks.\1.k."),
    (r"^encoder\.encoder\.layer\.(\d+)\.attention\.attention\.value\.", r"encoder.vit.blocks.\1.v."),
    (r"^encoder\.encoder\.layer\.(\d+)\.attention\.output\.dense\.", r"encoder.vit.blocks.\1.proj."),
    (r"^encoder\.encoder\.layer\.(\d+)\.layernorm_after\.", r"encoder.vit.blocks.\1.norm2."),
    (r"^encoder\.encoder\.layer\.(\d+)\.intermediate\.dense\.", r"encoder.vit.blocks.\1.fc1."),
    (r"^encoder\.encoder\.layer\.(\d+)\.output\.dense\.", r"encoder.vit.blocks.\1.fc2."),
    # transformers >= 5 names the same layers differently (what the official code's models hold today).
    (r"^encoder\.layers\.(\d+)\.layernorm_before\.", r"encoder.vit.blocks.\1.norm1."),
    (r"^encoder\.layers\.(\d+)\.attention\.q_proj\.", r"encoder.vit.blocks.\1.q."),
    (r"^encoder\.layers\.(\d+)\.attention\.k_proj\.", r"encoder.vit.blocks.\1.k."),
    (r"^encoder\.layers\.(\d+)\.attention\.v_proj\.", r"encoder.vit.blocks.\1.v."),
    (r"^encoder\.layers\.(\d+)\.attention\.o_proj\.", r"encoder.vit.blocks.\1.proj."),
    (r"^encoder\.layers\.(\d+)\.layernorm_after\.", r"encoder.vit.blocks.\1.norm2."),
    (r"^encoder\.layers\.(\d+)\.mlp\.fc1\.", r"encoder.vit.blocks.\1.fc1."),
    (r"^encoder\.layers\.(\d+)\.mlp\.fc2\.", r"encoder.vit.blocks.\1.fc2."),
    (r"^encoder\.layernorm\.", "encoder.vit.norm."),
    (r"^projector\.net\.0\.", "encoder.projector.fc1."),
    (r"^projector\.net\.1\.", "encoder.projector.bn."),
    (r"^projector\.net\.3\.", "encoder.projector.fc2."),
    (r"^pred_proj\.net\.0\.", "pred_proj.fc1."),
    (r"^pred_proj\.net\.1\.", "pred_proj.bn."),
    (r"^pred_proj\.net\.3\.", "pred_proj.fc2."),
    (r"^action_encoder\.patch_embed\.", "action_encoder.conv."),
    (r"^action_encoder\.embed\.0\.", "action_encoder.fc1."),
    (r"^action_encoder\.embed\.2\.", "action_encoder.fc2."),
    (r"^predictor\.pos_embedding$", "predictor.pos_embed"),
    (r"^predictor\.transformer\.(input_proj|cond_proj|output_proj|norm)\.", r"predictor.\1."),
    (r"^predictor\.transformer\.layers\.(\d+)\.attn\.norm\.", r"predictor.blocks.\1.attn_norm."),
    (r"^predictor\.transformer\.layers\.(\d+)\.attn\.to_qkv\.", r"predictor.blocks.\1.qkv."),
    (r"^predictor\.transformer\.layers\.(\d+)\.attn\.to_out\.0\.", r"predictor.blocks.\1.attn_out."),
    (r"^predictor\.transformer\.layers\.(\d+)\.mlp\.net\.0\.", r"predictor.blocks.\1.mlp_norm."),
    (r"^predictor\.transformer\.layers\.(\d+)\.mlp\.net\.1\.", r"predictor.blocks.\1.fc1."),
    (r"^predictor\.transformer\.layers\.(\d+)\.mlp\.net\.4\.", r"predictor.blocks.\1.fc2."),
    (r"^predictor\.transformer\.layers\.(\d+)\.adaLN_modulation\.1\.", r"predictor.blocks.\1.modulation."),
)
# Entries with no weights in our model: SIGReg's constant buffers and the ViT's unused pooler.
DROPPED = (r"^sigreg\.", r"^encoder\.pooler\.")


def rename_official(state: Mapping[str, torch.Tensor], where: str) -> dict[str, torch.Tensor]:
    """Official key names -> LeWMBackbone's (state-dict names); CheckpointError naming unknown keys."""
    out: dict[str, torch.Tensor] = {}
    unknown = []
    for key, value in state.items():
        name = key[len("model.") :] if key.startswith("model.") else key
        if any(re.match(p, name) for p in DROPPED):
            continue
        for pattern, repl in RENAMES:
            if re.match(pattern, name):
                out[re.sub(pattern, repl, name)] = value
                break
        else:
            unknown.append(key)
    if unknown:
        raise CheckpointError(
            f"{where}: {len(unknown)} key(s) are not in the official LeWM layout (model.encoder / projector / "
            f"action_encoder / predictor / pred_proj), e.g. {unknown[:5]}"
        )
    return out


def read_official_state(path: str | Path) -> dict[str, torch.Tensor]:
    """The tensors of an official ``*_weights.ckpt`` (Lightning ``state_dict``, or a bare state dict), weights_only."""
    from foresight_pl.io.checkpoints import safe_load

    where = f"LeWM checkpoint {str(path)!r}"
    if Path(path).name.endswith("_object.ckpt"):
        raise CheckpointError(
            f"{where} is a pickled module (*_object.ckpt): unpickling it can run arbitrary code, and foresight "
            "loads only state dicts with weights_only=True; pass the matching *_weights.ckpt"
        )
    try:
        obj = safe_load(path, "LeWM checkpoint")
    except CheckpointError as err:
        if "weights_only" in str(err) or "global" in str(err).lower():
            raise CheckpointError(
                f"{where} holds pickled Python objects, not a state dict: foresight loads checkpoints with "
                "weights_only=True (no code runs); pass the official *_weights.ckpt"
            ) from None
        raise
    state = obj.get("state_dict", obj) if isinstance(obj, Mapping) else None
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(
            f"{where}: expected a state dict of tensors (or a Lightning 'state_dict'), found {type(obj).__name__}"
        )
    return dict(state)


def load_official_weights(model: nn.Module, path: str | Path) -> None:
    """Load an official ``*_weights.ckpt`` into a LeWMBackbone of the same sizes, strictly (CheckpointError)."""
    state = rename_official(read_official_state(path), f"LeWM checkpoint {str(path)!r}")
    load_into(model, state, path, "LeWM (official weights)")
