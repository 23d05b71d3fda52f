"""`foresight data validate` / `inspect`: each damage kind is reported with shard and key; clean sets pass."""

from __future__ import annotations

import io
import json
import shutil
import subprocess
import sys
import tarfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from foresight_pl.cli import main as foresight_main
from foresight_pl.data.cli import main as data_main
from foresight_pl.data.inspection import format_inspection, inspect_dataset
from foresight_pl.data.shards import read_index
from foresight_pl.data.synthetic import generate_episodes, write_synthetic
from foresight_pl.data.validate import validate_dataset
from foresight_pl.errors import DataError

SHARD = "shard-000001.tar"


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("clean") / "rollouts"
    write_synthetic(out, 4, seed=0, size=32, max_calls_per_shard=200)
    assert len(read_index(out).shards) >= 2
    return out


@pytest.fixture
def copy(clean, tmp_path) -> Path:
    dst = tmp_path / "rollouts"
    shutil.copytree(clean, dst)
    return dst


def members(path: Path) -> list[tuple[str, bytes]]:
    with tarfile.open(path) as tf:  # the standard library as the independent tar tool
        return [(m.name, tf.extractfile(m).read()) for m in tf.getmembers()]


def rewrite(path: Path, edit: Callable[[list[tuple[str, bytes]]], list[tuple[str, bytes]]]) -> None:
    """Damage a shard: rewrite its members through `edit`, then fix the size in index.json (only that)."""
    new = edit(members(path))
    with tarfile.open(path, "w", format=tarfile.USTAR_FORMAT) as tf:
        for name, data in new:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))
    index_file = path.parent / "index.json"
    raw = json.loads(index_file.read_text())
    for s in raw["shards"]:
        if s["name"] == path.name:
            s["num_bytes"] = path.stat().st_size
    index_file.write_text(json.dumps(raw))


def npy(x: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, x)
    return buf.getvalue()


def key_of(dir: Path, t: int, shard: str = SHARD) -> str:
    episode = next(s for s in read_index(dir).shards if s.name == shard).episodes[0]
    return f"{episode}__{t:05d}"


def replace_member(key: str, member: str, data: bytes | None):
    def edit(ms):
        out = []
        for name, d in ms:
            if name == f"{key}.{member}":
                if data is None:
                    continue
                d = data
            out.append((name, d))
        return out

    return edit


def problems_of(dir: Path) -> list[str]:
    report = validate_dataset(dir)
    assert not report.ok
    return [str(p) for p in report.problems]


def assert_reported(dir: Path, *fragments: str) -> list[str]:
    found = problems_of(dir)
    assert any(all(f in p for f in fragments) for p in found), found
    return found


def test_clean_set_validates(clean, capsys):
    report = validate_dataset(clean)
    assert report.ok, report.problems
    index = read_index(clean)
    assert report.num_calls == index.num_calls and report.num_episodes == len(index.episodes)
    assert data_main(["validate", str(clean)]) == 0
    assert "ok:" in capsys.readouterr().out


def test_clean_set_validates_through_the_console_script(clean):
    result = subprocess.run(
        [sys.executable, "-m", "foresight_pl", "data", "validate", str(clean)], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    assert "match index.json" in result.stdout


def test_truncated_tar(copy, capsys):
    path = copy / SHARD
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2 + 100])  # cut inside a member
    found = assert_reported(copy, f"shard {SHARD}", "truncated or corrupt tar", "while reading key")
    assert any("file size expected" in p for p in found)
    assert any("calls (index.json), found" in p for p in found)  # and the lost calls are counted
    # the CLI prints the problems and exits 2 without a traceback
    assert foresight_main(["data", "validate", str(copy)]) == 2
    out, err = capsys.readouterr()
    assert "truncated or corrupt tar" in out and "problem(s)" in err and "Traceback" not in err


