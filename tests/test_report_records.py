"""The per-episode scores file: exact round trip, band hold, and clear errors on bad lines."""

from __future__ import annotations

import json

import numpy as np
import pytest

from foresight_pl.errors import DataError
from foresight_pl.evaluation.records import EpisodeScores, FoldBand, band_table, read_scores, write_scores


def test_round_trip_is_bit_exact_for_float32_scores(tmp_path):
    rng = np.random.default_rng(0)
    scores = rng.random(7).astype(np.float32)
    eps = [EpisodeScores("m", 1, "ep_a", 1, scores, task="t0", policy="p", exec_horizon=8, failure_onset=3)]
    bands = [FoldBand.of("m", 1, 0.1, np.linspace(0.2, 0.5, 5).astype(np.float32), {"quantile": "finite_sample"})]
    path = write_scores(tmp_path / "scores.jsonl", eps, bands)
    eps2, bands2 = read_scores(path)
    assert np.array_equal(eps2[0].scores, scores.astype(np.float64))
    assert (eps2[0].failure_onset, eps2[0].exec_horizon, eps2[0].task, eps2[0].num_calls) == (3, 8, "t0", 7)
    assert np.array_equal(bands2[0].delta, bands[0].delta.astype(np.float64))
    assert bands2[0].extra == {"quantile": "finite_sample"}


def test_infinite_bands_survive_the_round_trip(tmp_path):
    path = write_scores(tmp_path / "s.jsonl", [], [FoldBand.of("m", 0, 0.02, np.array([np.inf, np.inf]))])
    assert '"inf"' in path.read_text()  # strict JSON: no bare Infinity
    assert np.array_equal(read_scores(path)[1][0].delta, [np.inf, np.inf])
    with pytest.raises(DataError, match="must not be NaN"):
        write_scores(tmp_path / "s.jsonl", [], [FoldBand.of("m", 0, 0.1, np.array([0.1, np.nan]))])


def test_band_holds_its_last_value_beyond_the_horizon():
    band = FoldBand.of("m", 0, 0.1, np.array([0.1, 0.2, 0.3]))
    assert np.array_equal(band.at(2), [0.1, 0.2])
    assert np.array_equal(band.at(5), [0.1, 0.2, 0.3, 0.3, 0.3])


def test_bad_lines_name_the_file_line_and_problem(tmp_path):
    path = tmp_path / "s.jsonl"
    path.write_text(
        json.dumps(
            {
                "kind": "episode",
                "method": "m",
                "fold": 0,
                "episode_id": "e1",
                "label": 1,
                "num_calls": 3,
                "scores": [0.1, 0.2],
            }
        )
        + "\n"
    )
    with pytest.raises(DataError, match=r"s.jsonl:1: episode 'e1' has num_calls 3 but 2 scores"):
        read_scores(path)
    path.write_text('{"kind": "episode", "method": "m"}\n')
    with pytest.raises(
        DataError,
        match=r"s.jsonl:1: episode line is missing keys \['fold', 'episode_id', 'label', 'num_calls', 'scores'\]",
    ):
        read_scores(path)
    path.write_text('{"kind": "frame"}\n')
    with pytest.raises(DataError, match="expected kind 'band' or 'episode', found 'frame'"):
        read_scores(path)
    with pytest.raises(DataError, match="not found"):
        read_scores(tmp_path / "missing.jsonl")


def test_writer_refuses_non_finite_scores_and_bad_labels(tmp_path):
    with pytest.raises(DataError, match=r"episode 'e' .*scores must be finite, found nan at step 1"):
        write_scores(tmp_path / "a.jsonl", [EpisodeScores("m", 0, "e", 1, np.array([0.1, np.nan]))], [])
    with pytest.raises(DataError, match=r"label must be 0 .* found 2"):
        write_scores(tmp_path / "a.jsonl", [EpisodeScores("m", 0, "e", 2, np.array([0.1]))], [])
    with pytest.raises(DataError, match="two bands"):
        band_table([FoldBand.of("m", 0, 0.1, np.ones(2)), FoldBand.of("m", 0, 0.1, np.ones(2))])
