"""Rollout shards: exact round trip, jpg, WebDataset compatibility, shard limits, writer and reader errors."""

from __future__ import annotations

import io
import json
import tarfile

import numpy as np
import pytest
import webdataset as wds
from PIL import Image

from foresight_pl.data.images import encode_png
from foresight_pl.data.schema import Episode, ShardIndex, call_key
from foresight_pl.data.shards import (
    decode_call,
    iter_calls,
    iter_episodes,
    load_npy,
    npy_bytes,
    read_index,
    shard_paths,
    write_rollout_shards,
)
from foresight_pl.data.synthetic import generate_episodes
from foresight_pl.errors import DataError


@pytest.fixture(scope="module")
def episodes() -> list[Episode]:
    return list(generate_episodes(5, seed=3, size=32))


def random_episode(episode_id: str, T: int, rng: np.random.Generator, **kw) -> Episode:
    fields = dict(
        episode_id=episode_id,
        label=1,
        task="t",
        policy="p",
        exec_horizon=2,
        frames=rng.integers(0, 256, (T, 12, 10, 3), dtype=np.uint8),
        chunks=rng.normal(size=(T, 3, 2)).astype(np.float32),
        states=rng.normal(size=(T, 5)).astype(np.float32),
        policy_features=None,
        failure_onset=T // 2,
        extra={"note": "x"},
    )
    fields.update(kw)
    return Episode(**fields)


def assert_same_episode(a: Episode, b: Episode) -> None:
    assert a.episode_id == b.episode_id
    for name in ("label", "task", "policy", "exec_horizon", "failure_onset", "extra", "num_calls"):
        assert getattr(a, name) == getattr(b, name), name
    for name in ("frames", "chunks", "states", "policy_features"):
        x, y = getattr(a, name), getattr(b, name)
        if x is None:
            assert y is None, name
        else:
            assert x.dtype == y.dtype and x.shape == y.shape, name
            np.testing.assert_array_equal(x, y, err_msg=name)


def test_png_round_trip_is_exact_and_in_order(tmp_path, episodes):
    index = write_rollout_shards(episodes, tmp_path, dataset="rt", max_calls_per_shard=150)
    assert len(index.shards) >= 2  # exercise reading across shard boundaries
    back = list(iter_episodes(tmp_path))
    assert [e.episode_id for e in back] == [e.episode_id for e in episodes]
    for a, b in zip(episodes, back):
        assert_same_episode(a, b)
    # the index agrees with the episodes, and round-trips through JSON
    again = read_index(tmp_path)
    assert again == index
    assert again.dataset == "rt" and again.image_size == (32, 32) and again.chunk_len == 8 and again.action_dim == 4
    assert [r.num_calls for r in again.episodes] == [e.num_calls for e in episodes]
    assert [r.failure_onset for r in again.episodes] == [e.failure_onset for e in episodes]


def test_selected_episodes_come_back_whole(tmp_path, episodes):
    write_rollout_shards(episodes, tmp_path, max_calls_per_shard=150)
    wanted = [episodes[3].episode_id, episodes[1].episode_id]
    back = list(iter_episodes(tmp_path, wanted))
    assert [e.episode_id for e in back] == [episodes[1].episode_id, episodes[3].episode_id]  # storage order
    assert_same_episode(back[1], episodes[3])
    calls = list(iter_calls(tmp_path, [episodes[2].episode_id]))
    assert [c["t"] for c in calls] == list(range(episodes[2].num_calls))
    with pytest.raises(DataError, match=r"not in index\.json"):
        list(iter_episodes(tmp_path, ["nope"]))


def test_png_frames_are_standard_png():
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (7, 9, 3), dtype=np.uint8)
    decoded = np.asarray(Image.open(io.BytesIO(encode_png(frame))))  # Pillow as the independent decoder
    np.testing.assert_array_equal(decoded, frame)


def test_fast_npy_reader_matches_numpy():
    arrays = [
        np.arange(32, dtype=np.float32).reshape(8, 4),
        np.arange(3, dtype=np.float16),
        np.float32(2.5).reshape(()),
        np.ones((2, 3), ">f8"),
        np.zeros((0, 4), np.float32),
        np.array([True, False]),
    ]
    for x in arrays:
        y = load_npy(npy_bytes(x), "", "x.npy")
        assert y.dtype == x.dtype and y.shape == x.shape
        np.testing.assert_array_equal(y, np.load(io.BytesIO(npy_bytes(x))))
        assert y.flags.writeable
    with pytest.raises(DataError, match=r"x\.npy not decodable"):
        load_npy(npy_bytes(np.zeros((4, 4), np.float32))[:-5], "", "x.npy")


