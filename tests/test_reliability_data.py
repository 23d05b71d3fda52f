"""Reliability of the readers: non-finite values, cut tar members, tars that disagree with index.json (issue 12)."""

from __future__ import annotations

import io
import tarfile
from pathlib import Path

import numpy as np
import pytest

from foresight_pl.data.shards import decode_call, iter_raw_samples, npy_bytes, read_index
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
