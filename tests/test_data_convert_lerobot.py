"""`foresight data convert lerobot`: tiny v2.1 / v3.0 data sets written here (pyarrow + PyAV) into shards."""

from __future__ import annotations

import json
import shutil
import sys

import numpy as np
import pytest

pytest.importorskip("pyarrow", reason="extra foresight-pl[lerobot] is part of the test install")
pytest.importorskip("av", reason="extra foresight-pl[lerobot] is part of the test install")

from foresight_pl.data.cli import main as data_main
from foresight_pl.data.convert.lerobot import LeRobotOptions, convert_lerobot
from foresight_pl.data.shards import iter_episodes, read_index
from foresight_pl.data.validate import validate_dataset
from foresight_pl.errors import DataError
from foresight_pl.testing.robot_formats import encode_mp4, write_lerobot

TOP, WRIST = "observation.images.top", "observation.images.wrist"
LENGTHS = (20, 17, 24)
H_EXEC, H_CHUNK = 2, 4
# calls per episode by hand: frames 0, 2, 4, ... while 4 actions remain: (N - 4) // 2 + 1
EXPECTED_CALLS = [9, 7, 11]


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot")
    return {v: (root / v, write_lerobot(root / v, version=v, lengths=LENGTHS)) for v in ("v2.1", "v3.0")}


def _opts(**kw) -> LeRobotOptions:
    base = {"exec_horizon": H_EXEC, "chunk_len": H_CHUNK, "cameras": [TOP, WRIST], "progress": False}
    return LeRobotOptions(**{**base, **kw})


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_round_trip_frames_within_codec_error_and_actions_exact(datasets, version, tmp_path):
    root, sources = datasets[version]
    index = convert_lerobot(root, tmp_path / "out", _opts(schema={"action": {"mode": "delta"}}))
    assert validate_dataset(tmp_path / "out").ok
    assert [e.num_calls for e in index.episodes] == EXPECTED_CALLS
    assert index.views == {"wrist": (48, 64)} and index.image_size == (48, 64)
    assert index.schema["action"]["names"][-1] == "gripper" and index.schema["action"]["mode"] == "delta"
    assert index.schema["state"]["names"] == ["q0", "q1", "q2", "q3", "q4"]
    errors = []
    for ep, src in zip(iter_episodes(tmp_path / "out"), sources):
        frames_at = np.arange(0, len(src.actions) - H_CHUNK + 1, H_EXEC)
        assert ep.episode_id == f"ep{src.index:06d}" and ep.exec_horizon == H_EXEC
        assert ep.label == (0 if src.success else 1) and ep.extra["label_source"] == "next.success"
        assert ep.task == src.task
        for t, f in enumerate(frames_at):  # chunk t = the 4 recorded actions from frame 2t, bit for bit
            np.testing.assert_array_equal(ep.chunks[t], src.actions[f : f + H_CHUNK])
        np.testing.assert_array_equal(ep.states, src.states[frames_at])
        for got, cam in ((ep.frames, TOP), (ep.views["wrist"], WRIST)):
            want = src.frames[cam][frames_at].astype(np.int16)
            err = np.abs(got.astype(np.int16) - want)
            errors.append((err.mean(), err.max()))
            # the right frame, not a neighbour: of source frames f-1, f, f+1 frame f is the closest, per call
            for t, f in enumerate(frames_at):
                near = [g for g in (f - 1, f, f + 1) if 0 <= g < len(src.actions)]
                dist = [np.abs(got[t].astype(np.int16) - src.frames[cam][g]).mean() for g in near]
                assert near[int(np.argmin(dist))] == f, (t, f, dist)
    mean_err, max_err = max(e[0] for e in errors), max(e[1] for e in errors)
    # h264 crf 12, 4:2:0, 64x48 (measured over every frame: mean 1.71, max 24 grey levels, PSNR 40.5 dB)
    assert mean_err < 3.0 and max_err <= 40, (mean_err, max_err)


def test_labels_from_reward_and_from_a_user_map(tmp_path):
    root = tmp_path / "rw"
    write_lerobot(root, version="v3.0", lengths=(8, 9), cameras=(TOP,), label="reward")
    index = convert_lerobot(root, tmp_path / "a", _opts(cameras=[TOP]))
    assert [e.label for e in index.episodes] == [0, 1]
    assert index.episodes[0].extra["label_source"] == "next.reward >= 1"
    labels = tmp_path / "labels.csv"
    labels.write_text("episode,label\n0,failure\n1,success\n")
    index = convert_lerobot(root, tmp_path / "b", _opts(cameras=[TOP], labels=str(labels)))
    assert [e.label for e in index.episodes] == [1, 0]  # the map wins over the stored reward
    (tmp_path / "labels.json").write_text(json.dumps({"0": 1, "1": 0, "7": 1}))
    with pytest.raises(DataError, match=r"label map names 1 episode\(s\) not in the data set: \['7'\]"):
        convert_lerobot(root, tmp_path / "c", _opts(cameras=[TOP], labels=str(tmp_path / "labels.json")))