def test_jpg_round_trip_is_close(tmp_path, episodes):
    write_rollout_shards(episodes[:2], tmp_path, image_format="jpg", jpg_quality=90)
    index = read_index(tmp_path)
    assert index.image_format == "jpg"
    with tarfile.open(tmp_path / index.shards[0].name) as tf:
        assert any(n.endswith(".frame.jpg") for n in tf.getnames())
    for a, b in zip(episodes[:2], iter_episodes(tmp_path)):
        err = a.frames.astype(float) - b.frames.astype(float)
        psnr = 10 * np.log10(255**2 / np.mean(err**2))
        assert psnr > 30.0, psnr  # measured 34.8 dB at quality 90 on 32 px frames
        assert not np.array_equal(a.frames, b.frames)  # it really is lossy
        np.testing.assert_array_equal(a.chunks, b.chunks)
        np.testing.assert_array_equal(a.states, b.states)


def test_webdataset_pipeline_decodes_the_same_calls(tmp_path, episodes):
    write_rollout_shards(episodes[:3], tmp_path, max_calls_per_shard=100)
    ours = list(iter_calls(tmp_path))
    ds = wds.WebDataset(shard_paths(tmp_path), shardshuffle=False, empty_check=False).map(decode_call)
    theirs = list(ds)
    assert [c["key"] for c in theirs] == [c["key"] for c in ours]
    for a, b in zip(ours, theirs):
        np.testing.assert_array_equal(a["frame"], b["frame"])
        np.testing.assert_array_equal(a["chunk"], b["chunk"])
        np.testing.assert_array_equal(a["state"], b["state"])
        assert a["meta"] == b["meta"] and a["label"] == b["label"]
    first = ours[0]
    assert first["frame"].dtype == np.uint8 and first["frame"].shape == (32, 32, 3)
    assert first["chunk"].dtype == np.float32 and first["chunk"].shape == (8, 4)
    assert first["state"].shape == (4,) and first["policy"].shape == (16,)


def _tar_keys(path) -> list[str]:
    with tarfile.open(path) as tf:  # tarfile as the independent reader
        return [m.name.split(".", 1)[0] for m in tf.getmembers()]


def test_shard_limits_and_whole_episodes(tmp_path, episodes):
    max_calls, max_bytes = 200, 300_000
    index = write_rollout_shards(episodes, tmp_path, max_calls_per_shard=max_calls, max_bytes_per_shard=max_bytes)
    owner: dict[str, str] = {}
    for shard in index.shards:
        path = tmp_path / shard.name
        assert path.stat().st_size == shard.num_bytes
        keys = _tar_keys(path)
        eps = list(dict.fromkeys(k.rsplit("__", 1)[0] for k in keys))
        assert eps == shard.episodes
        assert len(set(keys)) == shard.num_calls
        if len(shard.episodes) > 1:  # only a lone episode may exceed a limit
            assert shard.num_calls <= max_calls and shard.num_bytes <= max_bytes
        for e in eps:
            assert owner.setdefault(e, shard.name) == shard.name, f"episode {e} spans two shards"
    assert sorted(owner) == sorted(e.episode_id for e in episodes)
    # the byte limit alone also splits
    index = write_rollout_shards(episodes, tmp_path / "b", max_bytes_per_shard=300_000)
    assert len(index.shards) > 1
    assert all(s.num_bytes <= 300_000 for s in index.shards if len(s.episodes) > 1)


def test_oversized_episode_gets_its_own_shard(tmp_path):
    rng = np.random.default_rng(0)
    eps = [random_episode("a", 3, rng), random_episode("big", 9, rng), random_episode("c", 2, rng)]
    index = write_rollout_shards(eps, tmp_path, max_calls_per_shard=5)
    assert [s.episodes for s in index.shards] == [["a"], ["big"], ["c"]]
    assert [s.num_calls for s in index.shards] == [3, 9, 2]


