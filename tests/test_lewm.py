"""LeWM backbone: SIGReg against an independent numerical integral, AdaLN-zero at init, the objective."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import integrate

from foresight_pl.backbones.lewm import LeWMBackbone, sigreg
from foresight_pl.backbones.lewm.sigreg import epps_pulley_knots, random_directions
from foresight_pl.testing import check_backbone_contract


def _epps_pulley_quad(x: np.ndarray, t_max: float = 3.0) -> float:
    """N · ∫_{-t_max}^{t_max} |φ_emp(t) − e^{-t²/2}|² e^{-t²/2} dt by adaptive quadrature (scipy)."""

    def integrand(t: float) -> float:
        re = np.cos(t * x).mean() - np.exp(-(t**2) / 2)
        im = np.sin(t * x).mean()
        return (re**2 + im**2) * np.exp(-(t**2) / 2)

    return len(x) * integrate.quad(integrand, -t_max, t_max, limit=200)[0]


def test_sigreg_matches_quadrature_of_the_characteristic_function_distance() -> None:
    gen = torch.Generator().manual_seed(0)
    emb = torch.randn(3, 256, 8, generator=gen, dtype=torch.float64) * 1.3 + 0.2  # (T, N, D), off N(0, I)
    dirs = random_directions(8, 5, dtype=torch.float64, generator=gen)
    ours = sigreg(emb, dirs, knots=17).item()
    proj = (emb @ dirs).numpy()  # (T, N, M)
    exact = np.mean([_epps_pulley_quad(proj[t, :, m]) for t in range(3) for m in range(5)])
    # 17 trapezoid knots on a smooth integrand: within 2 % of the adaptive integral.
    assert ours == pytest.approx(exact, rel=0.02)
    # And exactly the trapezoid rule of the same integrand (numpy's), i.e. the knots and weights are right.
    t = np.linspace(0, 3, 17)
    x = proj[..., None] * t
    err = (np.cos(x).mean(1) - np.exp(-(t**2) / 2)) ** 2 + np.sin(x).mean(1) ** 2
    trap = 2 * np.trapezoid(err * np.exp(-(t**2) / 2), t, axis=-1) * 256
    assert ours == pytest.approx(trap.mean(), rel=1e-10)


def test_sigreg_small_for_gaussian_large_for_collapsed_embeddings() -> None:
    gen = torch.Generator().manual_seed(1)
    dirs = random_directions(16, 256, generator=gen)
    gaussian = sigreg(torch.randn(512, 16, generator=gen), dirs).item()
    collapsed = sigreg(0.01 * torch.randn(512, 16, generator=gen) + 1.0, dirs).item()
    # For N(0, I) samples N · E|φ_n(t) − φ(t)|² = 1 − e^{-t²}, so the statistic's expectation is
    # ∫_{-3}^{3} (1 − e^{-t²}) e^{-t²/2} dt ≈ 1.06 whatever N; anything else grows with N.
    expected = integrate.quad(lambda t: (1 - np.exp(-(t**2))) * np.exp(-(t**2) / 2), -3, 3)[0]
    assert gaussian == pytest.approx(expected, abs=0.25)
    assert collapsed > 100.0
    _, w = epps_pulley_knots()
    assert w.shape == (17,) and w[0] == pytest.approx(w[1] / 2 / np.exp(-((3 / 16) ** 2) / 2))


def test_untrained_predictor_ignores_actions_until_one_gradient_step() -> None:
    # AdaLN-zero: zero modulation, so every block is the identity and the actions have no influence.
    bb = LeWMBackbone(preset="tiny", action_dim=4, chunk_len=3, context_len=3).eval()
    tokens = torch.randn(2, 3, 1, bb.feature_dim)
    a = bb.predict(tokens, torch.randn(2, 3, 3, 4))
    b = bb.predict(tokens, torch.randn(2, 3, 3, 4))
    assert torch.equal(a, b)
    # The contract then takes one gradient step, checks that chunk 0 now reaches prediction 0, and puts the
    # weights back; waived, it checks nothing of the chunk.
    before = {k: v.clone() for k, v in bb.state_dict().items()}
    check_backbone_contract(bb)
    assert all(torch.equal(before[k], v) for k, v in bb.state_dict().items())
    check_backbone_contract(bb, chunk_sensitivity=False)
    # tiny_for_tests has taken one real training step: chunk 0 reaches prediction 0 without the contract's step.
    check_backbone_contract(LeWMBackbone.tiny_for_tests())


def test_training_losses_are_pred_mse_plus_lambda_sigreg() -> None:
    torch.manual_seed(0)
    bb = LeWMBackbone(preset="tiny", action_dim=2, chunk_len=2, context_len=3, sigreg_weight=0.5).train()
    frames = torch.rand(4, 3, 3, 32, 32)
    chunks = torch.randn(4, 3, 2, 2)
    out = bb.training_losses({"frames": frames, "chunks": chunks})
    assert out["loss"].item() == pytest.approx(out["loss_pred"].item() + 0.5 * out["loss_sigreg"].item(), rel=1e-6)
    emb = out["targets"][:, :, 0]
    assert out["loss_pred_copy_last"].item() == pytest.approx(((emb[:, 1:] - emb[:, :-1]) ** 2).mean().item(), rel=1e-5)
    assert out["loss_pred_vs_copy_last"].item() == pytest.approx(
        out["loss_pred"].item() / out["loss_pred_copy_last"].item(), rel=1e-5
    )
    out["loss"].backward()
    assert bb.encoder.vit.patch_embed.weight.grad.abs().sum() > 0  # end to end: the encoder learns
    with pytest.raises(Exception, match="needs the clip's frames"):
        bb.training_losses({"tokens": out["targets"], "chunks": chunks})


def test_eval_mode_embeddings_do_not_depend_on_the_batch() -> None:
    bb = LeWMBackbone.tiny_for_tests()
    frames = torch.rand(3, 2, 3, 32, 32)
    alone = torch.cat([bb.encode(frames[i : i + 1]) for i in range(3)])
    assert torch.allclose(bb.encode(frames), alone, atol=1e-5)


def test_window_longer_than_context_is_refused() -> None:
    bb = LeWMBackbone.tiny_for_tests()
    with pytest.raises(Exception, match="longer than context_len=3"):
        bb.predict(torch.randn(1, 4, 1, bb.feature_dim), torch.randn(1, 4, 3, 4))
