"""Optimiser maths of the predictor: linear warm-up then cosine LR factor, AdamW weight-decay groups."""

from __future__ import annotations

import math
from typing import Any

from torch import nn


def warmup_cosine_factor(
    step: int, *, warmup_steps: int, total_steps: int, start_factor: float, final_factor: float = 0.0
) -> float:
    """LR multiplier at optimiser step `step` (0-based): linear start_factor -> 1 over `warmup_steps`,
    then half a cosine from 1 down to `final_factor` at `total_steps` (held there afterwards)."""
    if warmup_steps > 0 and step < warmup_steps:
        return start_factor + (1.0 - start_factor) * step / warmup_steps
    decay_steps = max(1, total_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / decay_steps)
    return final_factor + (1.0 - final_factor) * 0.5 * (1.0 + math.cos(math.pi * progress))


def weight_decay_groups(module: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """Two AdamW groups of `module`'s trainable parameters: weight decay on weight matrices, none on biases
    and 1-D tensors (norms), by timm's rule (``timm.optim.param_groups_weight_decay``).

    Frozen parameters (requires_grad False) are left out. Each group carries a "name" and the
    parameter "names" so tests and logs can check the split (timm's groups hold only the tensors).
    """
    # timm is imported here, not at module level: it costs ~2 s of imports that only an optimiser needs.
    from timm.optim import param_groups_weight_decay

    names = {id(p): n for n, p in module.named_parameters()}
    split: dict[str, list[nn.Parameter]] = {"decay": [], "no_decay": []}
    for group in param_groups_weight_decay(module, weight_decay):
        split["decay" if group["weight_decay"] else "no_decay"].extend(group["params"])
    return [
        {"name": name, "params": params, "names": [names[id(p)] for p in params],
         "weight_decay": weight_decay if name == "decay" else 0.0}
        for name, params in split.items()
    ]  # fmt: skip


class ScheduleFactor:
    """Picklable LambdaLR function (a lambda would break checkpoint pickling of the scheduler state)."""

    def __init__(self, warmup: int, total: int, start_factor: float, final_factor: float) -> None:
        self.warmup, self.total = warmup, total
        self.start_factor, self.final_factor = start_factor, final_factor

    def __call__(self, step: int) -> float:
        return warmup_cosine_factor(
            step,
            warmup_steps=self.warmup,
            total_steps=self.total,
            start_factor=self.start_factor,
            final_factor=self.final_factor,
        )