def test_writer_rejects_bad_and_inconsistent_episodes(tmp_path):
    rng = np.random.default_rng(0)
    good = random_episode("e0", 4, rng)
    with pytest.raises(DataError, match=r"episode 'e1': action_dim: expected 2 .*found 3"):
        write_rollout_shards([good, random_episode("e1", 4, rng, chunks=np.zeros((4, 3, 3), np.float32))], tmp_path)
    assert not list(tmp_path.glob("*.tar")) and not (tmp_path / "index.json").exists()  # nothing half-written
    with pytest.raises(DataError, match="duplicate episode id"):
        write_rollout_shards([good, random_episode("e0", 3, rng)], tmp_path / "dup")
    bad = good.chunks.copy()
    bad[1, 2, 0] = np.nan
    with pytest.raises(DataError, match=r"episode 'x': chunks: expected finite values, found nan at call t=1"):
        write_rollout_shards([random_episode("x", 4, rng, chunks=bad)], tmp_path / "nan")
    with pytest.raises(DataError, match=r"episode_id: expected letters.*'a\.b'"):
        write_rollout_shards([random_episode("a.b", 4, rng)], tmp_path / "id")
    with pytest.raises(DataError, match=r"chunks: expected float32 array"):
        write_rollout_shards([random_episode("x", 4, rng, chunks=np.zeros((4, 3, 2)))], tmp_path / "f64")
    with pytest.raises(DataError, match=r"states: expected 4 calls"):
        write_rollout_shards([random_episode("x", 4, rng, states=np.zeros((3, 5), np.float32))], tmp_path / "T")
    with pytest.raises(DataError, match=r"a success \(label 0\) has no onset"):
        write_rollout_shards([random_episode("x", 4, rng, label=0, failure_onset=1)], tmp_path / "onset")
    with pytest.raises(DataError, match="no episodes"):
        write_rollout_shards([], tmp_path / "empty")
    write_rollout_shards([good], tmp_path / "ok")
    with pytest.raises(DataError, match="already holds a data set"):
        write_rollout_shards([good], tmp_path / "ok")
    write_rollout_shards([good], tmp_path / "ok", overwrite=True)


def _rewrite(path, members: list[tuple[str, bytes]]) -> None:
    with tarfile.open(path, "w", format=tarfile.USTAR_FORMAT) as tf:
        for name, data in members:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))


def _members(path) -> list[tuple[str, bytes]]:
    with tarfile.open(path) as tf:
        return [(m.name, tf.extractfile(m).read()) for m in tf.getmembers()]


def test_reader_raises_on_out_of_order_and_missing_calls(tmp_path):
    rng = np.random.default_rng(0)
    write_rollout_shards([random_episode("e0", 4, rng)], tmp_path)
    shard = tmp_path / "shard-000000.tar"
    members = _members(shard)
    swapped = [m for m in members if "__00002" in m[0]] + [m for m in members if "__00002" not in m[0]]
    _rewrite(shard, swapped)
    with pytest.raises(DataError, match=r"shard shard-000000.tar: key e0__00002: expected call t=0 .*found t=2"):
        list(iter_episodes(tmp_path))
    _rewrite(shard, [m for m in members if "__00003" not in m[0]])
    with pytest.raises(DataError, match=r"shard shard-000000.tar: episode e0: expected 4 calls .*found 3"):
        list(iter_episodes(tmp_path))


def test_decode_call_errors_name_shard_and_key(tmp_path):
    rng = np.random.default_rng(0)
    write_rollout_shards([random_episode("e0", 2, rng)], tmp_path)
    sample = next(iter(wds.WebDataset(shard_paths(tmp_path), shardshuffle=False)))
    assert decode_call(sample)["key"] == call_key("e0", 0)
    broken = {k: v for k, v in sample.items() if k != "chunk.npy"}
    with pytest.raises(DataError, match=r"shard shard-000000.tar: key e0__00000: missing member chunk.npy"):
        decode_call(broken)
    meta = json.loads(sample["meta.json"])
    meta["t"] = 5
    with pytest.raises(DataError, match=r"key e0__00000: meta.json: expected episode_id 'e0' and t 0"):
        decode_call({**sample, "meta.json": json.dumps(meta).encode()})
    index = read_index(tmp_path)
    wrong = ShardIndex(**{**index.__dict__, "chunk_len": 4})
    with pytest.raises(DataError, match=r"chunk.npy: expected shape \(4, 2\) \(index.json\), found \(3, 2\)"):
        decode_call(sample, wrong)


def test_index_validation(tmp_path):
    rng = np.random.default_rng(0)
    write_rollout_shards([random_episode("e0", 2, rng), random_episode("e1", 3, rng)], tmp_path)
    raw = json.loads((tmp_path / "index.json").read_text())
    with pytest.raises(DataError, match=r"no index\.json"):
        ShardIndex.from_path(tmp_path / "missing")
    bad = {**raw, "action_dim": "4"}
    with pytest.raises(DataError, match="action_dim: expected int"):
        ShardIndex.from_dict(bad)
    bad = json.loads(json.dumps(raw))
    bad["episodes"][1]["num_calls"] = 4
    with pytest.raises(DataError, match=r"num_calls expected 6 \(sum over its episodes\), found 5"):
        ShardIndex.from_dict(bad)
    bad = json.loads(json.dumps(raw))
    del bad["episodes"][0]["label"]
    with pytest.raises(DataError, match=r"episodes\[0\] \(e0\): missing field 'label'"):
        ShardIndex.from_dict(bad)
    (tmp_path / "index.json").write_text("{not json")
    with pytest.raises(DataError, match="not readable as JSON"):
        read_index(tmp_path)
