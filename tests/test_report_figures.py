"""Figure functions: files are written, frame borders switch colour at the latched alarm."""

from __future__ import annotations

import numpy as np
from PIL import Image

from foresight_pl.evaluation import figures


def test_strip_indices_are_uniform_and_distinct():
    assert figures.strip_indices(100, 10).tolist() == [0, 11, 22, 33, 44, 55, 66, 77, 88, 99]
    assert figures.strip_indices(4, 10).tolist() == [0, 1, 2, 3]  # short episodes: every frame once


def test_border_colours_green_before_red_from_the_alarm_on():
    green, red = figures.SAFE_COLOR, figures.ALARM_COLOR
    assert figures.frame_border_colors([0, 5, 10, 15], alarm=10) == [green, green, red, red]
    assert figures.frame_border_colors([0, 5], alarm=None) == [green, green]


def _png_size(path):
    with Image.open(path) as im:
        return im.size


def test_every_figure_is_written(tmp_path):
    rng = np.random.default_rng(0)
    scores = np.linspace(0.1, 0.9, 30)
    band = np.full(30, 0.5)
    frames = rng.integers(0, 255, (30, 16, 16, 3), dtype=np.uint8)
    paths = [
        figures.plot_score_curve(tmp_path / "curve.png", scores, band, alarm=15, frames=frames, onset=12),
        figures.plot_score_curve(tmp_path / "curve_noframes.png", scores, band, alarm=None),
        figures.plot_roc(tmp_path / "roc.png", {"a": (np.array([0, 0.5, 1]), np.array([0, 0.9, 1]), "AUC 0.9")}),
        figures.plot_balacc_vs_alpha(tmp_path / "ba.png", {"a": ([0.1, 0.2], [0.7, 0.8], [0.1, 0.0], 0.2)}),
        figures.plot_dettime_vs_balacc(tmp_path / "dt.png", {"a": ([0.4, 0.2], [0.7, 0.8])}),
    ]
    for path in paths:
        width, height = _png_size(path)
        assert width > 300 and height > 200, path
    # The frame strip makes the qualitative figure taller than the curve alone.
    assert _png_size(paths[0])[1] > _png_size(paths[1])[1]


def test_frame_strip_borders_carry_the_alarm_colours():
    frames = np.full((6, 8, 8, 3), 7, dtype=np.uint8)
    indices = [0, 2, 4]
    strip = figures.frame_strip(frames, indices, figures.frame_border_colors(indices, alarm=3), border=2, gap=3)
    assert strip.shape == (12, 3 * 12 + 2 * 3, 3)
    green = [int(figures.SAFE_COLOR[i : i + 2], 16) for i in (1, 3, 5)]
    red = [int(figures.ALARM_COLOR[i : i + 2], 16) for i in (1, 3, 5)]
    assert strip[0, 0].tolist() == green and strip[0, 15].tolist() == green  # frames t=0, t=2
    assert strip[0, 30].tolist() == red and strip[11, 41].tolist() == red  # frame t=4 >= alarm
    assert strip[5, 5].tolist() == [7, 7, 7]  # the frame itself is untouched
    assert strip[5, 13].tolist() == [255, 255, 255]  # white gap between tiles


def test_score_axis_keeps_negative_calibrated_scores_in_view():
    probs = figures.score_axis_limits(np.array([0.1, 0.4]), np.array([0.5, np.inf]))
    assert probs == (0.0, 1.0)  # probabilities: 0 .. 1
    z = figures.score_axis_limits(np.array([-2.0, 3.0]), np.array([-1.0, 4.0]))
    assert z == (-2.1, 4.2)  # z-scores below 0 stay visible
