"""The contract every Backbone must meet (v2, docs/plugins.md), as one function a plugin's own tests can call.

    from foresight_pl.testing import check_backbone_contract
    def test_my_backbone():
        check_backbone_contract(MyBackbone.tiny_for_tests())

It checks attributes and shapes; the frame rule (raw uint8 goes through `preprocess`: features of raw and
of preprocessed frames agree, a `worker_preprocessor` equals `preprocess`); that the encoder is frozen
(no gradients, eval mode even under train()) and outside every parameter group, unless the backbone sets
`trains_encoder = True` (then its encoder is declared in a group and the batch carries the clip's "frames"); that
`training_losses(batch)` returns a finite scalar "loss" whose gradient reaches every declared parameter
group; causality (the encoding and the prediction of step k do not change when frames, chunks or states
after k change, while step k's own chunk can change them: at the given weights, or after one gradient step
of training_losses for an init that starts blind to the chunk such as copy-last; `chunk_sensitivity=False`
waives it); and, for `stochastic` backbones, that
predict without a generator is a fixed function of its inputs while two generators give two samples.
Failures raise AssertionError with a message saying which property broke.
"""

from __future__ import annotations

import torch

from foresight_pl.backbones.base import Backbone


def _inputs(bb: Backbone, batch: int, steps: int, gen: torch.Generator) -> tuple[torch.Tensor, ...]:
    h, w = bb.image_size
    raw = torch.randint(0, 256, (batch, steps, h, w, 3), dtype=torch.uint8, generator=gen)
    chunks = torch.randn(batch, steps, bb.chunk_len, bb.action_dim, generator=gen)
    states = None if bb.state_dim is None else torch.randn(batch, steps, bb.state_dim, generator=gen)
    return raw, chunks, states


def _maxdiff(a: torch.Tensor, b: torch.Tensor) -> float:
    return (a.float().cpu() - b.float().cpu()).abs().max().item()


def _check_attributes(bb: Backbone) -> None:
    assert isinstance(bb, Backbone), f"{type(bb).__name__} is not a foresight_pl Backbone"
    for attr in ("feature_dim", "action_dim", "chunk_len", "context_len", "tokens_per_frame"):
        value = getattr(bb, attr, None)
        assert isinstance(value, int) and value > 0, f"attribute {attr} must be a positive int, found {value!r}"
    assert bb.state_dim is None or (isinstance(bb.state_dim, int) and bb.state_dim > 0), "bad state_dim"
    assert len(bb.image_size) == 2, f"image_size must be (H, W), found {bb.image_size!r}"
    assert isinstance(bb.encoder, torch.nn.Module), "attribute encoder must be an nn.Module"


def _check_parameter_groups(bb: Backbone) -> list[dict]:
    groups = bb.parameter_groups()
    assert groups, "parameter_groups() is empty: nothing would train"
    # A backbone that trains its encoder end to end (LeWM, `trains_encoder`) declares it in its groups.
    encoder_ids = set() if getattr(bb, "trains_encoder", False) else {id(p) for p in bb.encoder.parameters()}
    seen: set[int] = set()
    for g in groups:
        assert isinstance(g.get("name"), str) and g["params"], f"parameter group {g.get('name')!r} has no parameters"
        for name, p in g["params"]:
            assert id(p) not in encoder_ids, f"encoder parameter {name} is in parameter group {g['name']!r}"
            assert p.requires_grad, f"parameter {name} of group {g['name']!r} does not require grad"
            assert id(p) not in seen, f"parameter {name} is in two parameter groups"
            seen.add(id(p))
    return groups


def _chunk_effect(bb: Backbone, tokens: torch.Tensor, chunks: torch.Tensor, states: torch.Tensor | None) -> float:
    """How far the prediction of step 0 moves when chunk 0 moves by 1: (B, K, N, D) inputs -> max |change|."""
    moved = chunks.clone()
    moved[:, 0] += 1.0
    return _maxdiff(bb.predict(tokens, moved, states)[:, 0], bb.predict(tokens, chunks, states)[:, 0])