def test_tar_cut_between_members_is_reported(copy):
    path = copy / SHARD
    names = members(path)
    keep = sum(512 + -(-len(d) // 512) * 512 for _, d in names[:10])  # exactly 10 whole members
    path.write_bytes(path.read_bytes()[:keep])
    assert_reported(copy, f"shard {SHARD}", "without the end marker")


def test_missing_member(copy):
    key = key_of(copy, 3)
    rewrite(copy / SHARD, replace_member(key, "chunk.npy", None))
    assert_reported(copy, f"shard {SHARD}", f"key {key}", "missing member chunk.npy")


def test_nan_chunk(copy):
    key = key_of(copy, 2)
    chunk = np.zeros((8, 4), np.float32)
    chunk[5, 1] = np.nan
    rewrite(copy / SHARD, replace_member(key, "chunk.npy", npy(chunk)))
    assert_reported(
        copy, f"shard {SHARD}", f"key {key}", "chunk.npy: expected finite values, found nan at index [5, 1]"
    )


def test_nan_state(copy):
    key = key_of(copy, 1)
    rewrite(copy / SHARD, replace_member(key, "state.npy", npy(np.array([0, np.inf, 0, 0], np.float32))))
    assert_reported(copy, f"key {key}", "state.npy: expected finite values, found inf")


def test_wrong_shape_and_dtype(copy):
    k1, k2 = key_of(copy, 0), key_of(copy, 4)
    rewrite(copy / SHARD, replace_member(k1, "chunk.npy", npy(np.zeros((7, 4), np.float32))))
    rewrite(copy / SHARD, replace_member(k2, "chunk.npy", npy(np.zeros((8, 4), np.float64))))
    found = assert_reported(copy, f"key {k1}", "chunk.npy: expected float32 (8, 4) (index.json), found float32 (7, 4)")
    assert any(f"key {k2}" in p and "found float64 (8, 4)" in p for p in found)


def test_wrong_image_size(copy):
    from foresight_pl.data.images import encode_png

    key = key_of(copy, 6)
    rewrite(copy / SHARD, replace_member(key, "frame.png", encode_png(np.zeros((32, 30, 3), np.uint8))))
    assert_reported(
        copy, f"key {key}", "frame.png: expected shape (32, 32, 3) (index.json image_size), found (32, 30, 3)"
    )


def test_undecodable_frame(copy):
    key = key_of(copy, 6)
    rewrite(copy / SHARD, replace_member(key, "frame.png", b"\x89PNG garbage"))
    assert_reported(copy, f"key {key}", "frame.png", "image not decodable")


def test_missing_label(copy):
    key = key_of(copy, 5)
    meta = json.loads(dict(members(copy / SHARD))[f"{key}.meta.json"])
    del meta["label"]
    rewrite(copy / SHARD, replace_member(key, "meta.json", json.dumps(meta).encode()))
    assert_reported(copy, f"shard {SHARD}", f"key {key}", "meta.json: missing label")


def test_two_labels_in_one_episode(copy):
    key = key_of(copy, 5)
    meta = json.loads(dict(members(copy / SHARD))[f"{key}.meta.json"])
    meta["label"] = 1 - meta["label"]
    rewrite(copy / SHARD, replace_member(key, "meta.json", json.dumps(meta).encode()))
    assert_reported(copy, f"key {key}", "meta.json label", "one label per episode")


def test_out_of_order_calls(copy):
    k2, k3 = key_of(copy, 2), key_of(copy, 3)

    def swap(ms):
        two = [m for m in ms if m[0].startswith(k2 + ".")]
        three = [m for m in ms if m[0].startswith(k3 + ".")]
        rest = [m for m in ms if m not in two and m not in three]
        i = ms.index(two[0])
        return rest[:i] + three + two + rest[i:]

    rewrite(copy / SHARD, swap)
    found = assert_reported(copy, f"shard {SHARD}", f"key {k3}", "expected call t=2, found t=3")
    assert any(f"key {k2}" in p and "expected call t=4, found t=2 (out of order or repeated)" in p for p in found)


def test_missing_calls(copy):
    k5, k6 = key_of(copy, 5), key_of(copy, 6)
    rewrite(copy / SHARD, lambda ms: [m for m in ms if not m[0].startswith((k5 + ".", k6 + "."))])
    found = assert_reported(copy, f"shard {SHARD}", key_of(copy, 7), "expected call t=5, found t=7 (missing t=5..6)")
    assert any("calls (index.json), found" in p for p in found)


def test_missing_last_call(copy):
    shard = next(s for s in read_index(copy).shards if s.name == SHARD)
    episode = shard.episodes[-1]
    last = read_index(copy).episode(episode).num_calls - 1
    key = f"{episode}__{last:05d}"
    rewrite(copy / SHARD, lambda ms: [m for m in ms if not m[0].startswith(key + ".")])
    assert_reported(
        copy, f"shard {SHARD}", f"episode {episode}: expected {last + 1} calls, found {last} (missing t={last})"
    )


def test_episode_in_index_but_not_in_shards(copy):
    raw = json.loads((copy / "index.json").read_text())
    row = dict(raw["episodes"][0], episode_id="ghost", num_calls=3)
    raw["episodes"].append(row)
    shard = next(s for s in raw["shards"] if s["name"] == row["shard"])
    shard["episodes"].append("ghost")
    shard["num_calls"] += 3
    (copy / "index.json").write_text(json.dumps(raw))
    found = assert_reported(copy, "episode ghost: listed in index.json, found no calls")
    assert any("expected" in p and "calls (index.json)" in p for p in found)


def test_every_problem_is_reported_not_just_the_first(copy):
    first_shard = read_index(copy).shards[0].name
    rewrite(copy / first_shard, replace_member(key_of(copy, 1, first_shard), "chunk.npy", None))
    chunk = np.full((8, 4), np.nan, np.float32)
    rewrite(copy / SHARD, replace_member(key_of(copy, 2), "chunk.npy", npy(chunk)))
    rewrite(copy / SHARD, replace_member(key_of(copy, 4), "state.npy", None))
    found = problems_of(copy)
    assert len(found) == 3, found
    assert sum(first_shard in p for p in found) == 1 and sum(SHARD in p for p in found) == 2
    with pytest.raises(DataError, match=r"3 problem\(s\) in 2 shard\(s\)"):
        validate_dataset(copy).raise_if_failed()


def test_unlisted_shard_and_bad_index(copy):
    shutil.copy(copy / SHARD, copy / "shard-000099.tar")
    assert_reported(copy, "shard shard-000099.tar", "not listed in index.json")
    (copy / "index.json").write_text("[]")
    assert_reported(copy, "expected a JSON object")


def test_inspect_matches_the_episodes(clean, capsys):
    eps = list(generate_episodes(4, seed=0, size=32))
    info = inspect_dataset(clean)
    lengths = sorted(e.num_calls for e in eps)
    assert info["episodes"] == 4 and info["calls"] == sum(lengths)
    assert info["success_rate"] == pytest.approx(np.mean([e.label == 0 for e in eps]))
    assert info["calls_per_episode"] == {"min": lengths[0], "median": float(np.median(lengths)), "max": lengths[-1]}
    assert info["action_dim"] == 4 and info["chunk_len"] == 8 and info["exec_horizon"] == [4]
    assert sum(info["tasks"].values()) == 4 and sum(info["policies"].values()) == 4
    index = read_index(clean)
    assert info["bytes_per_call"] == pytest.approx(sum(s.num_bytes for s in index.shards) / index.num_calls)
    assert set(info["member_bytes_per_call"]) == {"frame.png", "chunk.npy", "state.npy", "policy.npy", "meta.json"}
    assert info["member_bytes_per_call"]["chunk.npy"] == 128 + 8 * 4 * 4  # npy header + float32 (8, 4)
    text = format_inspection(info)
    for word in (
        "episodes",
        "success rate",
        "calls/episode",
        "tasks",
        "policies",
        "action dim",
        "chunk length",
        "bytes/call",
    ):
        assert word in text
    assert foresight_main(["data", "inspect", str(clean), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 4
