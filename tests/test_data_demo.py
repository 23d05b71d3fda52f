"""`foresight demo` (data stages): simulate or synthesise -> validate -> inspect -> split on a few episodes."""

from __future__ import annotations

from foresight_pl.cli import main as foresight_main
from foresight_pl.data.shards import iter_episodes
from foresight_pl.data.splits import Splits
from foresight_pl.demo import run_demo


def test_run_demo_makes_valid_shards_and_splits(tmp_path, capsys):
    result = run_demo(tmp_path / "demo", episodes=6, seed=1, size=16, workers=1)  # sim by default
    out = capsys.readouterr().out
    for step in ("[1/4] simulating 6 rollouts (sim", "[2/4] validating", "[3/4] inspecting", "[4/4] splitting"):
        assert step in out
    assert "next stages" in out
    assert result["index"].dataset == "sim-stack+bins+upright"
    assert [e.task for e in result["index"].episodes] == ["stack", "bins", "upright"] * 2  # tasks cycle
    rollouts = tmp_path / "demo" / "rollouts"
    assert result["rollouts"] == rollouts and len(result["index"].episodes) == 6
    splits = Splits.from_path(rollouts)
    splits.check_against(result["index"])
    assert sorted(e.episode_id for e in iter_episodes(rollouts)) == sorted(splits.folds)
    # a second run replaces the first instead of refusing the existing folder
    run_demo(tmp_path / "demo", episodes=4, seed=1, size=32, data="synthetic")
    assert "[1/4] synthesising 4 rollouts (synthetic" in capsys.readouterr().out
    assert len(Splits.from_path(rollouts).folds) == 4


def test_demo_command(tmp_path, capsys):
    argv = ["demo", "--out", str(tmp_path / "d"), "--episodes", "3", "--stages", "data", "--data", "synthetic"]
    assert foresight_main(argv) == 0
    assert "demo finished" in capsys.readouterr().out
