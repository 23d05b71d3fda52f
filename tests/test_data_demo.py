"""`foresight demo` (data stages): synth -> validate -> inspect -> split on a few episodes."""

from __future__ import annotations

from foresight_pl.cli import main as foresight_main
from foresight_pl.data.shards import iter_episodes
from foresight_pl.data.splits import Splits
from foresight_pl.demo import run_demo


def test_run_demo_makes_valid_shards_and_splits(tmp_path, capsys):
    result = run_demo(tmp_path / "demo", episodes=6, seed=1, size=32)
    out = capsys.readouterr().out
    for step in ("[1/4] synthesising", "[2/4] validating", "[3/4] inspecting", "[4/4] splitting", "next stages"):
        assert step in out
    rollouts = tmp_path / "demo" / "rollouts"
    assert result["rollouts"] == rollouts and len(result["index"].episodes) == 6
    splits = Splits.from_path(rollouts)
    splits.check_against(result["index"])
    assert sorted(e.episode_id for e in iter_episodes(rollouts)) == sorted(splits.folds)
    # a second run replaces the first instead of refusing the existing folder
    run_demo(tmp_path / "demo", episodes=4, seed=1, size=32)
    assert len(Splits.from_path(rollouts).folds) == 4


def test_demo_command(tmp_path, capsys):
    assert foresight_main(["demo", "--out", str(tmp_path / "d"), "--episodes", "3", "--stages", "data"]) == 0
    assert "demo finished" in capsys.readouterr().out
