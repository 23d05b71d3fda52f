"""`foresight data convert hdf5`: tiny robomimic and LIBERO-style files written here (h5py) into shards."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("h5py", reason="extra foresight-pl[hdf5] is part of the test install")

from foresight_pl.data.cli import main as data_main
from foresight_pl.data.convert.hdf5 import HDF5Options, convert_hdf5
from foresight_pl.data.images import decode_image
from foresight_pl.data.shards import iter_episodes, read_index
from foresight_pl.data.validate import validate_dataset
from foresight_pl.errors import DataError
from foresight_pl.testing.robot_formats import write_hdf5

LIBERO_STATE = ["joint_states", "gripper_states"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("hdf5")
    return {
        "robomimic": (root / "lift.hdf5", write_hdf5(root / "lift.hdf5", "robomimic", label="rewards")),
        "libero": (root / "libero.hdf5", write_hdf5(root / "libero.hdf5", "libero", label="dones")),
    }


def _frames_at(n: int, h_exec: int, h_chunk: int) -> np.ndarray:
    return np.arange(0, n - h_chunk + 1, h_exec)


def test_robomimic_round_trip_is_exact_in_natural_demo_order(files, tmp_path):
    file, sources = files["robomimic"]
    opts = HDF5Options(exec_horizon=3, chunk_len=4, state_keys=["robot0_eef_pos"], progress=False)
    index = convert_hdf5(file, tmp_path / "out", opts)
    assert validate_dataset(tmp_path / "out").ok
    # natural order: demo_2 before demo_10 (a string sort would put demo_10 third)
    assert index.episode_ids == [f"demo_{i}" for i in range(11)]
    assert index.state_dim == 3 and index.action_dim == 7 and index.chunk_len == 4
    assert index.schema["camera"] == "agentview_image" and index.schema["state"]["keys"] == ["robot0_eef_pos"]
    for ep, src in zip(iter_episodes(tmp_path / "out"), sources):
        f = _frames_at(len(src.actions), 3, 4)
        assert ep.num_calls == (len(src.actions) - 4) // 3 + 1
        np.testing.assert_array_equal(ep.frames, src.frames["agentview_image"][f])  # png is lossless
        for t, g in enumerate(f):
            np.testing.assert_array_equal(ep.chunks[t], src.actions[g : g + 4])
        np.testing.assert_array_equal(ep.states, src.states[f])
        assert ep.label == (0 if src.success else 1) and ep.extra["label_source"] == "rewards >= 1"
        assert ep.task == "Lift"


def test_libero_flip_dones_views_and_task(files, tmp_path):
    file, sources = files["libero"]
    opts = HDF5Options(exec_horizon=2, chunk_len=2, cameras=["agentview_rgb", "eye_in_hand_rgb"],
                       state_keys=LIBERO_STATE, flip=True, progress=False)  # fmt: skip
    index = convert_hdf5(file, tmp_path / "out", opts)
    assert index.views == {"eye_in_hand_rgb": (32, 32)} and index.state_dim == 9
    assert index.schema["source"]["flipped"] is True
    eps = list(iter_episodes(tmp_path / "out"))
    for ep, src in zip(eps, sources):
        f = _frames_at(len(src.actions), 2, 2)
        np.testing.assert_array_equal(ep.frames, src.frames["agentview_rgb"][f])  # upright again
        np.testing.assert_array_equal(ep.views["eye_in_hand_rgb"], src.frames["eye_in_hand_rgb"][f])
        np.testing.assert_array_equal(ep.states, src.states[f])
        assert ep.label == (0 if src.success else 1) and ep.extra["label_source"] == "dones"
        assert ep.task == "put the bowl on the plate"
    # without --flip the stored (upside-down) images come through unchanged
    raw = convert_hdf5(file, tmp_path / "raw", HDF5Options(exec_horizon=2, progress=False))
    first = next(iter_episodes(tmp_path / "raw"))
    np.testing.assert_array_equal(first.frames[0], sources[0].frames["agentview_rgb"][0][::-1, ::-1])
    assert raw.schema["source"]["flipped"] is False


def test_preview_shows_the_converted_first_frame(files, tmp_path, capsys):
    file, sources = files["libero"]
    png = tmp_path / "p.png"
    assert data_main(["convert", "hdf5", str(file), str(tmp_path / "o"), "--exec-horizon", "2", "--flip",
                      "--preview", str(png)]) == 0  # fmt: skip
    np.testing.assert_array_equal(decode_image(png.read_bytes()), sources[0].frames["agentview_rgb"][0])
    assert not (tmp_path / "o" / "index.json").exists()


def test_success_attribute_and_label_map(tmp_path):
    file = tmp_path / "s.hdf5"
    sources = write_hdf5(file, "robomimic", lengths=(6, 7, 8), label="success")
    index = convert_hdf5(file, tmp_path / "a", HDF5Options(exec_horizon=2, progress=False))
    assert [e.label for e in index.episodes] == [0 if s.success else 1 for s in sources]
    assert index.episodes[0].extra["label_source"] == "success attribute"
    labels = tmp_path / "l.json"
    labels.write_text('{"demo_0": "failure", "demo_1": 0, "demo_2": "success"}')
    index = convert_hdf5(file, tmp_path / "b", HDF5Options(exec_horizon=2, labels=str(labels), progress=False))
    assert [e.label for e in index.episodes] == [1, 0, 0]


def test_missing_label_and_unknown_camera_are_errors(tmp_path, capsys):
    file = tmp_path / "n.hdf5"
    write_hdf5(file, "libero", lengths=(6, 7), label="none")
    with pytest.raises(DataError, match=r"data/demo_0: no label: the demo has no success flag, rewards or dones"):
        convert_hdf5(file, tmp_path / "a", HDF5Options(exec_horizon=2, progress=False))
    index = convert_hdf5(file, tmp_path / "b", HDF5Options(exec_horizon=2, default_label=1, progress=False))
    assert [e.label for e in index.episodes] == [1, 1]
    with pytest.raises(DataError, match=r"camera 'agentview_image': expected one of the image observations "
                                        r"\['agentview_rgb', 'eye_in_hand_rgb'\]"):  # fmt: skip
        convert_hdf5(file, tmp_path / "c", HDF5Options(exec_horizon=2, cameras=["agentview_image"], progress=False))
    with pytest.raises(DataError, match=r"expected at least chunk_len=8 frames for one policy call, found 6"):
        convert_hdf5(file, tmp_path / "d", HDF5Options(exec_horizon=8, default_label=0, progress=False))


def test_cli_convert_hdf5_then_validate(files, tmp_path, capsys):
    file, _ = files["robomimic"]
    out = tmp_path / "cli"
    argv = ["convert", "hdf5", str(file), str(out), "--exec-horizon", "4", "--state-key", "robot0_eef_pos",
            "--action-mode", "delta", "--action-units", "m, rad, gripper", "--no-progress"]  # fmt: skip
    assert data_main(argv) == 0
    assert data_main(["validate", str(out)]) == 0
    assert read_index(out).schema["action"] == {"mode": "delta", "units": "m, rad, gripper", "names": None,
                                                 "gripper": None}  # fmt: skip


def test_views_and_schema_are_checked_on_read(files, tmp_path):
    import io
    import json
    import tarfile

    from foresight_pl.data.schema import ShardIndex
    from foresight_pl.data.shards import decode_call, iter_raw_samples
    from foresight_pl.data.tario import iter_tar_members

    file, _ = files["libero"]
    opts = HDF5Options(exec_horizon=4, cameras=["agentview_rgb", "eye_in_hand_rgb"], progress=False)
    out = tmp_path / "out"
    index = convert_hdf5(file, out, opts)
    shard = out / index.shards[0].name
    raw = next(iter(iter_raw_samples(shard)))
    call = decode_call(raw, index)
    assert call["views"]["eye_in_hand_rgb"].shape == (32, 32, 3)
    assert decode_call(raw, index, decode_views=False)["views"] == {}
    # drop one call's extra view: validate names the missing member
    members = list(iter_tar_members(shard))
    dropped = next(name for name, _ in members if name.endswith("view_eye_in_hand_rgb.png"))
    with tarfile.open(shard, "w", format=tarfile.USTAR_FORMAT) as tar:
        for name, data in members:
            if name != dropped:
                info = tarfile.TarInfo(name)
                info.size = len(data)
                tar.addfile(info, io.BytesIO(data))
    problems = [str(p) for p in validate_dataset(out).problems]
    assert any("missing member view_eye_in_hand_rgb.png" in p for p in problems), problems
    # a schema whose names do not match the action dim is refused when the index is read
    raw_index = json.loads((out / "index.json").read_text())
    raw_index["schema"]["action"]["names"] = ["x", "y"]
    with pytest.raises(DataError, match=r"schema: action: names: expected 7 names \(one per dimension\), found 2"):
        ShardIndex.from_dict(raw_index)
