"""Rectified-flow maths of the AC model: frame replacement, samplers (UniPC / Euler / x0) and the training loss.

Convention (spec §1.3): x_sigma = (1 - sigma) x0 + sigma eps, velocity v = eps - x0, sigma in [0, 1]
(diffusers' Cosmos DiT takes sigma itself as its timestep). Latent frame 0 is the observed frame: the DiT
always sees it clean (condition mask 1) and its velocity is replaced by eps - z0, so it is reproduced
exactly and carries no loss.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from typing import Literal

import torch

Solver = Literal["unipc", "euler", "x0"]
# (x (B, C, T, h, w) with frame 0 clean, sigma (B,)) -> raw DiT velocity (B, C, T, h, w)
DiTFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def shift_sigma(sigma: torch.Tensor, shift: float) -> torch.Tensor:
    """Flow-schedule shift: sigma -> shift*sigma / (1 + (shift-1)*sigma) (more time at high noise)."""
    return shift * sigma / (1.0 + (shift - 1.0) * sigma)


def flow_sigmas(num_steps: int, shift: float) -> torch.Tensor:
    """Sampling grid from 1 to 0: (num_steps + 1,), shifted; the last entry is exactly 0."""
    base = torch.linspace(1.0, 0.0, num_steps + 1, dtype=torch.float64)
    return shift_sigma(base, shift).float()


def replaced_velocity(
    dit: DiTFn, x: torch.Tensor, sigma: torch.Tensor, z0: torch.Tensor, eps: torch.Tensor
) -> torch.Tensor:
    """Velocity with frame replacement: DiT input frame 0 := z0, output frame 0 := eps0 - z0. Shapes (B, C, T, h, w)."""
    x_in = torch.cat([z0, x[:, :, 1:]], dim=2)
    v = dit(x_in, sigma)
    return torch.cat([eps[:, :, :1] - z0, v[:, :, 1:]], dim=2)


def sample(
    dit: DiTFn,
    z0: torch.Tensor,
    eps: torch.Tensor,
    *,
    solver: Solver,
    num_steps: int,
    shift: float,
) -> torch.Tensor:
    """Sample a latent clip from noise `eps` (B, C, T, h, w) conditioned on frame z0 (B, C, 1, h, w) -> (B, C, T, h, w).

    unipc: diffusers' UniPC multistep scheduler in flow mode (the official sampler, 35 steps);
    euler: first-order steps on the same grid; x0: one DiT call at sigma = 1, x0_hat = eps - v
    (the conditional-mean estimate, 1 function evaluation). Frame 0 of the result is z0 exactly.
    """
    b = z0.shape[0]
    x = eps.clone()
    if solver == "x0":
        sigma = torch.ones(b, device=z0.device, dtype=z0.dtype)
        x = x - replaced_velocity(dit, x, sigma, z0, eps)
    elif solver == "euler":
        sigmas = flow_sigmas(num_steps, shift).to(z0.device)
        for s, s_next in itertools.pairwise(sigmas):
            v = replaced_velocity(dit, x, s.expand(b).to(z0.dtype), z0, eps)
            x = x + (s_next - s).to(x.dtype) * v
    elif solver == "unipc":
        from diffusers import UniPCMultistepScheduler

        sched = UniPCMultistepScheduler(
            num_train_timesteps=1000, prediction_type="flow_prediction", use_flow_sigmas=True, flow_shift=shift
        )
        sched.set_timesteps(num_steps, device=z0.device)
        for i, t in enumerate(sched.timesteps):
            s = sched.sigmas[i].to(device=z0.device, dtype=z0.dtype)
            v = replaced_velocity(dit, x, s.expand(b), z0, eps)
            x = sched.step(v, t, x, return_dict=False)[0]
    else:
        raise ValueError(f"unknown solver {solver!r}")
    return torch.cat([z0, x[:, :, 1:]], dim=2)


def training_sigma(
    batch: int, *, shift: float, generator: torch.Generator | None = None, device: torch.device | None = None
) -> torch.Tensor:
    """Training noise levels (B,): logit-normal u = sigmoid(n), n ~ N(0, 1), then the flow shift."""
    n = torch.randn(batch, generator=generator, device=device)
    return shift_sigma(torch.sigmoid(n), shift)


def flow_matching_loss(dit: DiTFn, x0: torch.Tensor, sigma: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """MSE of the velocity on the future frames: clean clip x0 (B, C, T, h, w), sigma (B,), noise eps -> scalar.

    x_sigma = (1 - sigma) x0 + sigma eps; frame 0 is replaced by the clean z0 (no loss there: its
    replaced velocity equals the target).
    """
    s = sigma.view(-1, 1, 1, 1, 1).to(x0.dtype)
    x_sigma = (1 - s) * x0 + s * eps
    v = replaced_velocity(dit, x_sigma, sigma.to(x0.dtype), x0[:, :, :1], eps)
    target = eps - x0
    return (v[:, :, 1:] - target[:, :, 1:]).float().square().mean()
