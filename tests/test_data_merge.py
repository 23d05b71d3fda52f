"""`foresight data merge`: several shard directories into one, ids kept or prefixed, nothing lost or changed."""

from __future__ import annotations

import numpy as np
import pytest

from foresight_pl.cli import main as foresight_main
from foresight_pl.data.merge import merge_rollout_dirs
from foresight_pl.data.shards import iter_episodes, read_index, write_rollout_shards
from foresight_pl.data.synthetic import write_synthetic
from foresight_pl.errors import DataError


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    root = tmp_path_factory.mktemp("merge")
    write_synthetic(root / "pick", 4, seed=0, size=16)
    write_synthetic(root / "place", 3, seed=1, size=16, image_format="jpg")
    return root / "pick", root / "place"


def test_merge_with_prefixed_ids_keeps_every_episode_exactly(tmp_path, sources):
    index = merge_rollout_dirs(sources, tmp_path / "m", dataset="both", prefix_ids=True)
    assert index.dataset == "both" and index.image_format == "png"
    src = {f"{d.name}-{ep.episode_id}": (d, ep) for d in sources for ep in iter_episodes(d)}
    merged = list(iter_episodes(tmp_path / "m"))
    assert [ep.episode_id for ep in merged] == list(src)  # every episode, in source order
    for ep in merged:
        d, orig = src[ep.episode_id]
        # PNG keeps the decoded pixels of the JPEG source exactly; arrays and facts unchanged
        assert np.array_equal(ep.frames, orig.frames) and np.array_equal(ep.chunks, orig.chunks)
        assert np.array_equal(ep.states, orig.states)
        assert (ep.label, ep.task, ep.policy, ep.failure_onset, ep.exec_horizon) == (
            orig.label, orig.task, orig.policy, orig.failure_onset, orig.exec_horizon
        )  # fmt: skip
        assert ep.extra["source"] == {"dir": str(d), "episode_id": orig.episode_id}
    assert read_index(tmp_path / "m").num_calls == sum(read_index(d).num_calls for d in sources)


def test_merge_refuses_repeated_ids_fewer_than_two_sources_and_other_schemas(tmp_path, sources):
    with pytest.raises(DataError, match=r"'ep00000' is in both .*pick and .*place; pass --prefix-ids"):
        merge_rollout_dirs(sources, tmp_path / "m")
    with pytest.raises(DataError, match="at least 2 source directories, found 1"):
        merge_rollout_dirs(sources[:1], tmp_path / "m")
    declared = tmp_path / "declared"
    write_rollout_shards(iter_episodes(sources[1]), declared, schema={"action": {"mode": "delta"}})
    with pytest.raises(DataError, match="different action / state schemas"):
        merge_rollout_dirs([sources[0], declared], tmp_path / "m", prefix_ids=True)
    twin = tmp_path / "x" / "pick"
    write_synthetic(twin, 2, seed=3, size=16)
    with pytest.raises(DataError, match=r"share the directory name\(s\) \['pick'\]"):
        merge_rollout_dirs([sources[0], twin], tmp_path / "m", prefix_ids=True)
    assert not (tmp_path / "m" / "index.json").exists()


def test_merge_cli(tmp_path, sources, capsys):
    out = tmp_path / "m"
    assert foresight_main(["data", "merge", *map(str, sources), "--out", str(out), "--prefix-ids"]) == 0
    assert "wrote 7 episodes" in capsys.readouterr().out
    assert foresight_main(["data", "merge", *map(str, sources), "--out", str(tmp_path / "n")]) == 2
    assert "pass --prefix-ids" in capsys.readouterr().err
