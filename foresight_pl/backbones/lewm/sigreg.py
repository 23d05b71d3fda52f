"""SIGReg: the sketched isotropic Gaussian regulariser (Epps–Pulley statistic over random 1-D projections)."""

from __future__ import annotations

import torch


def epps_pulley_knots(knots: int = 17, t_max: float = 3.0, device=None, dtype=torch.float32):
    """Knots t (K,) on [0, t_max] and their weights (K,): trapezoid rule × the N(0, 1) window e^{-t²/2}."""
    t = torch.linspace(0.0, t_max, knots, device=device, dtype=dtype)
    dt = t_max / (knots - 1)
    trapezoid = torch.full((knots,), dt, device=device, dtype=dtype)
    trapezoid[[0, -1]] = dt / 2
    # The integrand is |φ_emp(t) − φ(t)|² e^{-t²/2} over t in [-t_max, t_max]; it is even in t, so twice
    # the half-line integral, i.e. full-width weights dt·2 inside and dt at the two ends.
    return t, 2.0 * trapezoid * torch.exp(-t.square() / 2)


def random_directions(dim: int, num_proj: int, *, device=None, dtype=torch.float32, generator=None) -> torch.Tensor:
    """num_proj random unit directions as columns: () -> (dim, num_proj)."""
    a = torch.randn(dim, num_proj, device=device, dtype=dtype, generator=generator)
    return a / a.norm(dim=0, keepdim=True)


def sigreg(emb: torch.Tensor, directions: torch.Tensor, *, knots: int = 17, t_max: float = 3.0) -> torch.Tensor:
    """Epps–Pulley distance of each projected marginal from N(0, 1), × N, averaged: (..., N, D), (D, M) -> ().

    For every leading index (e.g. time step) and projection m, x = emb @ directions[:, m] over the N samples;
    err(t) = (mean cos(t x) − e^{-t²/2})² + (mean sin(t x))², integrated over the knots with trapezoid ×
    Gaussian weights, times N. Zero in expectation only for N(0, I) embeddings (Cramér–Wold).
    """
    t, weights = epps_pulley_knots(knots, t_max, device=emb.device, dtype=emb.dtype)
    x = (emb @ directions.to(emb.dtype)).unsqueeze(-1) * t  # (..., N, M, K)
    target = torch.exp(-t.square() / 2)
    err = (x.cos().mean(dim=-3) - target).square() + x.sin().mean(dim=-3).square()  # (..., M, K)
    return ((err @ weights) * emb.shape[-2]).mean()