def test_missing_label_is_an_error_unless_a_default_is_given(tmp_path):
    root = tmp_path / "nolabel"
    write_lerobot(root, version="v2.1", lengths=(8, 9), cameras=(TOP,), label="none")
    with pytest.raises(DataError, match=r"episode 0: no label: .*no next.success or next.reward.*--default-label"):
        convert_lerobot(root, tmp_path / "a", _opts(cameras=[TOP]))
    assert not (tmp_path / "a" / "index.json").exists()
    index = convert_lerobot(root, tmp_path / "b", _opts(cameras=[TOP], default_label=0))
    assert [e.label for e in index.episodes] == [0, 0] and index.episodes[0].extra["label_source"] == "default"


def test_missing_video_is_an_error(datasets, tmp_path):
    root = tmp_path / "v21"
    shutil.copytree(datasets["v2.1"][0], root)
    (root / f"videos/chunk-000/{WRIST}/episode_000001.mp4").unlink()
    with pytest.raises(DataError, match=rf"episode 1: camera {WRIST}: video file .*episode_000001.mp4 does not exist"):
        convert_lerobot(root, tmp_path / "out", _opts())


def test_frame_count_differs_from_parquet_rows(datasets, tmp_path):
    root = tmp_path / "v21"
    shutil.copytree(datasets["v2.1"][0], root)
    src = datasets["v2.1"][1][1]
    encode_mp4(root / f"videos/chunk-000/{TOP}/episode_000001.mp4", src.frames[TOP][:-2], fps=10)
    with pytest.raises(
        DataError, match=r"episode 1: camera .*top: expected 17 video frames \(one per parquet row\), found 15"
    ):
        convert_lerobot(root, tmp_path / "out", _opts())


def test_v30_segment_shorter_than_the_episode(datasets, tmp_path):
    root = tmp_path / "v30"
    shutil.copytree(datasets["v3.0"][0], root)
    import pyarrow as pa
    import pyarrow.parquet as pq

    file = root / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(file).to_pydict()
    table[f"videos/{TOP}/to_timestamp"][0] -= 0.3  # episode 0's segment now ends 3 frames early
    pq.write_table(pa.table(table), file)
    with pytest.raises(
        DataError, match=r"episode 0: camera .*top: expected 20 video frames .*found 17 in \[0.000, 1.700\) s"
    ):
        convert_lerobot(root, tmp_path / "out", _opts())


def test_unknown_camera_key_names_the_video_features(datasets, tmp_path, capsys):
    root = datasets["v3.0"][0]
    code = None
    try:
        code = data_main(["convert", "lerobot", str(root), str(tmp_path / "o"), "--exec-horizon", "2",
                          "--camera", "observation.images.side"])  # fmt: skip
    except DataError as err:
        msg = str(err)
    assert code is None
    assert f"camera 'observation.images.side': expected one of the video features ['{TOP}', '{WRIST}']" in msg
    with pytest.raises(DataError, match=r"expected --camera KEY to choose among the video features"):
        convert_lerobot(root, tmp_path / "p", _opts(cameras=[]))


def test_cli_convert_then_validate(datasets, tmp_path, capsys):
    root = datasets["v2.1"][0]
    out = tmp_path / "cli"
    argv = ["convert", "lerobot", str(root), str(out), "--exec-horizon", "2", "--chunk-len", "4",
            "--camera", TOP, "--action-mode", "delta", "--gripper", "-1 open, +1 close", "--no-progress"]  # fmt: skip
    assert data_main(argv) == 0
    assert "converted 3 episodes, 27 calls" in capsys.readouterr().out
    assert data_main(["validate", str(out)]) == 0
    index = read_index(out)
    assert index.schema["action"]["gripper"] == "-1 open, +1 close" and index.views == {}


def test_missing_extra_is_named(monkeypatch, datasets, tmp_path):
    monkeypatch.setitem(sys.modules, "av", None)  # `import av` now raises ImportError
    with pytest.raises(DataError, match=r"pip install 'foresight-pl\[lerobot\]'"):
        convert_lerobot(datasets["v2.1"][0], tmp_path / "out", _opts())
