"""The contract every DetectorHead must meet, as one function a plugin's own tests can call.

    from foresight_pl.testing import check_head_contract
    def test_my_head():
        check_head_contract(lambda input_dim: MyHead(input_dim=input_dim))

It checks logits shape and finiteness, causality (the logit at t ignores inputs after t, and later
logits do move), right padding (garbage in padded slots never changes real steps), incremental
``step`` == ``forward`` (longer than 64 calls, so caches have to grow), the width / mask errors of
``check_input`` and ``check_step_input`` (DataError naming the expected width), that a failed step
leaves the state usable, and that gradients reach every parameter. Failures raise AssertionError
saying which property broke.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from foresight_pl.detectors.base import DetectorHead
from foresight_pl.errors import DataError


def _maxdiff(a: torch.Tensor, b: torch.Tensor) -> float:
    return (a.float() - b.float()).abs().max().item() if a.numel() else 0.0


def _raises_data_error(fn: Callable[[], object], must_mention: str, what: str) -> None:
    try:
        fn()
    except DataError as err:
        assert must_mention in str(err), f"{what}: the DataError does not mention {must_mention!r}: {err}"
        return
    except Exception as err:  # any other type is a contract violation too
        raise AssertionError(f"{what}: expected a foresight_pl DataError, got {type(err).__name__}: {err}") from err
    raise AssertionError(f"{what}: no error raised")


def check_head_contract(
    make_head: Callable[[int], DetectorHead], *, input_dim: int = 12, seed: int = 0, atol: float = 1e-5
) -> None:
    """Assert the DetectorHead contract on heads built by `make_head(input_dim)` (called a few times, seeded)."""
    d = input_dim

    def fresh() -> DetectorHead:
        torch.manual_seed(seed)
        head = make_head(d)
        assert isinstance(head, DetectorHead), f"{type(head).__name__} is not a foresight_pl DetectorHead"
        assert head.input_dim == d, f"input_dim attribute is {getattr(head, 'input_dim', None)!r}, expected {d}"
        return head.eval()

    head = fresh()
    gen = torch.Generator().manual_seed(seed)
    x = torch.randn(2, 70, d, generator=gen)
    with torch.no_grad():
        # -- shapes --------------------------------------------------------------------------------
        full = head(x)
        assert tuple(full.shape) == (2, 70), f"forward gives {tuple(full.shape)}, expected (B, T) = (2, 70)"
        assert torch.isfinite(full).all(), "forward gives non-finite logits"
        scores = head.scores(x)
        assert ((scores >= 0) & (scores <= 1)).all(), "scores are not in [0, 1]"
        # -- causality ------------------------------------------------------------------------------
        for t in (0, 5, 33):
            y = x.clone()
            y[:, t + 1 :] = torch.randn(y[:, t + 1 :].shape, generator=gen) * 10
            changed = head(y)
            leak = _maxdiff(changed[:, : t + 1], full[:, : t + 1])
            assert leak <= atol, f"the logit at step {t} changed by {leak:.3g} when later inputs changed"
            assert _maxdiff(changed[:, t + 1 :], full[:, t + 1 :]) > atol, "later logits ignore later inputs"
        # -- right padding --------------------------------------------------------------------------
        lengths = [9, 4, 1]
        batch = torch.randn(3, 9, d, generator=gen) * 100  # garbage in the padded slots
        mask = torch.zeros(3, 9, dtype=torch.bool)
        for i, n in enumerate(lengths):
            mask[i, :n] = True
        padded = head(batch, mask)
        for i, n in enumerate(lengths):
            alone = head(batch[i : i + 1, :n])[0]
            leak = _maxdiff(padded[i, :n], alone)
            assert leak <= atol, f"padding changed the real steps of a length-{n} episode by {leak:.3g}"
        # -- step == forward ------------------------------------------------------------------------
        state = head.init_state(2, device="cpu", dtype=torch.float32)
        steps = []
        for t in range(x.shape[1]):
            logit, state = head.step(x[:, t], state)
            assert tuple(logit.shape) == (2,), f"step gives logits {tuple(logit.shape)}, expected (B,) = (2,)"
            steps.append(logit)
        diff = _maxdiff(torch.stack(steps, 1), full)
        assert diff <= atol, f"step-by-step logits differ from forward by {diff:.3g}"

    # -- errors -------------------------------------------------------------------------------------
    _raises_data_error(lambda: head(torch.randn(2, 3, d + 1)), f"width {d}", "features of the wrong width")
    _raises_data_error(lambda: head(torch.randn(3, d)), "(B, T, D", "features without a time axis")
    bad_mask = torch.tensor([[True, True, True], [False, True, True]])
    _raises_data_error(lambda: head(torch.randn(2, 3, d), bad_mask), "right-padded", "a left-padded mask")
    _raises_data_error(lambda: head(torch.randn(2, 3, d), torch.ones(2, 3)), "bool mask", "a float mask")
    state = head.init_state(2)
    _raises_data_error(lambda: head.step(torch.randn(2, d + 1), state), f"(B, {d})", "a step of the wrong width")
    with torch.no_grad():
        logit, _ = head.step(torch.randn(2, d), state)
    assert tuple(logit.shape) == (2,), "the state is unusable after a failed step"

    # -- gradients ----------------------------------------------------------------------------------
    head = fresh().train()
    head(torch.randn(4, 6, d, generator=gen)).square().mean().backward()
    for name, p in head.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), f"parameter {name} gets no finite gradient"
