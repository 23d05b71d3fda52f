"""Causal score smoothing: the EMA against a hand loop, padding, the online step, and the module's scores."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from foresight_pl.detectors.module import FailureDetectorModule
from foresight_pl.detectors.smoothing import check_smoothing, smooth_scores, smooth_step
from foresight_pl.errors import ConfigError


def test_smooth_scores_equals_hand_computed_ema():
    s = torch.tensor([[0.2, 0.8, 0.4, 1.0], [1.0, 0.0, 0.0, 0.5]], dtype=torch.float64)
    out = smooth_scores(s, 0.5)
    # row 0: 0.2, 0.5·0.8 + 0.5·0.2 = 0.5, 0.5·0.4 + 0.5·0.5 = 0.45, 0.5·1 + 0.5·0.45 = 0.725
    torch.testing.assert_close(out[0], torch.tensor([0.2, 0.5, 0.45, 0.725], dtype=torch.float64))
    torch.testing.assert_close(out[1], torch.tensor([1.0, 0.5, 0.25, 0.375], dtype=torch.float64))
    assert smooth_scores(s, None) is s and smooth_scores(s, 1.0) is s


def test_smoothing_is_causal_and_padding_free():
    g = torch.Generator().manual_seed(0)
    s = torch.rand(3, 9, generator=g)
    out = smooth_scores(s, 0.3)
    # causal: changing a later call leaves the earlier ones alone
    s2 = s.clone()
    s2[:, 6:] = 5.0
    torch.testing.assert_close(smooth_scores(s2, 0.3)[:, :6], out[:, :6])
    # an episode of 5 calls padded to 9 scores as the 5 calls alone
    torch.testing.assert_close(out[1, :5], smooth_scores(s[1:2, :5], 0.3)[0])


def test_online_step_equals_the_batch_ema():
    s = np.array([0.1, 0.9, 0.3, 0.7, 0.2])
    prev, online = None, []
    for v in s:
        prev = smooth_step(float(v), prev, 0.3)
        online.append(prev)
    np.testing.assert_allclose(online, smooth_scores(torch.from_numpy(s)[None], 0.3)[0].numpy(), atol=1e-15)


@pytest.mark.parametrize("bad", [0.0, -0.1, 1.5, "0.3", True, float("nan")])
def test_bad_factor_is_a_config_error(bad):
    with pytest.raises(ConfigError, match=r"smoothing factor in \(0, 1\]"):
        check_smoothing(bad)
    with pytest.raises(ConfigError, match=r"model\.score_smoothing"):
        FailureDetectorModule(head="mlp", input_dim=4, score_smoothing=bad)


def test_module_scores_are_the_smoothed_probabilities():
    torch.manual_seed(0)
    plain = FailureDetectorModule(head="mlp", head_kwargs={"hidden_dim": 8}, input_dim=4)
    smoothed = FailureDetectorModule(head="mlp", head_kwargs={"hidden_dim": 8}, input_dim=4, score_smoothing=0.25)
    smoothed.load_state_dict(plain.state_dict())
    episodes = [{"x": torch.randn(7, 4)}, {"x": torch.randn(3, 4)}]  # padded together in one batch
    for p, q in zip(plain.score_episodes(episodes), smoothed.score_episodes(episodes)):
        expected = [p[0]]
        for v in p[1:]:
            expected.append(0.25 * v + 0.75 * expected[-1])
        np.testing.assert_allclose(q, expected, atol=1e-12)
        assert len(q) == len(p)
