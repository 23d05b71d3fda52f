"""Splits: deterministic, disjoint, stratified by label and task, 6:1:1, cross-policy rounds, file round trip."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest

from foresight_pl.cli import main as foresight_main
from foresight_pl.data.schema import EpisodeRecord, ShardIndex, ShardInfo
from foresight_pl.data.splits import PARTS, Splits, deal, make_splits, quotas
from foresight_pl.data.synthetic import simulate_rollouts, write_synthetic
from foresight_pl.errors import ConfigError, DataError


def make_index(n: int, seed: int = 0) -> ShardIndex:
    records = [
        EpisodeRecord(r.episode_id, r.label, r.task, r.policy, r.num_calls, "shard-000000.tar", r.failure_onset)
        for r in simulate_rollouts(n, seed)
    ]
    shard = ShardInfo("shard-000000.tar", sum(r.num_calls for r in records), 1, [r.episode_id for r in records])
    return ShardIndex("t", 4, 8, (64, 64), 4, "png", [shard], records)


@pytest.fixture(scope="module")
def index() -> ShardIndex:
    return make_index(150)


def test_deterministic_and_seed_dependent(index):
    a, b = make_splits(index, seed=3), make_splits(index, seed=3)
    assert a.to_dict() == b.to_dict()
    assert a.to_dict() != make_splits(index, seed=4).to_dict()
    # the result depends on the episodes, not on their order in the index
    shuffled = ShardIndex(**{**index.__dict__, "episodes": list(reversed(index.episodes))})
    assert make_splits(shuffled, seed=3).to_dict() == a.to_dict()


def test_folds_partition_and_parts_are_disjoint(index):
    s = make_splits(index)
    ids = set(index.episode_ids)
    tests = [set(s.episodes(r, "test")) for r in range(3)]
    assert set().union(*tests) == ids and sum(map(len, tests)) == len(ids)
    for r in range(s.num_rounds):
        parts = [set(s.episodes(r, p)) for p in PARTS]
        assert sum(map(len, parts)) == len(ids) and set().union(*parts) == ids


def test_stratified_by_label_and_task(index):
    s = make_splits(index)
    label = {e.episode_id: e.label for e in index.episodes}
    task = {e.episode_id: e.task for e in index.episodes}
    overall = np.mean(list(label.values()))
    for r in range(3):
        test = s.episodes(r, "test")
        assert abs(np.mean([label[e] for e in test]) - overall) <= 0.10
        assert 48 <= len(test) <= 52
        # every (label, task) group is spread evenly over the folds: at most one apart
        counts = Counter((label[e], task[e]) for e in test)
        totals = Counter((label[e], task[e]) for e in label)
        for g, n in totals.items():
            assert abs(counts[g] - n / 3) <= 1, (g, counts[g], n)
        for part in ("train", "val", "calib"):
            share = np.mean([label[e] for e in s.episodes(r, part)])
            assert abs(share - overall) <= 0.10, (r, part, share)


def test_six_one_one_within_one_episode(index):
    s = make_splits(index)
    for r in range(3):
        n = len(index.episodes) - len(s.episodes(r, "test"))
        for part, w in zip(("train", "val", "calib"), (6, 1, 1)):
            assert abs(len(s.episodes(r, part)) - n * w / 8) <= 1, (part, len(s.episodes(r, part)), n)


def test_quotas_and_deal_by_hand():
    assert quotas(100, (6, 1, 1)) == [75, 13, 12]
    assert quotas(10, (1, 1, 1)) == [4, 3, 3]
    assert deal(6, (1, 1, 1)) == [0, 1, 2, 0, 1, 2]
    d = deal(16, (6, 1, 1))
    assert Counter(d) == {0: 12, 1: 2, 2: 2}
    assert d.index(1) < 8 and d.index(2) < 8  # val and calib each get one of the first eight


def test_cross_policy_rounds(index):
    s = make_splits(index, by="policy")
    policy = {e.episode_id: e.policy for e in index.episodes}
    assert s.fold_names == sorted(set(policy.values())) and s.num_rounds == 2
    for r, name in enumerate(s.fold_names):
        assert {policy[e] for e in s.episodes(r, "test")} == {name}
        assert len(s.episodes(r, "test")) == sum(p == name for p in policy.values())
        rest = [e for p in ("train", "val", "calib") for e in s.episodes(r, p)]
        assert {policy[e] for e in rest} == set(s.fold_names) - {name}
        n = len(rest)
        assert abs(len(s.episodes(r, "train")) - n * 6 / 8) <= 1
    one_policy = ShardIndex(**{**index.__dict__, "episodes": [e for e in index.episodes if e.policy == "scripted-a"]})
    with pytest.raises(DataError, match="at least 2 policies"):
        make_splits(one_policy, by="policy")


def test_file_round_trip_and_errors(tmp_path, index):
    s = make_splits(index, seed=1)
    file = s.to_path(tmp_path)
    assert file.name == "splits.json"
    back = Splits.from_path(tmp_path)
    assert back.to_dict() == s.to_dict()
    assert back.episodes(2, "calib") == s.episodes(2, "calib")
    back.check_against(index)
    fewer = ShardIndex(**{**index.__dict__, "episodes": index.episodes[1:]})
    with pytest.raises(DataError, match="1 only in the splits"):
        back.check_against(fewer)
    raw = json.loads(file.read_text())
    raw["rounds"][0]["train"].append(raw["rounds"][0]["test"][0])
    file.write_text(json.dumps(raw))
    with pytest.raises(DataError, match="round 0: parts overlap"):
        Splits.from_path(file)
    file.write_text("{}")
    with pytest.raises(DataError, match="format: expected 'foresight-splits'"):
        Splits.from_path(file)
    with pytest.raises(DataError, match="no splits file"):
        Splits.from_path(tmp_path / "none.json")
    with pytest.raises(ConfigError, match="split part"):
        s.episodes(0, "training")
    with pytest.raises(ConfigError, match="split by"):
        make_splits(index, by="task")


def test_split_cli(tmp_path, capsys):
    out = tmp_path / "d"
    write_synthetic(out, 6, seed=0, size=16)
    assert foresight_main(["data", "split", str(out), "--seed", "2"]) == 0
    s = Splits.from_path(out)
    assert s.seed == 2 and s.num_rounds == 3 and "round 2 (test = fold 2)" in capsys.readouterr().out
    assert foresight_main(["data", "split", str(out), "--by", "policy", "--out", str(tmp_path / "p.json")]) == 0
    assert Splits.from_path(tmp_path / "p.json").by == "policy"


def test_train_only_tasks_train_every_round_and_are_never_tested(index):
    extra_task = "sort-3-row"
    s = make_splits(index, train_only_tasks=[extra_task])
    extra = sorted(r.episode_id for r in index.episodes if r.task == extra_task)
    tested = [r for r in index.episodes if r.task != extra_task]
    assert s.train_only() == extra and len(extra) == 40
    for r in range(s.num_rounds):
        assert set(extra) <= set(s.episodes(r, "train"))
        for part in ("val", "calib", "test"):
            assert not set(extra) & set(s.episodes(r, part))
    # the tested tasks are dealt exactly as a split of them alone would deal them
    alone = make_splits(ShardIndex(**{**index.__dict__, "episodes": tested}))
    for r in range(s.num_rounds):
        for part in PARTS:
            mine = [e for e in s.episodes(r, part) if e not in set(extra)]
            assert mine == alone.episodes(r, part)
    back = Splits.from_text(json.dumps(s.to_dict()))
    assert back.train_only() == extra


def test_train_only_tasks_errors(tmp_path, index):
    with pytest.raises(DataError, match=r"tasks \['pick'\] have no episodes"):
        make_splits(index, train_only_tasks=["pick"])
    with pytest.raises(DataError, match="all the data's tasks"):
        make_splits(index, train_only_tasks=["sort-3-row", "sort-3-sides", "sort-4-row"])
    raw = make_splits(index, train_only_tasks=["sort-3-row"]).to_dict()
    moved = next(e for e, f in raw["folds"].items() if f == -1)
    raw["rounds"][1]["train"].remove(moved)
    raw["rounds"][1]["calib"].append(moved)
    with pytest.raises(DataError, match="round 1: 1 train-only episode"):
        Splits.from_text(json.dumps(raw))


def test_split_cli_train_only_tasks(tmp_path, capsys):
    out = tmp_path / "d"
    write_synthetic(out, 12, seed=0, size=16)
    tasks = Counter(json.loads((out / "index.json").read_text())["episodes"][i]["task"] for i in range(12))
    extra = sorted(tasks)[0]
    assert foresight_main(["data", "split", str(out), "--train-only-tasks", extra]) == 0
    s = Splits.from_path(out)
    assert len(s.train_only()) == tasks[extra] and f"train-only tasks {extra}" in capsys.readouterr().out
    assert foresight_main(["data", "split", str(out), "--train-only-tasks", "nope"]) == 2
    assert "tasks ['nope'] have no episodes" in capsys.readouterr().err
