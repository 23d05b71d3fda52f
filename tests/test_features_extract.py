"""Extraction maths: batched windows equal a call-by-call reference built from the backbone API."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from foresight_pl.backbones.vjepa2.backbone import VJEPA2Backbone
from foresight_pl.errors import DataError
from foresight_pl.features.latents import extract_episode_features


def _episode(t: int, rng: np.random.Generator, backbone: VJEPA2Backbone):
    frames = rng.integers(0, 256, size=(t, 64, 64, 3), dtype=np.uint8)
    chunks = rng.normal(size=(t, backbone.chunk_len, backbone.action_dim)).astype(np.float32)
    states = rng.normal(size=(t, backbone.state_dim)).astype(np.float32)
    return frames, chunks, states


def _reference(backbone, frames, chunks, states):
    # Independent of the batching trick: one window [max(0, t-K+1), t] per call, last step pooled.
    hidden, predicted = [], []
    for t in range(len(frames)):
        lo = max(0, t - backbone.context_len + 1)
        f = backbone.features(
            torch.from_numpy(frames[lo : t + 1])[None],
            torch.from_numpy(chunks[lo : t + 1])[None],
            torch.from_numpy(states[lo : t + 1])[None],
        )
        hidden.append(f["hidden"][0])
        predicted.append(f["predicted"][0])
    return torch.stack(hidden), torch.stack(predicted)


@pytest.mark.parametrize("num_calls", [2, 4, 11])
def test_batched_extraction_equals_call_by_call_windows(num_calls):
    torch.manual_seed(0)
    backbone = VJEPA2Backbone.tiny_for_tests().eval()  # context_len 4
    frames, chunks, states = _episode(num_calls, np.random.default_rng(num_calls), backbone)
    out = extract_episode_features(backbone, frames, chunks, states)
    ref_h, ref_p = _reference(backbone, frames, chunks, states)
    assert out["hidden"].shape == out["predicted"].shape == (num_calls, backbone.feature_dim)
    torch.testing.assert_close(out["hidden"], ref_h, atol=1e-5, rtol=0)
    torch.testing.assert_close(out["predicted"], ref_p, atol=1e-5, rtol=0)
    # Action conditioning matters: a different last chunk changes only the last predicted latent.
    chunks2 = chunks.copy()
    chunks2[-1] += 1.0
    out2 = extract_episode_features(backbone, frames, chunks2, states)
    torch.testing.assert_close(out2["predicted"][:-1], out["predicted"][:-1], atol=1e-6, rtol=0)
    assert (out2["predicted"][-1] - out["predicted"][-1]).abs().max() > 1e-4


def test_chunk_count_mismatch_is_an_error():
    backbone = VJEPA2Backbone.tiny_for_tests().eval()
    frames, chunks, states = _episode(5, np.random.default_rng(0), backbone)
    with pytest.raises(DataError, match=r"one chunk and state per frame \(T=5\).*chunks \(4,"):
        extract_episode_features(backbone, frames, chunks[:4], states)
