"""Contract tests every registered detector head must pass, plus checks of the built-in heads."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from foresight_pl.detectors.base import DetectorHead
from foresight_pl.detectors.transformer import TransformerHead, sinusoidal_positions
from foresight_pl.errors import ConfigError, DataError
from foresight_pl.registry import DETECTORS

D = 12
HEADS = DETECTORS.names()


pytestmark = pytest.mark.usefixtures("one_thread")  # conftest: one torch thread per module


def make(name: str, **kw) -> DetectorHead:
    torch.manual_seed(0)
    return DETECTORS.create(name, input_dim=D, **kw).eval()


def test_builtins_registered() -> None:
    assert {"mlp", "lstm", "transformer"} <= set(HEADS)


@pytest.mark.parametrize("name", HEADS)
def test_is_detector_head_with_logits_shape(name: str) -> None:
    head = make(name)
    assert isinstance(head, DetectorHead)
    x = torch.randn(3, 7, D)
    out = head(x, torch.ones(3, 7, dtype=torch.bool))
    assert out.shape == (3, 7)
    assert torch.isfinite(out).all()
    s = head.scores(x)
    assert ((s >= 0) & (s <= 1)).all()


@pytest.mark.parametrize("name", HEADS)
def test_causal_scores_up_to_t_ignore_later_inputs(name: str) -> None:
    head = make(name)
    x = torch.randn(2, 20, D)
    with torch.no_grad():
        base = head(x)
        for t in (0, 5, 13):
            y = x.clone()
            y[:, t + 1 :] = torch.randn_like(y[:, t + 1 :]) * 10
            changed = head(y)
            torch.testing.assert_close(changed[:, : t + 1], base[:, : t + 1], atol=1e-6, rtol=0)
            # Sanity of the test itself: later scores do move.
            assert (changed[:, t + 1 :] - base[:, t + 1 :]).abs().max() > 1e-4


@pytest.mark.parametrize("name", HEADS)
def test_padding_never_changes_real_steps(name: str) -> None:
    head = make(name)
    lengths = [9, 4, 1]
    episodes = [torch.randn(n, D) for n in lengths]
    batch = torch.randn(3, 9, D) * 100  # garbage in the padded slots
    mask = torch.zeros(3, 9, dtype=torch.bool)
    for i, e in enumerate(episodes):
        batch[i, : len(e)] = e
        mask[i, : len(e)] = True
    with torch.no_grad():
        padded = head(batch, mask)
        for i, e in enumerate(episodes):
            alone = head(e[None])[0]
            torch.testing.assert_close(padded[i, : len(e)], alone, atol=1e-6, rtol=0)


@pytest.mark.parametrize("name", HEADS)
def test_step_equals_forward(name: str) -> None:
    head = make(name)
    x = torch.randn(2, 70, D)  # > 64 calls: the transformer's KV cache has to grow once
    with torch.no_grad():
        full = head(x)
        state = head.init_state(2, device="cpu", dtype=torch.float32)
        steps = []
        for t in range(x.shape[1]):
            logit, state = head.step(x[:, t], state)
            assert logit.shape == (2,)
            steps.append(logit)
    torch.testing.assert_close(torch.stack(steps, 1), full, atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", HEADS)
def test_wrong_width_and_bad_mask_raise(name: str) -> None:
    head = make(name)
    with pytest.raises(DataError, match=rf"width {D}.*found width 5"):
        head(torch.randn(2, 3, 5))
    with pytest.raises(DataError, match=r"shape \(B, T, D=12\)"):
        head(torch.randn(3, D))
    with pytest.raises(DataError, match=r"right-padded.*rows \[1\]"):
        head(torch.randn(2, 3, D), torch.tensor([[1, 1, 1], [0, 1, 1]], dtype=torch.bool))
    with pytest.raises(DataError, match="bool mask"):
        head(torch.randn(2, 3, D), torch.ones(2, 3))
    state = head.init_state(2)
    with pytest.raises(DataError, match=rf"\(B, {D}\).*found shape \(2, 5\)"):
        head.step(torch.randn(2, 5), state)
    # The failed step left the state usable.
    logit, _ = head.step(torch.randn(2, D), state)
    assert logit.shape == (2,)


@pytest.mark.parametrize("name", HEADS)
def test_trains_gradients_reach_every_parameter(name: str) -> None:
    head = make(name).train()
    loss = head(torch.randn(4, 6, D)).square().mean()
    loss.backward()
    for pname, p in head.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), pname


def test_paper_hyper_parameters_are_defaults() -> None:
    mlp, lstm, tr = make("mlp"), make("lstm"), make("transformer")
    linears = [m for m in mlp.net if isinstance(m, nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(D, 256), (256, 1)]
    assert mlp.dropout == 0.1
    assert lstm.lstm.num_layers == 2 and lstm.lstm.hidden_size == 256 and lstm.lstm.dropout == 0.1
    assert len(tr.blocks) == 2 and tr.num_heads == 4 and tr.hidden_dim == 256
    assert tr.blocks[0].ff[0].out_features == 1024 and tr.dropout == 0.1


def test_bad_constructor_arguments() -> None:
    with pytest.raises(ConfigError, match="input_dim must be a positive integer, found 0"):
        DETECTORS.create("mlp", input_dim=0)
    with pytest.raises(ConfigError, match="dropout must be in"):
        DETECTORS.create("lstm", input_dim=4, dropout=1.5)
    with pytest.raises(ConfigError, match="hidden_dim=30, num_heads=4"):
        DETECTORS.create("transformer", input_dim=4, hidden_dim=30)


def test_sinusoidal_positions_formula() -> None:
    pe = sinusoidal_positions(torch.arange(50), 16)
    for pos in (0, 7, 49):
        for i in range(8):
            angle = pos / 10000 ** (2 * i / 16)
            assert pe[pos, 2 * i].item() == pytest.approx(math.sin(angle), abs=1e-5)
            assert pe[pos, 2 * i + 1].item() == pytest.approx(math.cos(angle), abs=1e-5)


def test_transformer_matches_torch_pre_norm_encoder_layers() -> None:
    """Independent reference: torch's own pre-norm TransformerEncoderLayer with the same weights."""
    head = make("transformer", hidden_dim=32, num_heads=4, ff_dim=64)
    assert isinstance(head, TransformerHead)
    refs = []
    for block in head.blocks:
        ref = nn.TransformerEncoderLayer(32, 4, 64, dropout=0.1, batch_first=True, norm_first=True)
        with torch.no_grad():
            ref.self_attn.in_proj_weight.copy_(block.attn.qkv.weight)
            ref.self_attn.in_proj_bias.copy_(block.attn.qkv.bias)
            ref.self_attn.out_proj.weight.copy_(block.attn.proj.weight)
            ref.self_attn.out_proj.bias.copy_(block.attn.proj.bias)
            ref.linear1.load_state_dict(block.ff[0].state_dict())
            ref.linear2.load_state_dict(block.ff[3].state_dict())
            ref.norm1.load_state_dict(block.norm1.state_dict())
            ref.norm2.load_state_dict(block.norm2.state_dict())
        refs.append(ref.eval())
    x = torch.randn(2, 11, D)
    causal = nn.Transformer.generate_square_subsequent_mask(11)
    with torch.no_grad():
        h = head.input_proj(x) + sinusoidal_positions(torch.arange(11), 32)[None]
        for ref in refs:
            h = ref(h, src_mask=causal, is_causal=True)
        expected = head.out(head.final_norm(h)).squeeze(-1)
        torch.testing.assert_close(head(x), expected, atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", HEADS)
def test_registered_head_meets_the_reusable_contract(name: str) -> None:
    from foresight_pl.testing import check_head_contract

    check_head_contract(lambda input_dim: DETECTORS.create(name, input_dim=input_dim))


class _PeekingHead(DetectorHead):
    """A deliberately broken head: the logit at t also sees step t+1."""

    name = "peek"

    def __init__(self, input_dim: int) -> None:
        super().__init__()
        self.input_dim = input_dim
        self.lin = nn.Linear(input_dim, 1)

    def forward(self, x, mask=None):
        self.check_input(x, mask)
        return self.lin(x + torch.roll(x, -1, dims=1)).squeeze(-1)

    def init_state(self, batch_size, device=None, dtype=None):
        return None

    def step(self, x_t, state):
        self.check_step_input(x_t)
        return self.lin(x_t).squeeze(-1), state


def test_head_contract_catches_a_non_causal_head() -> None:
    from foresight_pl.testing import check_head_contract

    with pytest.raises(AssertionError, match="logit at step 0 changed"):
        check_head_contract(_PeekingHead)
