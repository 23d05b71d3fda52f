"""`foresight data convert npz`: round trip from .npz episodes, and errors that name the file and the key."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from foresight_pl.cli import main as foresight_main
from foresight_pl.data.convert.npz import convert_npz, read_npz_episode
from foresight_pl.data.shards import iter_episodes, read_index
from foresight_pl.data.validate import validate_dataset
from foresight_pl.errors import DataError


def arrays(rng: np.random.Generator, T: int = 5, A: int = 7, **over) -> dict:
    d = {
        "frames": rng.integers(0, 256, (T, 24, 20, 3), dtype=np.uint8),
        "chunks": rng.normal(size=(T, 4, A)),  # float64, as most recorders write it
        "states": rng.normal(size=(T, 9)).astype(np.float32),
        "policy_features": rng.normal(size=(T, 6)).astype(np.float16),
        "label": np.int64(1),
        "task": "open the drawer",
        "policy": "diffusion-v2",
        "exec_horizon": 2,
        "failure_onset": 3,
    }
    d.update(over)
    return {k: v for k, v in d.items() if v is not None}


def save(dir: Path, name: str, d: dict) -> Path:
    dir.mkdir(parents=True, exist_ok=True)
    path = dir / f"{name}.npz"
    np.savez(path, **d)
    return path


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    src = tmp_path / "src"
    sources = {
        "run_b": arrays(rng),
        "run_a": arrays(rng, T=3, label=np.bool_(False), failure_onset=None, exec_horizon=None, policy="act"),
    }
    for name, d in sources.items():
        save(src, name, d)
    index = convert_npz(src, tmp_path / "out")
    assert index.dataset == "src" and index.action_dim == 7 and index.chunk_len == 4 and index.image_size == (24, 20)
    assert index.state_dim == 9 and index.policy_dim == 6
    assert validate_dataset(tmp_path / "out").ok
    back = {e.episode_id: e for e in iter_episodes(tmp_path / "out")}
    assert list(back) == ["run_a", "run_b"]  # sorted by file name
    for name, d in sources.items():
        ep = back[name]
        np.testing.assert_array_equal(ep.frames, d["frames"])
        np.testing.assert_array_equal(ep.chunks, d["chunks"].astype(np.float32))
        np.testing.assert_array_equal(ep.states, d["states"])
        np.testing.assert_array_equal(ep.policy_features, d["policy_features"].astype(np.float32))
        assert ep.label == int(d["label"]) and ep.task == d["task"] and ep.policy == d["policy"]
        assert ep.extra == {"source": f"{name}.npz"}
    assert back["run_b"].exec_horizon == 2 and back["run_b"].failure_onset == 3
    assert back["run_a"].exec_horizon == 4  # default: the whole chunk runs before the next call
    assert back["run_a"].failure_onset is None


def test_minimal_episode_without_optional_keys(tmp_path):
    rng = np.random.default_rng(1)
    d = arrays(rng, states=None, policy_features=None, exec_horizon=None, failure_onset=None, episode_id="ep-7")
    save(tmp_path / "src", "file", d)
    index = convert_npz(tmp_path / "src", tmp_path / "out", dataset="mine")
    assert index.dataset == "mine" and index.state_dim is None and index.policy_dim is None
    assert index.episode_ids == ["ep-7"]


@pytest.mark.parametrize(
    ("over", "message"),
    [
        ({"label": None}, r"missing key\(s\) \['label'\]"),
        ({"label": np.int64(2)}, r"key 'label': expected 0 \(success\) or 1 \(failure\)"),
        ({"frames": np.zeros((5, 24, 20, 3), np.float32)}, r"key 'frames': expected uint8 array \[T, H, W, 3\]"),
        ({"frames": np.zeros((5, 24, 20), np.uint8)}, r"key 'frames': expected uint8 array"),
        ({"chunks": np.zeros((5, 4), np.float32)}, r"key 'chunks': expected a float array \[T, H, A\]"),
        ({"chunks": np.zeros((5, 4, 7), np.int32)}, r"key 'chunks': expected a float array"),
        ({"chunks": np.zeros((4, 4, 7))}, r"chunks: expected 5 calls \(frames has T=5\), found 4"),
        ({"states": np.full((5, 9), np.nan)}, r"states: expected finite values, found nan at call t=0"),
        ({"exec_horizon": 9}, r"exec_horizon: expected an int in 1..4"),
        ({"failure_onset": 5}, r"failure_onset: expected a call index in 0..4"),
        ({"task": np.array(["a", "b"])}, r"key 'task': expected a string"),
        ({"policy": np.zeros((5, 3))}, r"key 'policy': expected the policy name .*'policy_features'"),
        ({"reward": np.zeros(5)}, r"unknown key\(s\) \['reward'\]"),
        ({"notes": np.array([{"a": 1}], dtype=object)}, r"key 'notes': not a plain array"),
    ],
)
def test_bad_npz_names_file_and_key(tmp_path, over, message):
    path = save(tmp_path / "src", "bad_one", arrays(np.random.default_rng(0), **over))
    with pytest.raises(DataError, match=message) as err:
        read_npz_episode(path)
    assert str(path) in str(err.value)


def test_bad_episode_id_and_damaged_file(tmp_path):
    rng = np.random.default_rng(0)
    path = save(tmp_path / "src", "run.2024", arrays(rng))
    with pytest.raises(DataError, match=r"run\.2024\.npz: episode id 'run\.2024' from the file name"):
        read_npz_episode(path)
    broken = tmp_path / "src" / "broken.npz"
    broken.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(DataError, match=r"broken\.npz: not readable as \.npz"):
        read_npz_episode(broken)


def test_inconsistent_files_and_ignored_keys(tmp_path):
    rng = np.random.default_rng(0)
    src = tmp_path / "src"
    save(src, "a", arrays(rng))
    save(src, "b", arrays(rng, A=6, chunks=rng.normal(size=(5, 4, 6))))
    with pytest.raises(DataError, match=r"b\.npz: action_dim: expected 7 \(as in a\.npz\), found 6"):
        convert_npz(src, tmp_path / "out")
    assert not (tmp_path / "out" / "index.json").exists()
    src2 = tmp_path / "src2"
    save(src2, "a", arrays(rng, reward=np.zeros(5)))
    index = convert_npz(src2, tmp_path / "out2", ignore_keys=["reward"])
    assert index.episode_ids == ["a"]
    with pytest.raises(DataError, match=r"no \.npz files found"):
        convert_npz(tmp_path / "out2", tmp_path / "out3")


def test_convert_cli(tmp_path, capsys):
    rng = np.random.default_rng(0)
    save(tmp_path / "src", "e1", arrays(rng))
    out = tmp_path / "out"
    args = ["data", "convert", "npz", str(tmp_path / "src"), str(out), "--image-format", "jpg", "--jpg-quality", "80"]
    assert foresight_main(args) == 0
    assert read_index(out).image_format == "jpg"
    assert "converted 1 episodes" in capsys.readouterr().out
    save(tmp_path / "bad", "e1", arrays(rng, label=None))
    assert foresight_main(["data", "convert", "npz", str(tmp_path / "bad"), str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err
    assert "e1.npz: missing key(s) ['label']" in err and "Traceback" not in err