def _chunk_effect_after_one_step(
    bb: Backbone,
    groups: list[dict],
    clip: dict,
    rollout: int,
    tokens: torch.Tensor,
    chunks: torch.Tensor,
    states: torch.Tensor | None,
) -> float:
    """:func:`_chunk_effect` after one Adam step (lr 1e-3) on training_losses; the weights and buffers (e.g.
    BatchNorm running statistics, which the training-mode step moves) are restored after."""
    params = [p for g in groups for _, p in g["params"]]
    saved = {k: v.detach().clone() for k, v in bb.state_dict().items()}
    optimiser = torch.optim.Adam(params, lr=1e-3)
    try:
        bb.train()
        bb.training_losses(clip, rollout_steps=rollout)["loss"].backward()
        optimiser.step()
        bb.eval()
        with torch.no_grad():
            return _chunk_effect(bb, tokens, chunks, states)
    finally:
        bb.load_state_dict(saved)
        bb.zero_grad(set_to_none=True)
        bb.eval()


def check_backbone_contract(
    backbone: Backbone,
    *,
    batch: int = 2,
    steps: int | None = None,
    seed: int = 0,
    atol: float = 1e-5,
    chunk_sensitivity: bool = True,
) -> dict[str, float]:
    """Assert the Backbone contract on `backbone`; returns the measured causality leak per check (all <= atol).

    chunk_sensitivity=False waives the check that chunk 0 can change the prediction of step 0 (at the given
    weights or after one gradient step): only for a predictor that ignores its actions by design.
    """
    saved = {k: v.detach().clone() for k, v in backbone.state_dict().items()}
    training = backbone.training
    try:
        return _check_backbone_contract(
            backbone, batch=batch, steps=steps, seed=seed, atol=atol, chunk_sensitivity=chunk_sensitivity
        )
    finally:  # the contract leaves the backbone as it found it (weights, buffers, mode)
        backbone.load_state_dict(saved)
        backbone.train(training)


