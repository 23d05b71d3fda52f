"""Reliability of the readers: non-finite values, cut tar members, tars that disagree with index.json (issue 12)."""

from __future__ import annotations

import io
import json
import shutil
import tarfile
from pathlib import Path

import numpy as np
import pytest

from foresight_pl.data.shards import decode_call, iter_episodes, iter_raw_samples, npy_bytes, read_index
from foresight_pl.data.tario import TarFormatError, iter_tar_members
from foresight_pl.errors import DataError
from foresight_pl.features.shards import iter_feature_episodes, write_feature_shards


def _tar(path: Path, members: dict[str, bytes]) -> Path:
    with tarfile.open(path, "w", format=tarfile.USTAR_FORMAT) as tf:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))
    return path


@pytest.mark.parametrize(
    ("size", "keep", "expected"),
    [
        (256, 265, "member a.bin is cut off in its padding: all 256 data bytes present"),  # the case
        (600, 300, "member a.bin is cut off: 300 of 600 data bytes present"),
        (600, 0, "member a.bin is cut off: 0 of 600 data bytes present"),
    ],
)
def test_cut_member_reports_true_data_byte_counts(tmp_path, size, keep, expected):
    path = _tar(tmp_path / "x.tar", {"a.bin": bytes(range(256)) * (size // 256) + bytes(size % 256)})
    raw = path.read_bytes()
    path.write_bytes(raw[: 512 + keep])  # header + `keep` bytes of the (padded) data
    with pytest.raises(TarFormatError) as err:
        list(iter_tar_members(path))
    assert expected in str(err.value)


def _first_sample(shards: Path) -> dict:
    index = read_index(shards)
    return next(iter_raw_samples(shards / index.shards[0].name)), index


@pytest.mark.parametrize("member", ["chunk.npy", "state.npy", "policy.npy"])
def test_decode_call_refuses_non_finite_arrays(tiny_rollouts, member):
    sample, index = _first_sample(tiny_rollouts)
    shapes = {"chunk.npy": (index.chunk_len, index.action_dim), "state.npy": (4,), "policy.npy": (5,)}
    arr = np.zeros(shapes[member], np.float32)
    arr.flat[1] = np.nan if member != "state.npy" else np.inf
    sample = dict(sample)
    sample[member] = npy_bytes(arr)
    with pytest.raises(DataError) as err:
        decode_call(sample)  # without an index: the finiteness check must not depend on it
    msg = str(err.value)
    shard = Path(sample["__url__"]).name
    assert f"shard {shard}: key {sample['__key__']}: {member}: expected finite values" in msg
    assert "(episode ep00000, call 0)" in msg


def test_decode_call_refuses_a_non_finite_frame_npy(tiny_rollouts):
    sample, _ = _first_sample(tiny_rollouts)
    sample = {k: v for k, v in sample.items() if not k.startswith("frame.")}
    frame = np.zeros((4, 4, 3), np.float32)
    frame[0, 0, 0] = np.nan
    sample["frame.npy"] = npy_bytes(frame)
    with pytest.raises(DataError, match=r"frame\.npy: expected finite values"):
        decode_call(sample)


def test_feature_reader_refuses_non_finite_features(tmp_path):
    rng = np.random.default_rng(0)
    rec = {"episode_id": "ep_000", "label": 1, "task": "t", "policy": "p", "exec_horizon": 4, "failure_onset": 1,
           "hidden": rng.normal(size=(3, 4)).astype(np.float32),
           "predicted": rng.normal(size=(3, 4)).astype(np.float32)}  # fmt: skip
    index = write_feature_shards([rec], tmp_path, backbone_info={"name": "x"})
    shard = tmp_path / index.shards[0].name
    members = dict(iter_tar_members(shard))
    bad = rec["predicted"].astype(np.float16)
    bad[2, 1] = np.nan
    members["ep_000.predicted.npy"] = npy_bytes(bad)  # same size: only the values change
    _tar(shard, members)
    assert list(iter_feature_episodes(tmp_path, kinds=["hidden"]))  # the finite kind still reads
    with pytest.raises(DataError) as err:
        list(iter_feature_episodes(tmp_path, kinds=["predicted"]))
    assert f"feature shard {shard.name}, episode 'ep_000': predicted: expected finite values" in str(err.value)
    assert "call t=2" in str(err.value)


def drop_last_episode_from_index(src: Path, dst: Path) -> str:
    """Copy a shard directory and remove its last episode from index.json only (the tar still holds it)."""
    shutil.copytree(src, dst)
    raw = json.loads((dst / "index.json").read_text())
    gone = raw["episodes"].pop()
    shard = next(s for s in raw["shards"] if s["name"] == gone["shard"])
    shard["episodes"].remove(gone["episode_id"])
    shard["num_calls"] -= gone["num_calls"]
    (dst / "index.json").write_text(json.dumps(raw))
    (dst / "splits.json").unlink(missing_ok=True)
    return gone["episode_id"]


def test_extract_and_monitor_readers_refuse_a_tar_episode_missing_from_the_index(tiny_rollouts, tmp_path):
    bad = tmp_path / "rollouts"
    gone = drop_last_episode_from_index(tiny_rollouts, bad)
    index = read_index(bad)
    same_shard = [e.episode_id for e in index.episodes if e.shard == index.shards[-1].name]
    with pytest.raises(DataError) as err:
        list(iter_episodes(bad, same_shard))  # the filtered read of extract / monitor replay
    assert f"episode {gone} is in the tar but not in index.json" in str(err.value)
    assert "foresight data validate" in str(err.value)


def test_fit_reader_refuses_a_tar_episode_missing_from_the_index(tiny_rollouts, tmp_path):
    from foresight_pl.predictor.datamodule import RolloutDataModule

    bad = tmp_path / "rollouts"
    gone = drop_last_episode_from_index(tiny_rollouts, bad)
    dm = RolloutDataModule(str(bad), batch_size=1, num_workers=0, train_parts=("train", "calib", "val"),
                           val_parts=(), shuffle_buffer=0)  # fmt: skip
    with pytest.raises(DataError, match=f"episode {gone} is in the tar but not in index.json"):
        for _ in dm.train_dataloader():
            pass


def test_validate_reports_an_empty_index(tiny_rollouts, tmp_path):
    from foresight_pl.data.validate import validate_dataset

    empty = tmp_path / "empty"
    empty.mkdir()
    raw = json.loads((tiny_rollouts / "index.json").read_text())
    raw.update(shards=[], episodes=[])
    (empty / "index.json").write_text(json.dumps(raw))
    report = validate_dataset(empty)
    assert not report.ok and "lists no episodes" in str(report.problems[0])


def test_fit_and_extract_refuse_a_shard_whose_size_disagrees_with_the_index(tiny_rollouts, tmp_path):
    from foresight_pl.features.extraction import RolloutEpisodesDataModule
    from foresight_pl.predictor.datamodule import RolloutDataModule

    bad = tmp_path / "rollouts"
    shutil.copytree(tiny_rollouts, bad)
    name = read_index(bad).shards[0].name
    with open(bad / name, "ab") as f:
        f.write(bytes(1024))  # e.g. calls appended by hand after the index was written
    with pytest.raises(DataError, match=f"shard {name}: file size expected .* bytes \\(index.json\\), found"):
        RolloutDataModule(str(bad), batch_size=1, num_workers=0)
    with pytest.raises(DataError, match=f"shard {name}: file size expected"):
        RolloutEpisodesDataModule(str(bad)).setup("predict")
