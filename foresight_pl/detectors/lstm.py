"""Recurrent head: a stacked LSTM over the episode so far (paper appendix, "LSTM")."""

from __future__ import annotations

import torch
from torch import nn

from foresight_pl.detectors._checks import positive_int, probability
from foresight_pl.detectors.base import DetectorHead

LSTMState = tuple[torch.Tensor, torch.Tensor]


class LSTMHead(DetectorHead):
    """LSTM(D → hidden, num_layers, dropout between layers) → Dropout → Linear(1): (B, T, D) -> (B, T).

    Causal by construction (a forward-only LSTM); with right padding the padded steps come after
    every real step, so they cannot reach real steps' outputs.
    """

    name = "lstm"

    def __init__(self, input_dim: int, hidden_dim: int = 256, num_layers: int = 2, dropout: float = 0.1) -> None:
        super().__init__()
        self.input_dim = positive_int(self.name, "input_dim", input_dim)
        self.hidden_dim = positive_int(self.name, "hidden_dim", hidden_dim)
        self.num_layers = positive_int(self.name, "num_layers", num_layers)
        self.dropout = probability(self.name, "dropout", dropout)
        # nn.LSTM's own dropout acts between layers only (and warns for one layer), so pass 0 then.
        self.lstm = nn.LSTM(
            self.input_dim,
            self.hidden_dim,
            num_layers=self.num_layers,
            batch_first=True,
            dropout=self.dropout if self.num_layers > 1 else 0.0,
        )
        self.out_dropout = nn.Dropout(self.dropout)
        self.out = nn.Linear(self.hidden_dim, 1)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Per-step failure logits: (B, T, D), mask (B, T) bool -> (B, T)."""
        self.check_input(x, mask)
        hidden, _ = self.lstm(x)
        return self.out(self.out_dropout(hidden)).squeeze(-1)

    def init_state(
        self, batch_size: int, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> LSTMState:
        """Zero (h, c), each (num_layers, B, hidden) — the state nn.LSTM starts from."""
        ref = self.out.weight
        shape = (self.num_layers, batch_size, self.hidden_dim)
        h = torch.zeros(shape, device=device or ref.device, dtype=dtype or ref.dtype)
        return h, torch.zeros_like(h)

    def step(self, x_t: torch.Tensor, state: LSTMState) -> tuple[torch.Tensor, LSTMState]:
        """One call: (B, D), (h, c) -> logits (B,), new (h, c)."""
        self.check_step_input(x_t)
        hidden, new_state = self.lstm(x_t[:, None, :], state)
        return self.out(self.out_dropout(hidden[:, 0])).squeeze(-1), new_state
