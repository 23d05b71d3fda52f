"""Every registered backbone (built in or plugin) meets the Backbone contract on its tiny test config."""

from __future__ import annotations

import pytest
import torch

from foresight_pl.backbones.base import Backbone
from foresight_pl.registry import BACKBONES
from foresight_pl.testing import check_backbone_contract


@pytest.mark.parametrize("name", BACKBONES.names())
def test_registered_backbone_meets_contract(name):
    torch.manual_seed(0)
    backbone = BACKBONES.get(name).tiny_for_tests()
    leaks = check_backbone_contract(backbone)
    assert leaks and max(leaks.values()) <= 1e-5


class _Leaky(Backbone):
    """A deliberately broken backbone: its prediction at step k peeks at the chunk of step k+1."""

    def __init__(self) -> None:
        super().__init__()
        self.feature_dim, self.action_dim, self.chunk_len, self.state_dim = 4, 2, 1, None
        self.context_len, self.image_size, self.tokens_per_frame = 3, (8, 8), 1
        self.encoder = torch.nn.Linear(3, 4).requires_grad_(False)
        self.head = torch.nn.Linear(2, 4)

    def train(self, mode=True):
        super().train(mode)
        self.encoder.eval()
        return self

    def encode(self, frames):
        return self.encoder(frames.mean(dim=(-1, -2)))[:, :, None]

    def predict(self, tokens, chunks, states=None):
        nxt = torch.roll(chunks[:, :, 0], shifts=-1, dims=1)  # step k sees chunk k+1
        return tokens + self.head(chunks[:, :, 0] + nxt)[:, :, None]


def test_contract_catches_a_non_causal_backbone():
    with pytest.raises(AssertionError, match="predict of step 0 changed"):
        check_backbone_contract(_Leaky())


def test_contract_catches_an_encoder_with_gradients():
    bb = _Leaky()
    bb.encoder.requires_grad_(True)
    with pytest.raises(AssertionError, match="encoder parameters require grad"):
        check_backbone_contract(bb)
