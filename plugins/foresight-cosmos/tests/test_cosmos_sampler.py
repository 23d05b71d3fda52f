"""Spec test (6): samplers keep latent 0 == z0, reach the exact answer on an oracle flow, seeds reproduce features."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from foresight_cosmos.sampler import flow_sigmas, sample, shift_sigma
from foresight_pl.features.latents import extract_episode_features


@pytest.mark.parametrize("solver", ["unipc", "euler", "x0"])
def test_solvers_recover_the_clean_clip_of_an_oracle_velocity(solver):
    # For data concentrated on one clip c the exact velocity along x = (1-s) c + s eps is eps - c, and
    # v(x, s) = (x - c) / s recovers it from x alone: every solver must land on c (frame 0 on z0).
    g = torch.Generator().manual_seed(0)
    c = torch.randn(2, 4, 3, 2, 2, generator=g)
    eps = torch.randn(2, 4, 3, 2, 2, generator=g)

    def oracle(x, sigma):
        return (x - c) / sigma.view(-1, 1, 1, 1, 1).clamp_min(1e-6)

    out = sample(oracle, c[:, :, :1], eps, solver=solver, num_steps=6, shift=5.0)
    assert torch.equal(out[:, :, :1], c[:, :, :1])
    torch.testing.assert_close(out, c, rtol=1e-4, atol=1e-4)


def test_flow_grid_is_shifted_from_one_to_zero():
    s = flow_sigmas(4, 5.0)
    assert s[0].item() == 1.0 and s[-1].item() == 0.0
    assert abs(s[2].item() - 5 * 0.5 / (1 + 4 * 0.5)) < 1e-6
    assert torch.all(s[1:] < s[:-1])
    assert abs(shift_sigma(torch.tensor(0.2), 1.0).item() - 0.2) < 1e-7


@pytest.mark.parametrize("solver", ["unipc", "euler", "x0"])
def test_sampled_clip_keeps_latent_zero_and_is_reproducible(tiny, solver):
    g = torch.Generator().manual_seed(1)
    z0 = torch.randn(2, 16, 1, 8, 8, generator=g)
    chunks = torch.randn(2, 8, 4, generator=g)
    with torch.no_grad():
        a = tiny.sample_clip(z0, chunks, solver=solver, num_steps=4)
        b = tiny.sample_clip(z0, chunks, solver=solver, num_steps=4)
        other = tiny.sample_clip(z0, chunks, solver=solver, num_steps=4, generator=torch.Generator().manual_seed(9))
    assert a.shape == (2, 16, 3, 8, 8) and torch.isfinite(a).all()
    assert torch.equal(a[:, :, :1], z0)
    assert torch.equal(a, b)
    assert (other[:, :, 1:] - a[:, :, 1:]).abs().max() > 1e-3  # other noise, other sample


def test_online_equals_offline_with_the_fixed_seed(tiny):
    # Offline: the extraction path over a whole episode (batched windows). Online: one call at a time,
    # batch of one, as the monitor does. Shared seed noise makes both the same function of the inputs.
    g = torch.Generator().manual_seed(2)
    frames = torch.randint(0, 256, (5, 64, 64, 3), dtype=torch.uint8, generator=g).numpy()
    chunks = torch.randn(5, 8, 4, generator=g).numpy().astype(np.float32)
    with torch.no_grad():
        offline = extract_episode_features(tiny, frames, chunks)
        online = [
            tiny.features(
                torch.from_numpy(frames[max(0, t - 1) : t + 1])[None],
                torch.from_numpy(chunks[max(0, t - 1) : t + 1])[None],
            )
            for t in range(5)
        ]
    for key in ("hidden", "predicted"):
        torch.testing.assert_close(offline[key], torch.cat([o[key] for o in online]), rtol=1e-5, atol=1e-5)
    assert offline["predicted"].shape == (5, 16)


def test_failure_monitor_scores_equal_the_offline_pipeline(tiny):
    # The online monitor (ring buffer, one call at a time, incremental head) against offline features
    # through the same head: the fixed-seed noise makes the sampled z_p identical.
    from foresight_pl.monitor.failure_monitor import FailureMonitor
    from foresight_pl.registry import DETECTORS

    torch.manual_seed(0)
    head = DETECTORS.create("mlp", input_dim=16, hidden_dim=8).eval()
    g = torch.Generator().manual_seed(4)
    frames = torch.randint(0, 256, (4, 64, 64, 3), dtype=torch.uint8, generator=g).numpy()
    chunks = torch.randn(4, 8, 4, generator=g).numpy().astype(np.float32)
    monitor = FailureMonitor(tiny, head)
    monitor.reset("ep")
    online = [monitor.step(frames[t], chunks[t]).score for t in range(4)]
    with torch.no_grad():
        offline = head.scores(extract_episode_features(tiny, frames, chunks)["predicted"][None])[0]
    assert np.allclose(online, offline.numpy(), atol=1e-5), (online, offline)
