"""Feature shards: round trip, WebDataset compatibility, per-rank parts and merge, bad input."""

from __future__ import annotations

import hashlib
import io
import json
import tarfile

import numpy as np
import pytest
import webdataset as wds

from foresight_pl.errors import DataError
from foresight_pl.features.shards import (
    FeatureShardWriter,
    checkpoint_hash,
    iter_feature_episodes,
    merge_feature_indexes,
    read_feature_index,
    write_feature_shards,
)

BACKBONE = {"name": "vjepa2", "preset": "tiny", "checkpoint_hash": "abc123"}


def records(n: int, d: int = 6, dp: int | None = None, seed: int = 0, start: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(start, start + n):
        T = 3 + i % 4
        rec = {
            "episode_id": f"ep_{i:03d}",
            "label": i % 2,
            "task": f"task{i % 3}",
            "policy": "pi0",
            "exec_horizon": 4,
            "failure_onset": 1 if i % 2 else None,
            "hidden": rng.normal(size=(T, d)).astype(np.float32),
            "predicted": rng.normal(size=(T, d)).astype(np.float32),
        }
        if dp:
            rec["policy_features"] = rng.normal(size=(T, dp)).astype(np.float32)
        out.append(rec)
    return out


def test_round_trip_and_index(tmp_path) -> None:
    recs = records(7, dp=3)
    index = write_feature_shards(recs, tmp_path, backbone_info=BACKBONE, max_episodes_per_shard=3)
    assert [s.name for s in index.shards] == ["features-000000.tar", "features-000001.tar", "features-000002.tar"]
    back = read_feature_index(tmp_path)
    assert back.kinds == ["hidden", "predicted", "policy"]
    assert back.feature_dims == {"hidden": 6, "predicted": 6, "policy": 3}
    assert back.backbone == BACKBONE
    on_disk = json.loads((tmp_path / "index.json").read_text())
    assert on_disk["kinds"] == ["hidden", "predicted", "policy"] and on_disk["num_episodes"] == 7
    got = list(iter_feature_episodes(tmp_path))
    assert [g["episode_id"] for g in got] == [r["episode_id"] for r in recs]
    for g, r in zip(got, recs):
        for kind, key in (("hidden", "hidden"), ("predicted", "predicted"), ("policy", "policy_features")):
            assert g["features"][kind].dtype == np.float32
            np.testing.assert_array_equal(g["features"][kind], r[key].astype(np.float16).astype(np.float32))
        assert (g["label"], g["task"], g["policy"], g["num_calls"]) == (r["label"], r["task"], "pi0", len(r["hidden"]))
        assert g["failure_onset"] == r["failure_onset"] and g["exec_horizon"] == 4
        assert g["meta"]["backbone"] == BACKBONE and g["meta"]["kinds"] == ["hidden", "predicted", "policy"]
        assert g["shard"] == index.episode(g["episode_id"]).shard


def test_shards_are_webdataset_readable(tmp_path) -> None:
    recs = records(5)
    index = write_feature_shards(recs, tmp_path, backbone_info=BACKBONE, max_episodes_per_shard=2)
    urls = [str(tmp_path / s.name) for s in index.shards]
    samples = list(wds.WebDataset(urls, shardshuffle=False, empty_check=False))
    assert [s["__key__"] for s in samples] == [r["episode_id"] for r in recs]
    for s, r in zip(samples, recs):
        hidden = np.load(io.BytesIO(s["hidden.npy"]))
        assert hidden.dtype == np.float16 and hidden.shape == r["hidden"].shape
        assert json.loads(s["meta.json"])["episode_id"] == r["episode_id"]


def test_select_episodes_and_kinds(tmp_path) -> None:
    write_feature_shards(records(6), tmp_path, backbone_info=BACKBONE, max_episodes_per_shard=2)
    got = list(iter_feature_episodes(tmp_path, ["ep_004", "ep_001"], kinds=["predicted"]))
    assert [g["episode_id"] for g in got] == ["ep_001", "ep_004"]  # index order
    assert list(got[0]["features"]) == ["predicted"]
    with pytest.raises(DataError, match=r"not in the feature index, e\.g\. \['nope'\]"):
        list(iter_feature_episodes(tmp_path, ["ep_001", "nope"]))


def test_missing_kind_is_named(tmp_path) -> None:
    write_feature_shards(records(3), tmp_path, backbone_info=BACKBONE)
    with pytest.raises(DataError, match=r"kind\(s\) \['policy'\] are not in the shards.*\['hidden', "):
        list(iter_feature_episodes(tmp_path, kinds=["policy"]))
    with pytest.raises(DataError, match="expected one of"):
        list(iter_feature_episodes(tmp_path, kinds=["latent"]))


def test_shard_sample_missing_kind_names_shard_episode_and_kind(tmp_path) -> None:
    write_feature_shards(records(3, dp=2), tmp_path, backbone_info=BACKBONE)
    shard = tmp_path / "features-000000.tar"
    # Rebuild the shard without episode ep_001's policy.npy (a corrupted or truncated extraction).
    with tarfile.open(shard) as tar:
        members = [(m, tar.extractfile(m).read()) for m in tar if m.isfile()]
    with tarfile.open(shard, "w") as tar:
        for m, data in members:
            if m.name != "ep_001.policy.npy":
                tar.addfile(m, io.BytesIO(data))
    with pytest.raises(
        DataError,
        match=r"feature shard features-000000.tar, episode 'ep_001': missing feature kind 'policy' \(policy.npy\)",
    ):
        list(iter_feature_episodes(tmp_path, kinds=["policy"]))
    assert len(list(iter_feature_episodes(tmp_path, kinds=["hidden"]))) == 3


def test_wrong_width(tmp_path) -> None:
    recs = records(2) + records(1, d=5, start=2)
    with pytest.raises(DataError, match=r"'ep_002'.*expected feature kinds and widths \{'hidden': 6, 'predicted': 6\}"):
        write_feature_shards(recs, tmp_path / "a", backbone_info=BACKBONE)
    # An index that disagrees with the stored arrays is caught on read.
    write_feature_shards(records(2), tmp_path / "b", backbone_info=BACKBONE)
    path = tmp_path / "b" / "index.json"
    data = json.loads(path.read_text())
    data["feature_dims"]["hidden"] = 7
    path.write_text(json.dumps(data))
    with pytest.raises(DataError, match=r"hidden.npy has shape \(3, 6\), index.json says \(T, D\) = \(3, 7\)"):
        list(iter_feature_episodes(tmp_path / "b"))


def test_bad_records(tmp_path) -> None:
    bad_nan = records(1)
    bad_nan[0]["hidden"][1, 2] = np.nan
    with pytest.raises(DataError, match="hidden: expected finite values, found nan at call t=1"):
        write_feature_shards(bad_nan, tmp_path / "a", backbone_info=BACKBONE)
    big = records(1)
    big[0]["predicted"][0, 0] = 1e6
    with pytest.raises(DataError, match="overflows float16"):
        write_feature_shards(big, tmp_path / "b", backbone_info=BACKBONE)
    dotted = records(1)
    dotted[0]["episode_id"] = "ep.1"
    with pytest.raises(DataError, match="episode_id"):
        write_feature_shards(dotted, tmp_path / "c", backbone_info=BACKBONE)
    short = records(1)
    short[0]["predicted"] = short[0]["predicted"][:2]
    with pytest.raises(DataError, match="disagree on the number of calls"):
        write_feature_shards(short, tmp_path / "d", backbone_info=BACKBONE)
    with pytest.raises(DataError, match="episode written twice"):
        write_feature_shards(records(1) + records(1), tmp_path / "e", backbone_info=BACKBONE)
    with pytest.raises(DataError, match=r"no index\.json"):
        read_feature_index(tmp_path / "nowhere")
    assert not list((tmp_path / "e").glob("*.tmp"))  # the failed writer left no half shard


def test_per_rank_parts_merge(tmp_path) -> None:
    # Two "ranks" write disjoint episodes with their own prefixes; merge builds one index.
    for rank, recs in enumerate([records(3), records(4, start=3)]):
        with FeatureShardWriter(tmp_path, backbone_info=BACKBONE, prefix=f"features-rank{rank:02d}") as w:
            for r in recs:
                w.write(r)
    index = merge_feature_indexes(tmp_path)
    ids = [e.episode_id for e in index.episodes]
    assert ids == [f"ep_{i:03d}" for i in range(7)]
    assert {s.name for s in index.shards} == {"features-rank00-000000.tar", "features-rank01-000000.tar"}
    assert len(list(iter_feature_episodes(tmp_path))) == 7
    # A third part repeating an episode is refused.
    with FeatureShardWriter(tmp_path, backbone_info=BACKBONE, prefix="features-rank02") as w:
        w.write(records(1, start=2)[0])
    with pytest.raises(DataError, match=r"episode 'ep_002' is in both features-rank00.part.json and features-rank02"):
        merge_feature_indexes(tmp_path)


def test_merge_refuses_mismatched_parts(tmp_path) -> None:
    with FeatureShardWriter(tmp_path, backbone_info=BACKBONE, prefix="a") as w:
        w.write(records(1)[0])
    with FeatureShardWriter(tmp_path, backbone_info=BACKBONE, prefix="b") as w:
        w.write(records(1, d=4, start=1)[0])
    with pytest.raises(DataError, match="feature dims"):
        merge_feature_indexes(tmp_path)


def test_checkpoint_hash(tmp_path) -> None:
    path = tmp_path / "w.ckpt"
    path.write_bytes(b"weights" * 1000)
    assert checkpoint_hash(path) == hashlib.sha256(b"weights" * 1000).hexdigest()[:16]


@pytest.mark.parametrize("cut", ["mid_member", "between_members"])
def test_truncated_feature_shard_is_a_data_error(tmp_path, cut) -> None:
    # The feature reader goes through the strict tar reader of the rollout shards: a shard cut anywhere,
    # even exactly at a member boundary (which tarfile reads as a shorter archive), names the shard.
    write_feature_shards(records(4), tmp_path, backbone_info=BACKBONE, max_episodes_per_shard=4)
    shard = tmp_path / "features-000000.tar"
    raw = shard.read_bytes()
    with tarfile.open(shard) as tar:
        members = tar.getmembers()
    second_last = members[-2]
    end_of_member = second_last.offset_data + -(-second_last.size // 512) * 512
    keep = end_of_member + 100 if cut == "mid_member" else end_of_member
    shard.write_bytes(raw[:keep])
    with pytest.raises(DataError, match=r"shard features-000000\.tar: truncated or corrupt tar after key ep_002"):
        list(iter_feature_episodes(tmp_path))
