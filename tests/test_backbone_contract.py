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


class _NoisyStochastic(_Leaky):
    """A 'stochastic' backbone that draws fresh global-RNG noise on every call (breaks online == offline)."""

    stochastic = True

    def predict(self, tokens, chunks, states=None, *, generator=None):
        noise = torch.randn(tokens.shape, generator=generator)
        return tokens + self.head(chunks[:, :, 0])[:, :, None] + 0.1 * noise


def test_contract_catches_a_stochastic_predictor_without_a_fixed_seed():
    # Fresh noise per call shows up as soon as the same inputs are predicted twice (raw vs preprocessed frames).
    with pytest.raises(AssertionError, match=r"raw uint8 frames differ|without a generator is not reproducible"):
        check_backbone_contract(_NoisyStochastic())


class _FrozenEverything(_Leaky):
    """Declares no trainable parameter group: nothing would train."""

    def parameter_groups(self):
        return []


def test_contract_catches_a_backbone_with_nothing_to_train():
    with pytest.raises(AssertionError, match=r"parameter_groups\(\) is empty"):
        check_backbone_contract(_FrozenEverything())


class _BadWorker(_Leaky):
    """A worker preprocessor that disagrees with preprocess (e.g. forgets to scale to [0, 1])."""

    def worker_preprocessor(self):
        return lambda frames: torch.from_numpy(frames).permute(0, 3, 1, 2).float()


def test_contract_catches_a_worker_preprocessor_that_differs_from_preprocess():
    with pytest.raises(AssertionError, match="worker_preprocessor differs"):
        check_backbone_contract(_BadWorker())
