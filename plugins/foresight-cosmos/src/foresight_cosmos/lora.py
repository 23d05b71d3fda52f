"""LoRA adapters on the Cosmos DiT through peft (diffusers' PeftAdapterMixin), spec §3.5.

Default targets are the diffusers names of the official `q_proj, k_proj, v_proj, output_proj,
mlp.layer1, mlp.layer2` (suffix match: self- and cross-attention), rank 32, alpha 32.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

DEFAULT_TARGETS = ("to_q", "to_k", "to_v", "to_out.0", "ff.net.0.proj", "ff.net.2")


def add_lora(dit: nn.Module, *, rank: int, alpha: float, targets: tuple[str, ...] | list[str]) -> None:
    """Freeze the DiT and add one LoRA adapter (B initialised to zero: the output is unchanged at first)."""
    from peft import LoraConfig

    dit.requires_grad_(False)
    dit.add_adapter(LoraConfig(r=rank, lora_alpha=alpha, target_modules=list(targets), init_lora_weights=True))


def lora_parameter_count(dit: nn.Module) -> int:
    """Number of LoRA parameters: r * (in + out) summed over the adapted Linear layers."""
    return sum(p.numel() for n, p in dit.named_parameters() if "lora_" in n)


def lora_state_dict(dit: nn.Module) -> dict[str, torch.Tensor]:
    """The adapter tensors (peft names, adapter name stripped)."""
    from peft import get_peft_model_state_dict

    return {k: v.detach().cpu().contiguous() for k, v in get_peft_model_state_dict(dit).items()}


def save_lora(dit: nn.Module, path: str | Path) -> None:
    """Write the adapter tensors to a safetensors file."""
    from safetensors.torch import save_file

    save_file(lora_state_dict(dit), str(path))


def load_lora(dit: nn.Module, path: str | Path) -> None:
    """Load adapter tensors saved by :func:`save_lora` into a DiT that has the same adapter; every key must match."""
    from peft import set_peft_model_state_dict
    from safetensors.torch import load_file

    from foresight_pl.errors import CheckpointError

    state = load_file(str(path))
    result = set_peft_model_state_dict(dit, state)
    unexpected = list(getattr(result, "unexpected_keys", []) or [])
    missing = [k for k in (getattr(result, "missing_keys", []) or []) if "lora_" in k]
    if unexpected or missing:
        raise CheckpointError(
            f"LoRA file {path} does not match the adapter: missing {missing[:5]}, unexpected {unexpected[:5]}"
        )
