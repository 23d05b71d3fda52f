"""Per-step MLP head: every policy call is scored on its own features (paper appendix, "MLP")."""

from __future__ import annotations

import torch
from torch import nn

from foresight_pl.detectors._checks import positive_int, probability
from foresight_pl.detectors.base import CallCountHead


class MLPHead(CallCountHead):
    """Linear → ReLU → Dropout → … → Linear(1), applied to each step independently: (B, T, D) -> (B, T).

    ``num_layers`` counts the Linear layers (the paper's 2: Linear(D, 256), ReLU, Linear(256, 1)).
    """

    name = "mlp"

    def __init__(self, input_dim: int, hidden_dim: int = 256, num_layers: int = 2, dropout: float = 0.1) -> None:
        super().__init__()
        self.input_dim = positive_int(self.name, "input_dim", input_dim)
        self.hidden_dim = positive_int(self.name, "hidden_dim", hidden_dim)
        self.num_layers = positive_int(self.name, "num_layers", num_layers)
        self.dropout = probability(self.name, "dropout", dropout)
        layers: list[nn.Module] = []
        width = self.input_dim
        for _ in range(self.num_layers - 1):
            layers += [nn.Linear(width, self.hidden_dim), nn.ReLU(), nn.Dropout(self.dropout)]
            width = self.hidden_dim
        layers.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Per-step failure logits: (B, T, D), mask (B, T) bool -> (B, T)."""
        self.check_input(x, mask)
        return self.net(x).squeeze(-1)

    def step(self, x_t: torch.Tensor, state: int) -> tuple[torch.Tensor, int]:
        """One call: (B, D), calls seen -> logits (B,), calls seen + 1."""
        self.check_step_input(x_t)
        return self.net(x_t).squeeze(-1), state + 1