def _check_backbone_contract(
    backbone: Backbone,
    *,
    batch: int = 2,
    steps: int | None = None,
    seed: int = 0,
    atol: float = 1e-5,
    chunk_sensitivity: bool = True,
) -> dict[str, float]:
    """check_backbone_contract's checks; they may move BatchNorm statistics and weights, which it puts back."""
    bb = backbone
    _check_attributes(bb)
    k = steps if steps is not None else max(2, min(bb.context_len, 3))
    assert k >= 2, "the causality check needs at least 2 steps"
    gen = torch.Generator().manual_seed(seed)
    raw, chunks, states = _inputs(bb, batch, k, gen)
    n, d = bb.tokens_per_frame, bb.feature_dim

    # -- shapes and the frame rule --------------------------------------------------------------------
    bb.eval()
    frames = bb.preprocess(raw)
    assert frames.shape[:2] == (batch, k) and frames.shape[-2:] == tuple(bb.image_size), (
        f"preprocess must give (B, K, C, H, W) at image_size, found {tuple(frames.shape)}"
    )
    assert torch.equal(bb.model_input(raw), frames), "model_input(uint8 frames) differs from preprocess"
    worker = bb.worker_preprocessor()
    if worker is not None:
        off = worker(raw[0].numpy())
        assert _maxdiff(off, frames[0]) <= atol, "worker_preprocessor differs from preprocess"
    with torch.no_grad():
        tokens = bb.encode(frames)
        assert tuple(tokens.shape) == (batch, k, n, d), f"encode: {tuple(tokens.shape)}, not {(batch, k, n, d)}"
        pred = bb.predict(tokens, chunks, states)
        assert tuple(pred.shape) == (batch, k, n, d), f"predict: {tuple(pred.shape)}, not {(batch, k, n, d)}"
        feats = bb.features(frames, chunks, states)
        assert set(feats) >= {"hidden", "predicted"}, f"features keys {sorted(feats)} lack hidden/predicted"
        from_raw = bb.features(raw, chunks, states)
        for key in ("hidden", "predicted"):
            assert tuple(feats[key].shape) == (batch, d), f"features[{key!r}] is {tuple(feats[key].shape)}"
            assert torch.isfinite(feats[key]).all(), f"features[{key!r}] is not finite"
            diff = _maxdiff(from_raw[key], feats[key])
            assert diff <= atol, f"features[{key!r}] of raw uint8 frames differ by {diff:.3g} from preprocessed ones"
        one = bb.encode_frame(frames[:, -1])
        assert _maxdiff(one, tokens[:, -1]) <= atol, "encode_frame differs from encode on the same frame"
        assert _maxdiff(bb.encode_frame(raw[:, -1]), tokens[:, -1]) <= atol, "encode_frame of a raw frame differs"

    # -- frozen encoder, declared trainable groups, the training objective -------------------------------
    groups = _check_parameter_groups(bb)
    frozen = not getattr(bb, "trains_encoder", False)
    bb.train()
    if frozen:
        assert not bb.encoder.training, "the encoder must stay in eval mode under backbone.train()"
        assert all(not p.requires_grad for p in bb.encoder.parameters()), "encoder parameters require grad"
    tokens_t = bb.encode(frames)
    assert not tokens_t.requires_grad, "encode output carries a graph into the encoder"
    rollout = min(2, k - 1)
    clip = {"tokens": tokens_t, "frames": frames, "chunks": chunks, "states": states, "key": None}
    out = bb.training_losses(clip, rollout_steps=rollout)
    loss = out.get("loss")
    assert isinstance(loss, torch.Tensor) and loss.ndim == 0, (
        f"training_losses must return a scalar 'loss', got {loss!r}"
    )
    assert torch.isfinite(loss), "training loss is not finite"
    for key in bb.loss_keys:
        value = out.get(key)
        want = (rollout,) if key.endswith("_steps") else ()
        found = None if value is None else tuple(value.shape)
        assert found == want, f"training_losses must return {key!r} of shape {want} (loss_keys), found {found}"
    loss.backward()
    if frozen:
        assert all(p.grad is None for p in bb.encoder.parameters()), "the frozen encoder received gradients"
    for g in groups:
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for _, p in g["params"]), (
            f"no parameter of group {g['name']!r} received a gradient from training_losses"
        )
    bb.zero_grad(set_to_none=True)
    bb.eval()

    # -- causality ------------------------------------------------------------------------------------
    leaks: dict[str, float] = {}
    with torch.no_grad():
        # Again after training_losses: a train-mode pass moves BatchNorm running statistics (trains_encoder).
        tokens = bb.encode(frames)
        pred = bb.predict(tokens, chunks, states)
        for step in range(k - 1):
            raw2, chunks2, states2 = _inputs(bb, batch, k, torch.Generator().manual_seed(seed + 1 + step))
            raw2[:, : step + 1] = raw[:, : step + 1]
            chunks2[:, : step + 1] = chunks[:, : step + 1]
            if states is not None:
                states2[:, : step + 1] = states[:, : step + 1]
            tokens2 = bb.encode(bb.preprocess(raw2))
            leak_enc = _maxdiff(tokens2[:, : step + 1], tokens[:, : step + 1])
            assert leak_enc <= atol, f"encode of step {step} changed by {leak_enc:.3g} when later frames changed"
            pred2 = bb.predict(tokens2, chunks2, states2)
            leak = _maxdiff(pred2[:, : step + 1], pred[:, : step + 1])
            assert leak <= atol, f"predict of step {step} changed by {leak:.3g} when later inputs changed"
            leaks[f"step{step}"] = max(leak, leak_enc)
        # Sensitivity: the prediction of step 0 must be able to depend on chunk 0 (a predictor that can never
        # see its actions is not action-conditioned). An init that ignores the chunk on purpose (copy-last:
        # a zero output projection) passes once one gradient step of training_losses has made it see it.
        if chunk_sensitivity:
            moved = _chunk_effect(bb, tokens, chunks, states)
            if moved <= atol:
                with torch.enable_grad():
                    moved = _chunk_effect_after_one_step(bb, groups, clip, rollout, tokens, chunks, states)
            assert moved > atol, (
                "the prediction of step 0 ignores chunk 0, also after one gradient step of training_losses "
                "(a predictor that ignores its actions on purpose passes chunk_sensitivity=False)"
            )

        # -- stochastic predictors: fixed seed without a generator, fresh samples with one ----------------
        if getattr(bb, "stochastic", False):
            again = bb.predict(tokens, chunks, states)
            assert _maxdiff(again, pred) <= atol, "a stochastic predict without a generator is not reproducible"
            a = bb.predict(tokens, chunks, states, generator=torch.Generator().manual_seed(seed + 11))
            b = bb.predict(tokens, chunks, states, generator=torch.Generator().manual_seed(seed + 12))
            a2 = bb.predict(tokens, chunks, states, generator=torch.Generator().manual_seed(seed + 11))
            assert _maxdiff(a, a2) <= atol, "the same generator seed gives different predictions"
            assert _maxdiff(a, b) > atol, "two generator seeds give the same prediction: is the noise used?"
    return leaks
