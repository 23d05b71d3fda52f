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


def _predictor_inits() -> tuple[str, ...]:
    """Every predictor_init VJEPA2Backbone ships (the Literal of its signature)."""
    import typing

    from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone

    inits = typing.get_args(typing.get_type_hints(VJEPA2Backbone.__init__)["predictor_init"])
    assert set(inits) >= {"random", "copy_last"}
    return inits


@pytest.mark.parametrize("init", _predictor_inits())
def test_every_shipped_predictor_init_meets_the_contract(init):
    from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone

    torch.manual_seed(0)
    # copy_last needs the predictor as wide as the encoder (96, 3 heads), as configs/predictor/cpu_small.yaml has it
    wide = {"predictor_width": 96, "predictor_heads": 3} if init == "copy_last" else {}
    bb = VJEPA2Backbone(preset="tiny", predictor_preset="tiny", action_dim=4, chunk_len=3, use_state=True,
                        state_dim=5, context_len=4, predictor_init=init, **wide)  # fmt: skip
    before = {k: v.clone() for k, v in bb.state_dict().items()}
    leaks = check_backbone_contract(bb)
    assert leaks and max(leaks.values()) <= 1e-5
    # the one gradient step the check may take is undone: the caller's weights are unchanged
    assert all(torch.equal(v, before[k]) for k, v in bb.state_dict().items())


class _CopyLast(_Leaky):
    """Predicts the last frame plus a zero-initialised read-out of the chunk: blind to the chunk until trained."""

    def __init__(self) -> None:
        super().__init__()
        torch.nn.init.zeros_(self.head.weight)
        torch.nn.init.zeros_(self.head.bias)

    def predict(self, tokens, chunks, states=None):
        return tokens + self.head(torch.tanh(chunks[:, :, 0]))[:, :, None]


class _Blind(_Leaky):
    """Never reads its chunks (its trainable part sees only the tokens): not action-conditioned at all."""

    def predict(self, tokens, chunks, states=None):
        return tokens + self.head.weight.sum() * 0 + self.head(torch.zeros_like(chunks[:, :, 0]))[:, :, None]


def test_a_predictor_blind_to_the_chunk_only_at_init_passes_and_one_that_never_sees_it_fails():
    bb = _CopyLast()
    moved = bb.predict(torch.zeros(1, 2, 1, 4), torch.ones(1, 2, 1, 2))
    assert torch.equal(moved, torch.zeros(1, 2, 1, 4))  # at init the chunk changes nothing
    check_backbone_contract(bb)
    with pytest.raises(AssertionError, match="ignores chunk 0, also after one gradient step"):
        check_backbone_contract(_Blind())
    check_backbone_contract(_Blind(), chunk_sensitivity=False)  # the explicit waiver


class _WithStates(_Leaky):
    """A plugin-style backbone that declares states (state_dim) and reads them, with no `use_state` attribute."""

    def __init__(self, action_dim: int = 2, chunk_len: int = 1) -> None:
        super().__init__()
        self.action_dim, self.chunk_len, self.state_dim = action_dim, chunk_len, 3
        self.head = torch.nn.Linear(action_dim + 3, 4)

    def predict(self, tokens, chunks, states=None):
        return tokens + self.head(torch.cat([chunks[:, :, 0], states], -1))[:, :, None]


def test_a_backbone_that_declares_states_but_gets_none_is_an_error(tiny_rollouts):
    from types import SimpleNamespace

    from foresight_pl.backbones.base import check_states
    from foresight_pl.data.schema import ShardIndex
    from foresight_pl.errors import ConfigError
    from foresight_pl.predictor.datamodule import RolloutDataModule
    from foresight_pl.predictor.module import ACPredictorModule

    assert not hasattr(_WithStates(), "use_state")  # the declaration is state_dim alone
    index = ShardIndex.from_path(tiny_rollouts)
    module = ACPredictorModule(_WithStates(index.action_dim, index.chunk_len))
    # before any step: the data module would not load states (the trainer stands in for its one attribute)
    module._trainer = SimpleNamespace(datamodule=RolloutDataModule(str(tiny_rollouts), use_state=False))
    with pytest.raises(ConfigError, match=r"declares state_dim=3.*set data.init_args.use_state: true"):
        module.setup("fit")
    module._trainer = SimpleNamespace(datamodule=RolloutDataModule(str(tiny_rollouts), use_state=True))
    module.setup("fit")  # states loaded: fine
    module._trainer = None
    # ... and in the step itself (a token cache, a hand-made loader): no silent training without states
    tokens, chunks = torch.randn(2, 3, 1, 4), torch.randn(2, 3, index.chunk_len, index.action_dim)
    with pytest.raises(ConfigError, match="predictor training: _WithStates declares state_dim=3"):
        module.losses({"tokens": tokens, "chunks": chunks, "states": None})
    out, _ = module.losses({"tokens": tokens, "chunks": chunks, "states": torch.randn(2, 3, 3)})
    assert torch.isfinite(out["loss"])
    with pytest.raises(ConfigError, match="feature extraction"):
        check_states(_WithStates(), None, "feature extraction")
    check_states(_Leaky(), None, "feature extraction")  # state_dim None: states not needed


def test_training_losses_has_one_signature_in_code_and_docs():
    import inspect
    import re
    from pathlib import Path

    sig = inspect.signature(Backbone.training_losses)
    assert [(p.name, p.kind.name) for p in sig.parameters.values()] == [
        ("self", "POSITIONAL_OR_KEYWORD"),
        ("batch", "POSITIONAL_OR_KEYWORD"),
        ("rollout_steps", "KEYWORD_ONLY"),
    ]
    assert sig.parameters["rollout_steps"].default == 2
    docs = Path(__file__).resolve().parents[1] / "docs"
    written = set()
    for name in ("architecture.md", "plugins.md", "backbones.md"):
        written |= set(re.findall(r"\btraining_losses\(([^)]*)\)", (docs / name).read_text()))
    # the contract's call (batch, keyword rollout_steps), as a signature or as the short name `(batch)`
    assert written <= {"batch", "batch, *, rollout_steps=2", "self, batch: dict, *, rollout_steps: int = 2"}, written
